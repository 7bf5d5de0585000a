"""Shading by the world's fixed lights, for a model whose object turns.

A room's lights do not move with the object: after a knock-over, a face that was lit by
the key light may face the fill light, and the same surface is seen in two shadings.
Plain 3DGS colours (SH in the view direction) cannot tell that from texture and average
the two. Here each Gaussian's colour is its own (SH) colour times a shading factor

    S(n_w) = max(1 + sum_k l_k b_k(n_w), S_MIN)

a low-order polynomial in the Gaussian's normal in the *world* frame, n_w = R n, where n is
its normal in the model's (object) frame and R the object-to-world rotation of the pose
the object was in when the view was taken (known from registration). The light
coefficients l are shared by all Gaussians and views (the world's lighting is one) and
fitted jointly with the Gaussians. With R = I for every view (no manipulation) the factor
is absorbed by the colours; it is fitted once the same surface is seen under two poses.
Evaluation renders the model in the first pose (R = I), as the ground truth is rendered.

``b`` is the real SH basis without its constant term: degree 1 (x, y, z), the irradiance of
one distant light up to a constant; degree 2 adds the five quadratic terms (Ramamoorthi and
Hanrahan's nine-term irradiance model, 2001, with the constant fixed at 1 so that the
overall brightness stays in the colours).

The factor multiplies the colour exactly through the SH coefficients, so the rasterizer's
SH path (and its compiled kernel) is unchanged: with c = max(sh + 0.5, 0) and S > 0,
S c = max(S sh + 0.5 S, 0), i.e. sh0' = S sh0 + (S - 1) 0.5 / C0 and shN' = S shN.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .projection import quat_to_rotmat
from .sh import C0

S_MIN = 0.05  # the shading factor's floor (it must stay positive for the exact SH scaling)


def basis_size(degree: int) -> int:
    """Number of light coefficients for a shading ``degree`` (0: none, 1: 3, 2: 8)."""
    if degree not in (0, 1, 2):
        raise ValueError(f"shading degree must be 0 (off), 1 or 2, got {degree}")
    return {0: 0, 1: 3, 2: 8}[degree]


def normal_basis(n: Tensor, degree: int) -> Tensor:
    """[N, basis_size(degree)] the SH basis without its constant, at unit normals n [N,3]."""
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    cols = [x, y, z]
    if degree == 2:
        cols += [x * y, y * z, x * z, x * x - y * y, 3 * z * z - 1]
    return torch.stack(cols[: basis_size(degree)], -1)


def shading_factor(normals_world: Tensor, light: Tensor, degree: int) -> Tensor:
    """[N] the shading factor S at world-frame unit normals [N,3] for light coefficients
    ``light`` [basis_size(degree)]."""
    return torch.clamp_min(1.0 + normal_basis(normals_world, degree) @ light, S_MIN)


def gaussian_normals(means: Tensor, quats: Tensor, scales: Tensor, camera: Tensor) -> Tensor:
    """[N,3] each Gaussian's normal (the axis of its smallest scale, PGSR's), turned to face
    the camera centre ``camera`` [3]; model frame. Detached: the shading fits the lights
    and the colours, not the Gaussians' orientation."""
    with torch.no_grad():
        R = quat_to_rotmat(quats)
        k = scales.argmin(-1)
        n = R[torch.arange(len(k)), :, k]
        flip = ((camera.to(n.dtype) - means) * n).sum(-1) < 0
        return torch.where(flip[:, None], -n, n)


def shade_sh(sh: Tensor, S: Tensor) -> Tensor:
    """SH coefficients [N,K,3] whose colour is S [N] times that of ``sh`` (exact for S > 0)."""
    out = sh * S[:, None, None]
    return torch.cat([out[:, :1] + ((S - 1.0) * (0.5 / C0))[:, None, None], out[:, 1:]], 1)
