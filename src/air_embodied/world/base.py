"""The ``World`` interface: what the reconstruction loop needs from a robot with a camera.

``SimWorld`` (MuJoCo) implements it; a real-robot adapter implements the same methods.
Ground-truth methods (``object_mesh_world``, ``render_object_only``) exist only in
simulation and are used for evaluation, never by planners.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class Failure(str, enum.Enum):
    """Why a motion did not happen."""

    UNREACHABLE = "unreachable"  # outside the arm's workspace
    IK_FAILED = "ik_failed"  # no joint solution converged
    COLLISION = "collision"  # every solution or path collides (table, object, itself)
    INVALID = "invalid"  # the request itself is malformed (NaN, not a rigid transform)


@dataclass
class MotionCost:
    """What a motion cost (paper eq. 1): joint-space path length (rad, sum of the L2 norms
    of the measured joint steps), Cartesian path of the tool centre point (m) and
    execution time (s of robot time, settling included)."""

    joint_rad: float = 0.0
    tool_m: float = 0.0
    time_s: float = 0.0

    def __add__(self, other: MotionCost) -> MotionCost:
        return MotionCost(self.joint_rad + other.joint_rad, self.tool_m + other.tool_m, self.time_s + other.time_s)

    def as_dict(self) -> dict:
        return {"joint_rad": self.joint_rad, "tool_m": self.tool_m, "time_s": self.time_s}


@dataclass
class Observation:
    """One RGB-D capture.

    rgb [H,W,3] float32 in [0,1]; depth [H,W] float32 metric planar z (0 = no hit);
    mask [H,W] bool (object pixels); K [3,3] float64; c2w [4,4] float64 achieved pose as
    the robot reports it (forward kinematics of measured joints, OpenCV camera);
    c2w_commanded [4,4] the requested pose; joints [6] rad; robot_mask [H,W] bool: pixels
    showing the robot itself (known from its own model), which may hide the object;
    cost: what the motion cost. On failure the images are None and the robot has not moved.
    """

    success: bool
    c2w_commanded: np.ndarray
    c2w: np.ndarray | None = None
    K: np.ndarray | None = None
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    mask: np.ndarray | None = None
    joints: np.ndarray | None = None
    robot_mask: np.ndarray | None = None
    object_moved: float = 0.0  # m the object was displaced by this motion (should be 0)
    failure: Failure | None = None
    detail: str = ""
    timings: dict = field(default_factory=dict)
    cost: MotionCost = field(default_factory=MotionCost)

    @property
    def pose_error(self) -> tuple[float, float]:
        """(translation m, rotation rad) between commanded and achieved camera pose."""
        from .camera import rotation_angle

        if self.c2w is None:
            return float("nan"), float("nan")
        return float(np.linalg.norm(self.c2w[:3, 3] - self.c2w_commanded[:3, 3])), rotation_angle(
            self.c2w[:3, :3], self.c2w_commanded[:3, :3]
        )


@dataclass
class ManipulationResult:
    """Outcome of an end-effector trajectory.

    success: every waypoint was reached; waypoints_done: how many; settled: the scene came
    to rest within the timeout, after settle_s s; cost: what the motion cost.
    object_before / object_after: the object's true 4x4 world pose, known only in
    simulation: for evaluation and tests, never for planners (the robot learns the
    outcome by re-perceiving the object). For a grasp (``execute_reorientation``): grip,
    what the gripper reported ("held", "grasp_failed", "dropped"); events, what happened
    phase by phase (the robot's own readings); max_penetration_m: how deep the gripper
    ever went into the object (ground truth, for tests).
    """

    success: bool
    object_before: np.ndarray
    object_after: np.ndarray
    failure: Failure | None = None
    detail: str = ""
    waypoints_done: int = 0
    settled: bool = True
    settle_s: float = 0.0
    cost: MotionCost = field(default_factory=MotionCost)
    grip: str = ""
    events: list[str] = field(default_factory=list)
    max_penetration_m: float = 0.0

    @property
    def tilt_deg(self) -> float:
        """Angle between the object's z axis before and after, degrees (> 45: toppled)."""
        from ..geometry import tilt_angle

        return float(np.degrees(tilt_angle(self.object_before[:3, :3], self.object_after[:3, :3])))

    @property
    def displacement(self) -> float:
        return float(np.linalg.norm(self.object_after[:3, 3] - self.object_before[:3, 3]))


class World(Protocol):
    """What the episode uses of a robot with a camera (a real-robot adapter implements
    these). ``get_state`` / ``set_state`` make runs resumable; on a real robot they hold
    whatever the adapter needs to continue (it cannot rewind the physical world)."""

    table_z: float  # height of the support surface in the world frame, m

    def reset(self, obj, pose: np.ndarray | None = None, seed: int = 0) -> None: ...

    def move_camera(self, c2w: np.ndarray) -> Observation: ...

    def plan_camera(self, c2w: np.ndarray) -> tuple[Failure | None, str]: ...

    def capture(self) -> Observation: ...

    def reachable(self, poses: np.ndarray) -> np.ndarray: ...

    def joint_distance(self, poses: np.ndarray) -> np.ndarray: ...

    def motion_time(self, poses: np.ndarray, start: np.ndarray | None = None) -> np.ndarray: ...

    def tcp_reachable(self, waypoints: np.ndarray, gripper_closed: bool = True) -> bool: ...

    def execute_trajectory(self, waypoints: np.ndarray, gripper_closed: bool = True) -> ManipulationResult: ...

    def execute_reorientation(self, waypoints: np.ndarray, phases: tuple[str, ...]) -> ManipulationResult: ...

    def joints(self) -> np.ndarray: ...

    def get_state(self) -> dict: ...

    def set_state(self, state: dict) -> None: ...

    def close(self) -> None: ...


class GroundTruth(Protocol):
    """Simulation-only access to the truth, for evaluation and for tests of estimates."""

    def object_pose(self) -> np.ndarray: ...

    def true_camera_pose(self) -> np.ndarray: ...

    def object_mesh_world(self): ...

    def render_object_only(self, poses: np.ndarray, background=None) -> list: ...
