"""Pure-numpy geometry in the project's conventions: rigid transforms, cameras, spheres.

No MuJoCo and no torch here, so perception, planners and the agent can use it without
importing the simulator. Conventions: metres and radians; 4x4 float64 homogeneous
transforms ``T_a_b`` map frame-b coordinates to frame a; cameras are OpenCV
(x right, y down, z forward) camera-to-world poses ``c2w``.
"""

from __future__ import annotations

import math

import numpy as np


# ---------------------------------------------------------------------------------- SE(3)
def make_pose(R: np.ndarray | None = None, t=None) -> np.ndarray:
    """4x4 transform from a rotation [3,3] (default identity) and a translation [3]."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (exact: R^T, -R^T t)."""
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points [N,3]."""
    return np.asarray(p, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def axis_angle(axis, angle: float) -> np.ndarray:
    """[3,3] rotation by ``angle`` rad about ``axis`` (normalised here; Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def rotation_about(axis, angle: float, point) -> np.ndarray:
    """[4,4] rotation by ``angle`` rad about the line through ``point`` [3] along ``axis``."""
    R = axis_angle(axis, angle)
    p = np.asarray(point, dtype=np.float64)
    return make_pose(R, p - R @ p)


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid [3], axes [3,3]) of ``points`` [N,3]: the covariance's unit eigenvectors as
    columns, in order of increasing spread."""
    c = points.mean(0)
    return c, np.linalg.eigh(np.cov((points - c).T))[1]


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector [3] (rad)."""
    th = float(np.linalg.norm(w))
    return np.eye(3) if th < 1e-12 else axis_angle(w / th, th)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector [3] (axis x angle, rad) of a rotation matrix (inverse of ``so3_exp``)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle in radians of the relative rotation Ra^T Rb."""
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(math.acos(max(-1.0, min(1.0, c))))


def angle_between(a, b) -> float:
    """Angle in radians between two non-zero 3-vectors (normalised here)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    c = float(a @ b) / (float(np.linalg.norm(a)) * float(np.linalg.norm(b)))
    return float(math.acos(max(-1.0, min(1.0, c))))


def tilt_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle in radians between the z axes of two rotations (how far an object's up axis
    turned: above ~45 deg it toppled)."""
    return float(math.acos(max(-1.0, min(1.0, float(Ra[:, 2] @ Rb[:, 2])))))


def pose_error(T_est: np.ndarray, T_true: np.ndarray, at=None) -> tuple[float, float]:
    """(translation m, rotation rad) of the error E = T_est^-1 T_true.

    The translation is the displacement that E gives the point ``at`` (a point of the
    frame both transforms map from; default its origin): for an object-frame pose, pass
    the object's centre so the figure does not grow with the distance to the origin.
    """
    E = inverse(T_est) @ T_true
    p = np.zeros(3) if at is None else np.asarray(at, dtype=np.float64)
    return float(np.linalg.norm(E[:3, :3] @ p + E[:3, 3] - p)), rotation_angle(np.eye(3), E[:3, :3])


def check_rigid(T, name: str = "pose") -> str | None:
    """None if ``T`` is a finite 4x4 rigid transform with a proper rotation, else why not."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return f"{name} must be a finite 4x4 matrix"
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
        return f"{name} rotation is not a proper rotation matrix"
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        return f"{name} last row must be 0 0 0 1, got {T[3].tolist()}"
    return None


# ---------------------------------------------------------------------------------- cameras
def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world pose at ``eye`` looking at ``target`` (z forward, y down)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight along up: pick any x
        x = np.cross(z, (1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """Flip y and z axes: OpenCV camera-to-world -> OpenGL/nerfstudio camera-to-world."""
    return c2w @ np.diag([1.0, -1.0, -1.0, 1.0])


def backproject(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Points [M,3] (frame of ``c2w``) of pixels with depth > 0 (and mask); planar-z depth, m."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    sel = depth > 0
    if mask is not None:
        sel &= mask
    z = depth[sel]
    x = (u[sel] + 0.5 - K[0, 2]) / K[0, 0] * z
    y = (v[sel] + 0.5 - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z], 1)
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N,2] (u, v; pixel centres at +0.5) and camera depth [N] of points."""
    w2c = inverse(c2w)
    pc = transform_points(w2c, points)
    z = pc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.stack([K[0, 0] * pc[:, 0] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs + K[1, 2]], 1)
    return uv, z


# ---------------------------------------------------------------------------------- spheres
def fibonacci_sphere(
    n: int, radius: float, center, min_elev_deg: float = -90.0, max_elev_deg: float = 90.0, seed: int | None = None
) -> np.ndarray:
    """[n,3] points spread evenly on the sphere band between two elevations."""
    lo, hi = math.sin(math.radians(min_elev_deg)), math.sin(math.radians(max_elev_deg))
    i = np.arange(n) + 0.5
    zs = lo + (hi - lo) * i / n
    phi = i * math.pi * (3 - math.sqrt(5))
    if seed is not None:
        phi = phi + np.random.default_rng(seed).uniform(0, 2 * math.pi)
    r = np.sqrt(1 - zs**2)
    return np.asarray(center) + radius * np.stack([r * np.cos(phi), r * np.sin(phi), zs], 1)


def sphere_poses(
    center, radius: float, n: int, min_elev_deg: float = 10.0, max_elev_deg: float = 75.0, seed: int | None = None
) -> np.ndarray:
    """[n,4,4] OpenCV camera poses on a sphere band, all looking at ``center``."""
    pts = fibonacci_sphere(n, radius, center, min_elev_deg, max_elev_deg, seed=seed)
    return np.stack([look_at(p, center) for p in pts])


def random_sphere_poses(n: int, radius: float, center, seed: int) -> np.ndarray:
    """[n,4,4] look-at poses at directions drawn uniformly on the whole sphere (seeded)."""
    d = np.random.default_rng(seed).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    center = np.asarray(center, dtype=np.float64)
    return np.stack([look_at(center + radius * v, center) for v in d])


def farthest_point_order(positions: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices of ``k`` positions [N,3] chosen greedily to be far from each other."""
    k = min(k, len(positions))
    chosen = [start]
    d = np.linalg.norm(positions - positions[start], axis=1)
    while len(chosen) < k:
        i = int(d.argmax())
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(positions - positions[i], axis=1))
    return np.asarray(chosen)
