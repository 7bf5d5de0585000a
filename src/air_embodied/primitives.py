"""Manipulation primitives: tool-centre-point waypoints for pushing or knocking over an object.

Pure functions of the object's pose and size; execute them with
``World.execute_trajectory`` (tool-centre-point poses, tool z = approach axis).
"""

from __future__ import annotations

import numpy as np


def push_waypoints(
    object_pose: np.ndarray,
    extents: np.ndarray,
    direction,
    height: float,
    travel: float = 0.06,
    approach: float = 0.1,
    pitch_deg: float = 40.0,
    retreat: float = 0.0,
) -> np.ndarray:
    """TCP poses [3,4,4]: stand-off, contact, and ``travel`` m past the object centre; with
    ``retreat`` > 0 a fourth that lifts the tool by that much (and 5 cm back), clear of
    the object, so that the arm can move on.

    Args:
        object_pose: 4x4 world pose of the object (frame at the bottom centre).
        extents: [3] bounding-box size of the object in its frame, m.
        direction: horizontal push direction in the world (normalised here).
        height: contact height above the table, m (about 2/3 of a tall object's height
            knocks it over; low on a squat object slides it).
        pitch_deg: the tool points this much below horizontal, which keeps the wrist
            clear of the table at low contact heights.
    """
    d = np.asarray(direction, dtype=np.float64).copy()
    d[2] = 0.0
    if np.linalg.norm(d) < 1e-9:
        raise ValueError("push direction must have a horizontal component")
    d /= np.linalg.norm(d)
    p = np.radians(pitch_deg)
    z_t = np.cos(p) * d + np.sin(p) * np.array([0.0, 0.0, -1.0])
    side = np.cross([0.0, 0.0, 1.0], d)
    x_t = np.cross(side, z_t)
    x_t /= np.linalg.norm(x_t)
    R = np.stack([x_t, np.cross(z_t, x_t), z_t], axis=1)
    c = np.asarray(object_pose)[:3, 3]
    # half the object's footprint along the push direction (its frame may be rotated)
    ext_world = np.abs(np.asarray(object_pose)[:3, :3]) @ np.asarray(extents)
    half = 0.5 * float(np.abs(ext_world[:2]) @ np.abs(d[:2]))
    out = []
    for s in (-half - approach, -half - 0.02, travel):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [c[0] + s * d[0], c[1] + s * d[1], height]
        out.append(T)
    if retreat > 0:
        T = out[-1].copy()
        T[:3, 3] += np.array([0.0, 0.0, retreat]) - 0.05 * d
        out.append(T)
    return np.stack(out)


def knock_over_waypoints(
    object_pose: np.ndarray, extents: np.ndarray, direction, height_fraction: float = 2 / 3, retreat: float = 0.1
) -> np.ndarray:
    """Push at ``height_fraction`` of the object's height, far enough past the centre to
    topple it, then lift the tool clear (``retreat`` m)."""
    ext_world = np.abs(np.asarray(object_pose)[:3, :3]) @ np.asarray(extents)
    return push_waypoints(
        object_pose, extents, direction, height=float(ext_world[2]) * height_fraction, travel=0.12, retreat=retreat
    )
