"""Pinhole camera configuration in the project's conventions (docs/architecture.md).

OpenCV camera frame (x right, y down, z forward); poses are camera-to-world 4x4 float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import backproject, fibonacci_sphere, look_at, opencv_to_opengl, rotation_angle  # noqa: F401  (re-exported)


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
