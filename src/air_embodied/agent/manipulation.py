"""Stage II, manipulation synthesis: a contact point and approach scored on the estimated
geometry (phi_a), searched greedily for an executable waypoint set.

Candidates: 8 horizontal push directions (both ways along the footprint's long and short
sides and the 4 diagonals) x contact heights (the reasoner's, and 0.1 of the height below
and above). Each gets

    phi_a = margin + 0.5 exposed_seen + 0.2 toward_base + 0.5 agree - 1.0 tried

margin = (mu h_c - w_d / 2) / h: the static tipping margin of a push at height h_c on a
footprint w_d wide along the push (``planners.knock``; < 0: it would slide, dropped for a
knock-over); exposed_seen: the share of reachable map samples in the direction the
exposed face will face (a topple about the far edge turns the bottom to face -push: a face
turned away from the robot cannot be viewed); toward_base: the cosine between the push and the direction to the robot's
base (the object falls nearer the robot and stays reachable); agree: the cosine with the
reasoner's direction, if it gave one; tried: 1 for a direction already tried. In order of
phi_a, the first whose tool path the robot's IK can execute (stand-off, contact, push
through, retreat: ``primitives.knock_over_waypoints`` / ``push_waypoints``) wins. The
world times the joint path with a jerk-limited profile on the collision-checked segments
(``World.execute_trajectory``, ``world/trajectory.py``; docs/agent.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry import make_pose
from ..perception import ObjectEstimate
from ..planners.knock import FRICTION
from ..primitives import knock_over_waypoints, push_waypoints
from .schema import ManipulationPlan


@dataclass
class ManipulationCandidate:
    direction: np.ndarray  # [3] world, horizontal unit
    height_fraction: float
    phi_a: float
    contact_world: np.ndarray  # [3]
    waypoints: np.ndarray | None = None


def _footprint_width(world: ObjectEstimate, d: np.ndarray) -> float:
    ax = world.obb_pose[:3, :3]
    return float(abs(ax[:2, 0] @ d[:2]) * world.obb_extents[0] + abs(ax[:2, 1] @ d[:2]) * world.obb_extents[1])


def score_candidates(
    world: ObjectEstimate,
    plan: ManipulationPlan,
    table_z: float,
    base_xy=(0.0, 0.0),
    tried: list[np.ndarray] = (),
    mu: float = FRICTION,
    seen: Callable[[np.ndarray], float] | None = None,
) -> list[ManipulationCandidate]:
    """Every candidate with its phi_a, best first (see module docstring). ``world``: the
    estimated object in the world frame (z up); seen(direction_world) -> 0..1: how much of
    the map's reachable views look from that direction."""
    ax = world.obb_pose[:3, :3]
    c = world.obb_pose[:3, 3]
    long, short = np.array([*ax[:2, 0], 0.0]), np.array([*ax[:2, 1], 0.0])
    dirs = [long, -long, short, -short, long + short, long - short, -long + short, -long - short]
    dirs = [d / np.linalg.norm(d) for d in dirs]
    to_base = np.array([*(np.asarray(base_xy, float) - c[:2]), 0.0])
    to_base /= max(np.linalg.norm(to_base), 1e-9)
    want = (
        None
        if plan.direction is None
        else np.array([plan.direction[0], plan.direction[1], 0.0]) / np.hypot(*plan.direction[:2])
    )
    fracs = sorted({round(min(max(plan.contact_height + dh, 0.2), 0.95), 3) for dh in (0.0, -0.1, 0.1)})
    h = world.height
    out = []
    for d in dirs:
        w = _footprint_width(world, d)
        for f in fracs:
            margin = (mu * f * h - w / 2) / h
            if plan.kind == "knock_over" and margin <= 0:
                continue
            phi = (
                margin
                + (0.5 * seen(-d) if seen is not None and plan.kind == "knock_over" else 0.0)
                + 0.2 * float(d @ to_base)
                + (0.5 * float(d @ want) if want is not None else 0.0)
                - (1.0 if any(float(d @ t) > 0.9 for t in tried) else 0.0)
            )
            out.append(
                ManipulationCandidate(d, f, phi, np.array([c[0] - d[0] * w / 2, c[1] - d[1] * w / 2, table_z + f * h]))
            )
    return sorted(out, key=lambda m: -m.phi_a)


def synthesize_manipulation(
    world: ObjectEstimate,
    plan: ManipulationPlan,
    table_z: float,
    can_execute: Callable[[np.ndarray], bool] | None,
    base_xy=(0.0, 0.0),
    tried: list[np.ndarray] = (),
    max_checks: int = 12,
    seen: Callable[[np.ndarray], float] | None = None,
) -> tuple[ManipulationCandidate | None, list[ManipulationCandidate]]:
    """The best executable candidate (with its waypoints [M,4,4], world) or None, and all
    candidates scored."""
    cands = score_candidates(world, plan, table_z, base_xy, tried, seen=seen)
    pose = make_pose(world.obb_pose[:3, :3], [world.obb_pose[0, 3], world.obb_pose[1, 3], table_z])
    ext = np.array([world.obb_extents[0], world.obb_extents[1], world.height])
    for m in cands[:max_checks]:
        if plan.kind == "knock_over":
            wps = knock_over_waypoints(pose, ext, m.direction, m.height_fraction)
        else:
            wps = push_waypoints(
                pose, ext, m.direction, height=m.height_fraction * world.height, travel=0.06, retreat=0.1
            )
        wps[:, 2, 3] += table_z
        if can_execute is None or can_execute(wps):
            m.waypoints = wps
            return m, cands
    return None, cands
