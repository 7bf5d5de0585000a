"""World benchmark: capture cost, physics rate, reachability of viewing hemispheres.

    python benchmarks/world.py [--object tall_box] [--runs 20] [--json FILE]

Prints medians: ms per capture (render only: RGB + depth + segmentation; and including
IK, path check and servoing), physics steps per second (arm holding, object resting),
and the fraction of 200 poses on viewing hemispheres (elevation 5-85 deg) around the
object that are reachable without collision, at radii 0.3 to 0.6 m.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="tall_box")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    from air_embodied.environment import setup_env

    setup_env()
    from air_embodied.world import CameraConfig, SimWorld, WorldConfig
    from air_embodied.world.viewpoints import sphere_poses

    rec: dict = {"object": args.object}
    for res in (128, 256):
        w = SimWorld(WorldConfig(camera=CameraConfig(res, res)))
        w.reset(args.object)
        c = w.object_pose()[:3, 3] + [0, 0, w.obj.extents[2] / 2]
        poses = sphere_poses(c, 0.35, 60, 20, 70)
        poses = poses[w.reachable(poses)][: args.runs]
        w.capture()
        t_render = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            w.capture()
            t_render.append((time.perf_counter() - t0) * 1e3)
        t_move = []
        for p in poses:
            t0 = time.perf_counter()
            o = w.move_camera(p)
            if o.success:
                t_move.append((time.perf_counter() - t0) * 1e3)
        rec[f"capture_render_ms_{res}"] = statistics.median(t_render)
        rec[f"capture_with_motion_ms_{res}"] = statistics.median(t_move)
        print(
            f"{res}x{res}: capture (render only) {rec[f'capture_render_ms_{res}']:.1f} ms, with arm motion "
            f"{rec[f'capture_with_motion_ms_{res}']:.1f} ms (median of {len(t_move)})",
            flush=True,
        )
    n = 5000
    t0 = time.perf_counter()
    w.step_physics(n * w.m.opt.timestep)
    rec["physics_steps_per_s"] = n / (time.perf_counter() - t0)
    print(f"physics: {rec['physics_steps_per_s']:.0f} steps/s (timestep {w.m.opt.timestep} s)")
    w.reset(args.object)
    c = w.object_pose()[:3, 3] + [0, 0, w.obj.extents[2] / 2]
    for r in (0.3, 0.4, 0.5, 0.6):
        poses = sphere_poses(c, r, 200, 5, 85)
        t0 = time.perf_counter()
        ok = w.reachable(poses)
        dt = (time.perf_counter() - t0) / len(poses) * 1e3
        rec[f"reachable_r{r}"] = float(ok.mean())
        print(f"hemisphere r={r} m: {ok.mean() * 100:.0f}% reachable ({dt:.1f} ms per pose query)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rec, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
