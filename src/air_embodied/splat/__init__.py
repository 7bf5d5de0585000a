"""Gaussian splatting engine: Gaussians, rasterizer backends, trainer, PLY I/O.

Knows nothing about robots: inputs are camera poses, intrinsics and images.
"""

from .rasterize import RenderOutput, gsplat_available, rasterization

__all__ = ["RenderOutput", "gsplat_available", "rasterization"]
