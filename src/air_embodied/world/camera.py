"""Pinhole camera helpers in the project's conventions (DESIGN §3).

OpenCV camera frame (x right, y down, z forward); poses are camera-to-world 4x4 float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraConfig:
    """Wrist camera. D455-like: 58 degrees vertical field of view (its depth FOV is
    87 x 58 degrees); square images by default. Resolution 64-640 px per side."""

    width: int = 128
    height: int = 128
    fovy_deg: float = 58.0
    znear: float = 0.01  # m
    zfar: float = 4.0  # m

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not 16 <= int(v) <= 2048:
                raise ValueError(f"camera {name} must be 16..2048 px (64-640 is the tested range), got {v}")
        if not 5.0 <= self.fovy_deg <= 150.0:
            raise ValueError(f"camera fovy_deg must be 5..150, got {self.fovy_deg}")

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics; fx = fy = (H/2)/tan(fovy/2), principal point at the image centre."""
        f = 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2)
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])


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
    """World points [M,3] of pixels with depth > 0 (and mask), planar-z depth in metres."""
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


def fibonacci_sphere(n: int, radius: float, center, min_elev_deg: float = -90.0, max_elev_deg: float = 90.0, seed: int | None = None) -> np.ndarray:
    """[n,3] points spread evenly on the sphere band between two elevations."""
    lo, hi = math.sin(math.radians(min_elev_deg)), math.sin(math.radians(max_elev_deg))
    i = np.arange(n) + 0.5
    zs = lo + (hi - lo) * i / n
    phi = i * math.pi * (3 - math.sqrt(5))
    if seed is not None:
        phi = phi + np.random.default_rng(seed).uniform(0, 2 * math.pi)
    r = np.sqrt(1 - zs**2)
    return np.asarray(center) + radius * np.stack([r * np.cos(phi), r * np.sin(phi), zs], 1)


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle in radians of the relative rotation Ra^T Rb."""
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(math.acos(max(-1.0, min(1.0, c))))
