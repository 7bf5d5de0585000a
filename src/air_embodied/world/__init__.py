"""The simulated tabletop world: MuJoCo UR5e with a wrist RGB-D camera, objects, physics.

Knows nothing about Gaussians: it moves a camera, captures images and pushes objects.
"""

import os

# Offscreen rendering by default (read by MuJoCo at import): EGL works headless on CPU
# (Mesa) and on NVIDIA GPUs; users with a display or OSMesa set MUJOCO_GL themselves.
os.environ.setdefault("MUJOCO_GL", "egl")

from .base import Failure, ManipulationResult, Observation, World
from .camera import CameraConfig, look_at
from .objects import PROCEDURAL_OBJECTS, ObjectError, TexturedMesh, get_object, load_mesh
from .sim import SimWorld, WorldConfig

__all__ = [
    "CameraConfig",
    "Failure",
    "ManipulationResult",
    "Observation",
    "ObjectError",
    "PROCEDURAL_OBJECTS",
    "SimWorld",
    "TexturedMesh",
    "World",
    "WorldConfig",
    "get_object",
    "load_mesh",
    "look_at",
]
