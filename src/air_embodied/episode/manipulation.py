"""What an episode does between a planner's manipulation and the model's update:
execute -> re-perceive -> register (and check) -> more views and again if untrusted.

The chain acts only through what it is given: the world (execution, reachability), a
journaled camera move and a journal for its results, so that a resumed episode replays
it exactly. It decides nothing about the model: the episode merges the captures or, when
the registration is refused, keeps the model as it was (``Episode._manipulate``).
Everything is in the world frame unless named otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..perception import (
    RGBD,
    AcceptPolicy,
    ICPConfig,
    ObjectEstimate,
    RegistrationResult,
    Verdict,
    check_registration,
    estimate_object,
    observed_cloud,
    oriented_normals,
    register,
    tie_axis,
    voxel_downsample,
)
from ..planners import ManipulationAction
from ..splat.trainer import View
from ..world.base import Observation
from . import reperception as rp

# a second look at a near-tie: the best fit turned by these about the axis of the tie
# (``tie_axis``) joins the alternatives, which are then told apart where they differ
# (docs/perception.md, "A second look at a near-tie")
SECOND_LOOK_TURNS_DEG = (30.0, 60.0, 90.0, 120.0, 150.0, 180.0, 210.0, 240.0, 270.0, 300.0, 330.0)
EXTRA_VIEWS = 2  # views taken beyond the re-perception views when a registration is not trusted, before it is refused
REGISTRATION_VOXEL = 0.002  # m: the model's points are thinned to this before registration


def sees_object(obs: Observation) -> bool:
    """Whether a capture succeeded and shows enough of the object to use."""
    return obs.success and int((obs.mask & (obs.depth > 0)).sum()) >= rp.MIN_OBJECT_PIXELS


@dataclass
class Reperception:
    """found: captures that see the object after the manipulation (the first search view
    that found it, then views on a ring around it); spare: [4,4] reachable ring poses not
    visited yet (world), for more views when the registration is not trusted."""

    found: list[Observation] = field(default_factory=list)
    spare: list[np.ndarray] = field(default_factory=list)


@dataclass
class Unregistered:
    """The object after a manipulation whose registration was refused: its pose is unknown,
    so every capture since waits, untrained, for a registration trusted with all of them.

    action: the manipulation as registered (its priors); planned: as planned; grip: the
    gripper's report (a reorientation) or None; T_prev: T_world_object before it [4,4];
    rec: its step record; summary: its entry in the manipulations (updated once it is
    registered); found: the captures since, world frame; kinds: what each of them was
    ("reperception", or "view": a planner's view while the pose was unknown)."""

    action: ManipulationAction
    planned: ManipulationAction
    grip: str | None
    T_prev: np.ndarray
    rec: dict
    summary: dict
    found: list[Observation]
    kinds: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.kinds = self.kinds or ["reperception"] * len(self.found)


@dataclass
class ManipulationChain:
    """move(c2w_world) -> Observation: a journaled camera move; journaled(kind, fn): ``fn()``'s
    result, recorded (or replayed); reachable(poses [N,4,4]) -> [N] bool: the robot's IK;
    radius: the ring's camera distance (m); workspace_xy, table_z: where objects stand (m)."""

    move: Callable[[np.ndarray], Observation]
    journaled: Callable[[str, Callable[[], Any]], Any]
    reachable: Callable[[np.ndarray], np.ndarray]
    radius: float
    workspace_xy: tuple[float, float]
    table_z: float
    seed: int
    accept: AcceptPolicy | None  # None: registrations are not checked against the model

    def reperceive(self, a: ManipulationAction, before: ObjectEstimate, budget: int) -> Reperception:
        """Find the object after ``a`` and view it (at most ``budget`` captures, >= 1);
        ``before``: the object estimate in the world before the manipulation."""
        ws = np.array([*self.workspace_xy, self.table_z])
        if a.expected_center is not None:
            pred = np.asarray(a.expected_center, dtype=np.float64)
        else:
            pred = rp.predicted_center(before.center, before.height, a.direction)
        found: list[Observation] = []
        for pose in rp.search_poses(pred, before.center, ws):
            o = self.move(pose)
            if sees_object(o):
                found.append(o)
                break
        if not found:
            return Reperception()
        seen = estimate_object([RGBD.of(found[0])], support_z=self.table_z)
        long_deg = float(np.degrees(np.arctan2(seen.obb_pose[1, 0], seen.obb_pose[0, 0])))
        towards = rp.expected_up(a)  # the model knows the old top: view it first (its horizontal part)
        ring = np.stack(rp.ring_poses(seen.center, self.radius, long_deg, towards=towards))
        high = np.stack(rp.ring_poses(seen.center, self.radius, long_deg, elev_deg=65.0))
        ring = np.concatenate([ring, high])
        ring = ring[self.reachable(ring)]
        for k, pose in enumerate(ring):
            if len(found) >= budget:
                return Reperception(found, list(ring[k:]))
            o = self.move(pose)
            if sees_object(o):
                found.append(o)
        return Reperception(found, [])

    def more_views(self, r: Reperception, n: int) -> None:
        """Up to ``n`` more captures of the object from ``r``'s spare poses, appended to
        ``r.found`` (the poses tried leave ``r.spare``)."""
        while n > 0 and r.spare:
            o = self.move(r.spare.pop(0))
            if sees_object(o):
                r.found.append(o)
                n -= 1

    def register(
        self,
        a: ManipulationAction,
        found: list[Observation],
        views: list[View],
        render: Callable | None,
        again: bool = False,
    ) -> tuple[RegistrationResult, Verdict | None]:
        """Register the captures ``found`` to the model's points (from its ``views``, object
        frame) and, when ``accept`` is set, check the fits by rendering the model into them
        with ``render`` (``perception.check_registration``; None verdict: not checked)."""
        frames = [RGBD.of(o) for o in found]
        src, src_col, src_eye = observed_cloud(frames)
        tgt, tgt_col, tgt_eye = observed_cloud([RGBD.of(v) for v in views])
        tgt, tgt_col, tgt_eye = voxel_downsample(tgt, REGISTRATION_VOXEL, tgt_col, tgt_eye)
        normals = {"src_normals": oriented_normals(src, src_eye), "tgt_normals": oriented_normals(tgt, tgt_eye)}
        up = rp.expected_up(a)  # e.g. after a topple the up axis points along the push
        kind = "registration_again" if again else "registration"
        R = None if a.expected_rotation is None else np.asarray(a.expected_rotation).T  # world to model
        fit = lambda cfg, start: register(  # noqa: E731
            src,
            src_col,
            tgt,
            tgt_col,
            seed=self.seed,
            expected_up=up,
            expected_rotation=R,
            roll_free=True,  # let go of on the table, it may roll about its up axis
            cfg=cfg,
            start=start,
            **normals,
        )
        reg = self.journaled(kind, lambda: fit(None, None))
        if self.accept is None:
            return reg, None
        check = lambda r, by_contrast: check_registration(  # noqa: E731
            r, frames, render, self.accept, model_points=tgt, by_contrast=by_contrast
        )
        reg, verdict = self.journaled(kind + "_check", lambda: check(reg, False))
        if not verdict.tie:
            return reg, verdict
        # a near-tie: a mug turned about its axis explains nearly as much as the right pose
        # wherever its body is seen, and its handle may lie at a turn no fit started from
        axis = tie_axis(reg, verdict, self.accept)  # None (a shift, not a turn): the principal axes
        axes = None if axis is None else (tuple(float(x) for x in axis),)
        second = ICPConfig(partner_turns_deg=SECOND_LOOK_TURNS_DEG, partner_axes=axes)
        turned = self.journaled(kind + "_turns", lambda: fit(second, reg))
        return self.journaled(kind + "_turns_check", lambda: check(turned, True))
