"""The planner interface: given the model, the candidates and the budget, choose actions.

Planners see observations (through the trainer's views), the model, the perceived
object and candidate poses, and return actions; they never touch the world or its ground
truth. Everything is in the object frame (the world frame as it was when the object was
first seen) except where a field says otherwise; ``T_world_object`` is the robot's
current estimate of where that frame is now.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..perception import ObjectEstimate
from ..splat.trainer import Trainer


@dataclass
class ViewAction:
    """Move the camera to ``c2w`` ([4,4] OpenCV, object frame); ``candidate`` indexes the
    candidate set."""

    c2w: np.ndarray
    candidate: int | None = None
    score: float | None = None


@dataclass
class ManipulationAction:
    """Execute tool-centre-point ``waypoints`` [M,4,4] in the **world** frame (e.g. knock
    the object over). kind: "knock_over" | "push" | "reorient"; expected_tilt_deg: the
    tilt the planner expects (> 45: a topple); direction: horizontal push direction
    (world). A reorientation (``grasps.Reorientation``) also has: phases, one name per
    waypoint (the gripper's actions between them); expected_up [3], where the object's up
    axis should point after it, expected_rotation [3,3], the model-to-world rotation it
    should have then, and expected_center [3], where it should be (world);
    turn_deg, the planned turn about the grasp axis; grasp: its width, quality and pose
    (for the log)."""

    waypoints: np.ndarray
    kind: str = "knock_over"
    reason: str = ""
    expected_tilt_deg: float = 90.0
    direction: np.ndarray | None = None
    phases: tuple[str, ...] | None = None
    expected_up: np.ndarray | None = None
    expected_rotation: np.ndarray | None = None
    expected_center: np.ndarray | None = None
    turn_deg: float | None = None
    grasp: dict | None = None


Action = ViewAction | ManipulationAction


@dataclass(kw_only=True)
class PlanContext:
    """What a planner may look at.

    candidates [M,4,4] camera poses (object frame); available [M] bool (reachable now, not
    used, not failed); trainer: the model and the views so far (object frame); K [3,3],
    width, height: the camera used for scoring; center [3], radius: the perceived object's
    bounding sphere (m, object frame); budget_left: views still to capture; rng: the
    planner's random generator; step: index of the pick. estimate: the perceived object
    (object frame); T_world_object [4,4]: the estimated object-to-world transform;
    manipulations_left: manipulation budget; views_total: the whole view budget;
    can_execute(waypoints_world) -> bool: the robot's own kinematic check of a TCP path
    (fingers closed, for a push); can_grasp(waypoints_world): the same with the fingers open;
    table_z: the support height in the world; manipulations_done: how many were executed.
    reachable(world_poses [N,4,4]) -> [N] bool and joint_distance(world_poses) -> [N] rad
    (inf: unreachable): the robot's own IK from its current joints; motion_time(world_poses,
    start world pose or None) -> [N] s (inf: no path): its motion planner's estimate of the
    move (``World.motion_time``). last_manipulation: the
    observed outcome of the last manipulation (kind, outcome, tilt_deg, displacement_m,
    registration_fitness; estimates, no ground truth) or None. reperception_views: the
    captures the episode makes after each manipulation (they count as views).
    """

    candidates: np.ndarray
    available: np.ndarray
    trainer: Trainer
    K: np.ndarray
    width: int
    height: int
    center: np.ndarray
    radius: float
    budget_left: int
    rng: np.random.Generator
    step: int
    estimate: ObjectEstimate | None = None
    T_world_object: np.ndarray = field(default_factory=lambda: np.eye(4))
    manipulations_left: int = 0
    views_total: int = 0
    can_execute: Callable[[np.ndarray], bool] | None = None
    can_grasp: Callable[[np.ndarray], bool] | None = None
    table_z: float = 0.0
    manipulations_done: int = 0
    reachable: Callable[[np.ndarray], np.ndarray] | None = None
    joint_distance: Callable[[np.ndarray], np.ndarray] | None = None
    motion_time: Callable[[np.ndarray, np.ndarray | None], np.ndarray] | None = None
    last_manipulation: dict | None = None
    reperception_views: int = 3


@dataclass
class ViewCheck:
    """A planner's verdict on an executed view (closed loop). move: a corrective command
    [4,4] (object frame) or None to accept; c2w_train: the pose to train the view with
    (object frame) or None for the reported one; aligned: where the check estimates the
    camera truly was (object frame) or None; record: what was compared (for the log)."""

    move: np.ndarray | None = None
    c2w_train: np.ndarray | None = None
    record: dict = field(default_factory=dict)
    aligned: np.ndarray | None = None


@dataclass
class Decision:
    """What a planner chose at one ``select``. actions: at most k, in order (empty: the
    planner stops); note: a line for the run log (why it did or did not do something), or
    ""; scores: [M] every candidate's score at this pick (-inf: not scored), for the log
    and the viewer, or None for planners that do not score candidates."""

    actions: list[Action] = field(default_factory=list)
    note: str = ""
    scores: np.ndarray | None = None


@dataclass(frozen=True, kw_only=True)
class PlannerSetup:
    """What an episode tells a planner when it makes one (``Planner.from_setup``): the
    episode's seed; fisher_samples: the profile's Hutchinson probes (FisherRF on CUDA);
    reasoner: the agent's backend ("rule" or "openai") and llm its settings
    (``agent.llm.LLMConfig`` fields, or {"replay": RUN_DIR}); run_dir: the episode's
    directory, for planners that keep their own files (None: keep none)."""

    seed: int = 0
    fisher_samples: int = 64
    reasoner: str = "rule"
    llm: dict[str, Any] = field(default_factory=dict)
    run_dir: Path | None = None


class Planner(ABC):
    """A next-best-view planner. ``name``: what ``--planner`` calls it;
    ``takes_reasoner``: whether it has a reasoner (``--reasoner`` applies to it)."""

    name: ClassVar[str] = ""
    takes_reasoner: ClassVar[bool] = False

    @classmethod
    def from_setup(cls, setup: PlannerSetup) -> Planner:
        """The planner an episode runs (default: the class's own defaults)."""
        return cls()

    def reset(self, ctx: PlanContext) -> None:
        """Called once, after the initial views, before the first ``select``."""

    @abstractmethod
    def select(self, ctx: PlanContext, k: int = 1) -> Decision:
        """Choose up to ``k`` actions."""

    def object_moved(self, ctx: PlanContext) -> None:
        """Called after a manipulation was executed and the object re-perceived; ``ctx``
        holds the new availability of the candidates."""

    def verify_view(
        self, ctx: PlanContext, action: ViewAction, capture, commanded: np.ndarray, moves_done: int
    ) -> ViewCheck | None:
        """Closed loop: check an executed view. ``capture``: the ``RGBD`` with its reported
        pose in the object frame; ``commanded`` [4,4]: the last command (object frame).
        None: no check (the baselines)."""
        return None

    def summary(self) -> dict:
        """What the planner adds to the episode's ``metrics.json`` (JSON-ready; default none)."""
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


def best_available(scores: np.ndarray, ctx: PlanContext, k: int) -> list[ViewAction]:
    """The k highest-scoring available candidates (ties: lowest index)."""
    s = np.where(ctx.available, scores, -np.inf)
    order = np.argsort(-s, kind="stable")[: min(k, int(ctx.available.sum()))]
    return [ViewAction(ctx.candidates[i], int(i), float(s[i])) for i in order]
