"""How a manipulation's joint path is timed: constant speed with waits (``linear``), the
jerk-limited ruckig profile (``smooth``), and, measured only, a TOPP-RA spline through
all configurations (``toppra``).

For every object, push direction (both ways along the footprint's two sides) and kind
(knock-over at 2/3 of the height, push at 0.3), the same waypoints are executed from the
same reset with each profile. Reported per profile: the outcome (toppled / tilt /
displacement), the motion's simulated duration, the peak joint acceleration of the
reference fed to the servos and of the simulated arm; and, for the TOPP-RA spline (not
executed), its duration and how far its tool path leaves the collision-checked
piecewise-linear one (mm, forward kinematics).

The waypoints use the simulator's object pose and extents: this measures execution, not
planning.

    python benchmarks/trajectory.py --objects tall_box can ../shared/objects/glue_2 --json runs/trajectory.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco
import numpy as np

from air_embodied.primitives import knock_over_waypoints, push_waypoints
from air_embodied.world import CameraConfig, SimWorld, WorldConfig
from air_embodied.world.sim import tcp_position


def _instrument(world: SimWorld, peaks: list) -> callable:
    """Record the arm's peak |qacc| and the reference's peak second difference per mj_step."""
    step = mujoco.mj_step
    state = {"prev": None, "prev2": None}

    def wrapped(m, d, *a, **kw):
        step(m, d, *a, **kw)
        if d is world.d and not a and not kw:  # single steps: the servoed motion
            ref = d.ctrl[world.arm_act].copy()
            if state["prev2"] is not None:
                acc_ref = np.abs(ref - 2 * state["prev"] + state["prev2"]).max() / m.opt.timestep**2
                peaks.append((float(np.abs(d.qacc[world.arm_q]).max()), float(acc_ref)))
            state["prev2"], state["prev"] = state["prev"], ref

    mujoco.mj_step = wrapped
    return lambda: setattr(mujoco, "mj_step", step)


def _tcp(world: SimWorld, qs: np.ndarray) -> np.ndarray:
    d = mujoco.MjData(world.m)
    out = []
    for q in qs:
        d.qpos[world.arm_q] = q
        mujoco.mj_kinematics(world.m, d)
        out.append(tcp_position(d, world.ik.site))
    return np.array(out)


def _toppra(world: SimWorld, q0: np.ndarray, qs: list[np.ndarray]) -> dict:
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    way = np.vstack([q0, *qs])
    keep = np.r_[True, np.linalg.norm(np.diff(way, axis=0), axis=1) > 1e-6]
    way = way[keep]
    ss = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(way, axis=0), axis=1))]
    lim = world.cfg.joint_limits
    path = ta.SplineInterpolator(ss, way)
    inst = algo.TOPPRA(
        [
            constraint.JointVelocityConstraint(np.full(6, lim.velocity)),
            constraint.JointAccelerationConstraint(np.full(6, lim.acceleration)),
        ],
        path,
        parametrizer="ParametrizeConstAccel",
    )
    traj = inst.compute_trajectory()
    spline = path(np.linspace(0, ss[-1], 400))
    poly = np.concatenate(
        [way[i] + np.linspace(0, 1, 60)[:, None] * (way[i + 1] - way[i]) for i in range(len(way) - 1)]
    )
    a, b = _tcp(world, spline), _tcp(world, poly)
    dev = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1)
    return {
        "duration_s": float(traj.duration) if traj is not None else None,
        "tcp_deviation_mm": float(dev.max() * 1000),
        "waypoints": len(way),
    }


def run(objects: list[str], out_json: str | None) -> list[dict]:
    rows = []
    for obj in objects:
        for kind in ("knock_over", "push"):
            for direction in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)):
                row = {"object": Path(obj).name, "kind": kind, "direction": direction}
                for profile in ("linear", "smooth"):
                    w = SimWorld(WorldConfig(camera=CameraConfig(64, 64), manipulation_profile=profile))
                    w.reset(obj)
                    wps = (
                        knock_over_waypoints(w.object_pose(), w.obj.extents, direction)
                        if kind == "knock_over"
                        else push_waypoints(w.object_pose(), w.obj.extents, direction, height=0.3 * w.obj.extents[2])
                    )
                    if not w.tcp_reachable(wps):
                        row["skipped"] = "not reachable"
                        w.close()
                        break
                    if profile == "linear":
                        saved = w.get_state()
                        w._close_gripper(255.0)
                        qs = w._tcp_configs(wps)[0]
                        row["toppra"] = _toppra(w, w.joints(), qs)
                        w.set_state(saved)
                    peaks: list = []
                    undo = _instrument(w, peaks)
                    try:
                        r = w.execute_trajectory(wps)
                    finally:
                        undo()
                    row[profile] = {
                        "success": r.success,
                        "tilt_deg": r.tilt_deg,
                        "displacement_mm": 1000 * r.displacement,
                        "toppled": r.tilt_deg > 45,
                        "time_s": r.cost.time_s,
                        "peak_arm_acc": max(p[0] for p in peaks),
                        "peak_ref_acc": max(p[1] for p in peaks),
                    }
                    w.close()
                rows.append(row)
                if "skipped" not in row:
                    lo, sm, tp = row["linear"], row["smooth"], row["toppra"]
                    print(
                        f"{row['object']:>14} {kind:>10} {str(direction):>11}: linear {'T' if lo['toppled'] else '-'} "
                        f"{lo['tilt_deg']:5.1f} deg {lo['time_s']:.2f} s "
                        f"acc {lo['peak_arm_acc']:7.0f} | smooth {'T' if sm['toppled'] else '-'} {sm['tilt_deg']:5.1f} "
                        f"deg {sm['time_s']:.2f} s acc {sm['peak_arm_acc']:7.0f} "
                        f"| toppra {tp['duration_s']:.2f} s dev {tp['tcp_deviation_mm']:.1f} mm",
                        flush=True,
                    )
    done = [r for r in rows if "skipped" not in r]
    summary = {}
    for p in ("linear", "smooth"):
        summary[p] = {k: statistics.median(r[p][k] for r in done) for k in ("time_s", "peak_arm_acc", "peak_ref_acc")}
        summary[p]["toppled_knocks"] = sum(r[p]["toppled"] for r in done if r["kind"] == "knock_over")
        summary[p]["toppled_pushes"] = sum(r[p]["toppled"] for r in done if r["kind"] == "push")
    summary["toppra"] = {
        "duration_s": statistics.median(r["toppra"]["duration_s"] for r in done),
        "tcp_deviation_mm_median": statistics.median(r["toppra"]["tcp_deviation_mm"] for r in done),
        "tcp_deviation_mm_max": max(r["toppra"]["tcp_deviation_mm"] for r in done),
    }
    summary["cases"] = len(done)
    summary["knocks"] = sum(r["kind"] == "knock_over" for r in done)
    summary["outcome_agrees"] = sum(r["linear"]["toppled"] == r["smooth"]["toppled"] for r in done)
    print(json.dumps(summary, indent=1))
    if out_json:
        Path(out_json).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", nargs="+", default=["tall_box", "can"])
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    run(a.objects, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
