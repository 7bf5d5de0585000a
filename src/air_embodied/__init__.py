"""AIR-Embodied: active 3D Gaussian Splatting reconstruction with an embodied agent.

Layers (imports point downward only): ``splat`` (Gaussians, rasterizer, trainer) and
``world`` (MuJoCo tabletop, robot, camera, objects) are independent foundations; planners,
the episode, evaluation and the CLI sit on top of them.
"""

__version__ = "0.1.0"
