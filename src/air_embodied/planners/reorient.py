"""Picking the object up and turning it onto a side, planned from its perceived geometry alone.

The geometry (grasps from above, the turn, the place) is ``grasps``; this module picks
among its candidates the best one the robot can execute, for planners (``uniform-reorient``
and the agent's synthesis). A reorientation suits an object that would slide rather than
topple when pushed (``planners.knock.can_topple``) and that fits between the fingers.
"""

from __future__ import annotations

import numpy as np

from ..geometry import transform_points
from ..grasps import Reorientation, reorientations
from .base import ManipulationAction, PlanContext

MAX_CHECKS = 24  # candidates whose whole motion the robot's planner checks, best first


def view_directions(ctx: PlanContext) -> np.ndarray:
    """[K,3] unit directions (world) from the perceived object's centre towards the
    candidate views that are reachable now."""
    pos = ctx.candidates[ctx.available, :3, 3]
    if len(pos) == 0:
        return np.zeros((0, 3))
    pos_w = transform_points(ctx.T_world_object, pos)
    c_w = transform_points(ctx.T_world_object, ctx.center[None])[0]
    d = pos_w - c_w
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _same_grasp(r: Reorientation, tried: list[dict]) -> bool:
    """Whether ``r`` grasps where an earlier attempt did (within 1.5 cm and 20 degrees)."""
    for t in tried:
        if np.linalg.norm(r.grasp.center - np.asarray(t["center"])) < 0.015 and abs(
            float(r.grasp.axis @ np.asarray(t["axis"]))
        ) > np.cos(np.radians(20)):
            return True
    return False


def reorient_action(
    ctx: PlanContext, tried: list[dict] = (), base_xy=(0.0, 0.0), reason: str = ""
) -> tuple[ManipulationAction | None, str]:
    """The best executable reorientation of the perceived object, or None and why not.
    ``tried``: the grasps of earlier attempts (``ManipulationAction.grasp``), skipped."""
    if ctx.estimate is None:
        return None, "no object estimate"
    world = ctx.estimate.transformed(ctx.T_world_object, support_z=ctx.table_z)
    cands, why = reorientations(world.points, ctx.table_z, view_directions(ctx), base_xy)
    if not cands:
        return None, why
    fresh = [r for r in cands if not _same_grasp(r, list(tried))]
    if not fresh:
        return None, f"every one of the {len(cands)} grasps was tried"
    check = ctx.can_grasp
    for r in fresh[:MAX_CHECKS]:
        if check is None or check(r.waypoints):
            return to_action(r, ctx.T_world_object, reason), ""
    return (
        None,
        f"none of the best {min(len(fresh), MAX_CHECKS)} of {len(fresh)} grasps is reachable and collision-free",
    )


def to_action(r: Reorientation, T_world_object: np.ndarray, reason: str = "") -> ManipulationAction:
    """The episode's action for a planned reorientation of the object now at
    ``T_world_object`` (its up axis, the model's z, is expected turned by the motion)."""
    g = r.grasp
    why = (
        f"grasp {g.width * 1000:.0f} mm wide (contact quality {g.quality:.2f}), turn {r.turn_deg:+.0f} deg about "
        f"({g.axis[0]:.2f}, {g.axis[1]:.2f}): the face it stands on turns to "
        f"({r.bottom_normal[0]:.2f}, {r.bottom_normal[1]:.2f}, {r.bottom_normal[2]:.2f})"
    )
    return ManipulationAction(
        r.waypoints,
        kind="reorient",
        reason=f"{reason}; {why}" if reason else why,
        expected_tilt_deg=abs(r.turn_deg),
        direction=None,
        phases=r.phases,
        expected_up=r.motion[:3, :3] @ np.asarray(T_world_object)[:3, 2],
        expected_rotation=r.motion[:3, :3] @ np.asarray(T_world_object)[:3, :3],
        expected_center=r.place_center,
        turn_deg=r.turn_deg,
        grasp={
            "center": g.center.tolist(),
            "axis": g.axis.tolist(),
            "width_m": g.width,
            "quality": g.quality,
            "exposure": r.exposure,
            "beta_deg": r.notes["beta_deg"],
        },
    )
