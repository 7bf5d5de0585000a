"""Finding the object again after a manipulation, and naming what happened to it.

Pure functions of the robot's own knowledge (what it did, what it saw): search poses to
look for the object, views around its new place, and the outcome read from the
estimated motion. The episode executes the poses and registers the views to the model.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import angle_between, look_at, rotation_angle, tilt_angle, transform_points
from ..world.base import Failure

SEARCH_HEIGHT = 0.45  # m above the table for a search view looking straight down
MIN_OBJECT_PIXELS = 20  # fewer object pixels than this: the object is not in view
TOPPLE_DEG = 45.0  # tilt of the object's up axis above which it toppled
SLID_M = 0.01  # displacement above which it slid
SLID_DEG = 10.0  # or a spin about the vertical above this


def search_poses(predicted: np.ndarray, previous: np.ndarray, workspace: np.ndarray) -> list[np.ndarray]:
    """Camera poses looking straight down at the predicted new place of the object, its old
    place, and (higher, a wider look) the workspace centre; world frame, [4,4] each."""
    out = []
    for p, h in ((predicted, SEARCH_HEIGHT), (previous, SEARCH_HEIGHT), (workspace, SEARCH_HEIGHT + 0.2)):
        g = np.array([p[0], p[1], workspace[2]])
        out.append(look_at(g + [0.0, 0.0, h], g, up=(1.0, 0.0, 0.0)))
    return out


def ring_poses(
    center: np.ndarray, radius: float, long_axis_deg: float, base_xy=(0.0, 0.0), elev_deg: float = 40.0, towards=None
) -> list[np.ndarray]:
    """Look-at poses around ``center`` at ``elev_deg``, on the four diagonals of the
    object's footprint (long side at ``long_axis_deg``, world azimuth), so that every view
    sees a side and an end and the views together pin down the pose in all directions
    (views square to a long object leave it free to slide along its length).

    Order: with ``towards`` (a horizontal direction, world), the two diagonals on that
    side first: after a knock-over the object's old top lies along the push, and the
    model knows the top, not the bottom now exposed at the other end. Otherwise, and
    among those two, the diagonal nearest the robot first."""
    az = [math.radians(long_axis_deg + 45 + 90 * k) for k in range(4)]
    to_base = math.atan2(base_xy[1] - center[1], base_xy[0] - center[0])
    near_robot = lambda a: abs(math.remainder(a - to_base, 2 * math.pi))
    if towards is not None and np.linalg.norm(towards[:2]) > 1e-9:
        t = math.atan2(towards[1], towards[0])
        order = sorted(
            range(4), key=lambda k: (abs(math.remainder(az[k] - t, 2 * math.pi)) > math.pi / 2, near_robot(az[k]))
        )
    else:
        first = int(np.argmin([near_robot(a) for a in az]))
        order = [(first + k) % 4 for k in (0, 2, 1, 3)]
    e = math.radians(elev_deg)
    out = []
    for k in order:
        a = az[k]
        eye = center + radius * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        out.append(look_at(eye, center))
    return out


def fall_direction(direction, expected_tilt_deg: float) -> np.ndarray | None:
    """The horizontal unit direction the object should fall along when the action expects
    a topple (after it, its up axis points that way), else None."""
    if direction is None or expected_tilt_deg <= TOPPLE_DEG:
        return None
    d = np.array([direction[0], direction[1], 0.0])
    n = float(np.linalg.norm(d))
    return d / n if n > 1e-9 else None


def expected_up(action) -> np.ndarray | None:
    """Where the model's up axis should point after a manipulation (world, unit), if the
    action says: a reorientation plans it, a knock-over falls along the push (its
    ``fall_direction``); None when no one knows."""
    if action.expected_up is not None:
        u = np.asarray(action.expected_up, dtype=np.float64)
        return u / np.linalg.norm(u)
    return fall_direction(action.direction, action.expected_tilt_deg)


def not_executed(kind: str, failure: Failure | None) -> str:
    """The outcome of a manipulation the robot's planner refused before anything moved
    (why not: ``failure``): a grasp "collided" or was "not_reachable"; any other kind
    "not_executed"."""
    if kind != "reorient":
        return "not_executed"
    return "collided" if failure is Failure.COLLISION else "not_reachable"


REORIENTED_DEG = 30.0  # the up axis within this of the planned one: the turn went as planned
TURNED_DEG = 20.0  # a tilt above this that is not the planned one: turned partly


def reorientation_outcome(
    grip: str, T_before: np.ndarray, T_after: np.ndarray, planned_up: np.ndarray, center_obj: np.ndarray
) -> tuple[str, float, float]:
    """(label, tilt deg, displacement m) of a pick-turn-place from the gripper's report
    (``grip``) and the estimated motion. Labels: "grasp_failed" and "dropped" (as the
    gripper reported), "reoriented" (the model's up axis within REORIENTED_DEG of
    ``planned_up``, world), "turned_partly" (tilted by more than TURNED_DEG, otherwise),
    "slid", "not_moved"."""
    label, tilt, disp = outcome(T_before, T_after, center_obj)
    if grip in ("grasp_failed", "dropped"):
        return grip, tilt, disp
    if math.degrees(angle_between(T_after[:3, 2], planned_up)) <= REORIENTED_DEG:
        return "reoriented", tilt, disp
    if tilt > TURNED_DEG:
        return "turned_partly", tilt, disp
    return ("slid" if label == "slid" else "not_moved"), tilt, disp


def predicted_center(center_world: np.ndarray, height: float, direction: np.ndarray | None) -> np.ndarray:
    """Where a knocked-over object's centre should land: about half its height further
    along the push (it turns about its far bottom edge)."""
    if direction is None:
        return center_world.copy()
    d = np.array([direction[0], direction[1], 0.0])
    return center_world + d / max(np.linalg.norm(d), 1e-9) * height / 2


def outcome(T_before: np.ndarray, T_after: np.ndarray, center_obj: np.ndarray) -> tuple[str, float, float]:
    """(label, tilt deg, displacement m) of an estimated object motion. Labels: "toppled"
    (its up axis turned by more than TOPPLE_DEG), "slid", "not_moved"."""
    tilt = math.degrees(tilt_angle(T_before[:3, :3], T_after[:3, :3]))
    disp = float(
        np.linalg.norm(transform_points(T_after, center_obj[None]) - transform_points(T_before, center_obj[None]))
    )
    spin = math.degrees(rotation_angle(T_before[:3, :3], T_after[:3, :3]))
    if tilt > TOPPLE_DEG:
        return "toppled", tilt, disp
    if disp > SLID_M or spin > SLID_DEG:
        return "slid", tilt, disp
    return "not_moved", tilt, disp
