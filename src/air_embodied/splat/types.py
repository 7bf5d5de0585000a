"""What the rasterizers return, shared by the CPU path (``rasterize``) and the CUDA one
(``gsplat_backend``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor


@dataclass
class RenderOutput:
    """Everything one rasterization pass produces for C cameras.

    colors: [C,H,W,D] blended colours composited over ``backgrounds`` (if given).
    alphas: [C,H,W,1] accumulated opacity, 1 - final transmittance.
    depths: [C,H,W,1] expected camera-frame z in metres (sum w_i z_i / alpha); 0 where
        alpha < 1e-6 (no hit). None unless requested.
    normals: [C,H,W,3] alpha-weighted sum of camera-frame (OpenCV) Gaussian normals, not
        renormalised. None unless requested.
    features: [C,H,W,F] alpha-weighted sum of the extra feature channels, or None.
    meta: per camera lists: ``means2d`` [N,2] pixel-space means (retain_grad'ed when they
        require grad, for densification), ``radii`` [N,2] int, ``depths`` [N] camera z.
    """

    colors: Tensor
    alphas: Tensor
    depths: Tensor | None = None
    normals: Tensor | None = None
    features: Tensor | None = None
    meta: dict = field(default_factory=dict)
