"""Knocking an object over, planned from its perceived geometry alone.

Static tipping: a push at height h_c on an object whose footprint is w wide along the push
turns it about its far bottom edge before it slides when w/2 < mu h_c (the friction force
mu m g must exceed the push that tips it, m g w / (2 h_c)). With the contact at 2/3 of the
height and an assumed friction coefficient mu = 0.5 (a cautious value for a plastic or
cardboard object on a table) this is height >= 1.5 x the short side of the footprint.
"""

from __future__ import annotations

import numpy as np

from ..geometry import make_pose
from ..perception import ObjectEstimate
from ..primitives import knock_over_waypoints
from .base import ManipulationAction, PlanContext

FRICTION = 0.5
HEIGHT_FRACTION = 2 / 3


def can_topple(est: ObjectEstimate, mu: float = FRICTION, height_fraction: float = HEIGHT_FRACTION) -> tuple[bool, str]:
    """Whether a push across the short side of the footprint should topple the object
    (world-frame estimate, z up), and why (for the log)."""
    h, w = est.height, est.footprint[1]
    ok = w / 2 < mu * height_fraction * h
    rel = "<" if ok else ">="
    return (
        ok,
        f"height {h * 1000:.0f} mm, short footprint side {w * 1000:.0f} mm: w/2 {rel} mu*{height_fraction:.2f}*h "
        f"(mu={mu}) -> {'can topple' if ok else 'squat: would slide, not topple'}",
    )


def knock_over_action(ctx: PlanContext, base_xy=(0.0, 0.0)) -> tuple[ManipulationAction | None, str]:
    """A knock-over of the perceived object, or None and why not.

    The object is fitted in the world (estimate moved by ``T_world_object``); directions
    are tried across the short side first, towards the robot base first (the object then
    falls nearer the robot, where it stays reachable), then across the long side; the first
    whose TCP path the robot can execute wins.
    """
    if ctx.estimate is None:
        return None, "no object estimate"
    world = ctx.estimate.transformed(ctx.T_world_object, support_z=ctx.table_z)
    ok, why = can_topple(world)
    if not ok:
        return None, why
    axes = world.obb_pose[:3, :3]
    c = world.obb_pose[:3, 3]
    to_base = np.asarray(base_xy, float) - c[:2]
    dirs = []
    for ax in (axes[:, 1], axes[:, 0]):  # short side first
        d = np.array([ax[0], ax[1], 0.0])
        d /= np.linalg.norm(d)
        dirs += sorted([d, -d], key=lambda v: -float(v[:2] @ to_base))
    pose = make_pose(axes, [c[0], c[1], ctx.table_z])
    for d in dirs:
        wps = knock_over_waypoints(
            pose, np.array([world.obb_extents[0], world.obb_extents[1], world.height]), d, HEIGHT_FRACTION
        )
        wps[:, 2, 3] += ctx.table_z
        if ctx.can_execute is None or ctx.can_execute(wps):
            return ManipulationAction(
                wps,
                kind="knock_over",
                reason=f"{why}; push along ({d[0]:.2f}, {d[1]:.2f})",
                expected_tilt_deg=90.0,
                direction=d,
            ), why
    return None, f"{why}, but no knock-over approach is reachable"
