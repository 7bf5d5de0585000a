"""The Gaussian model: raw (unconstrained) parameters and their activations.

Parameters are stored as 3DGS stores them: means (m, world frame), quaternions (w,x,y,z,
unnormalised), log-scales, opacity logits, SH coefficients split into the DC term
``sh0`` [N,1,3] and the higher bands ``shN`` [N,K-1,3].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from .sh import num_sh_bases, rgb_to_sh0

PARAM_NAMES = ("means", "quats", "scales", "opacities", "sh0", "shN")


@dataclass
class Gaussians:
    """N Gaussians with raw parameters (each a leaf tensor).

    means [N,3] m; quats [N,4]; scales [N,3] log of std-dev in m; opacities [N] logit;
    sh0 [N,1,3]; shN [N,(d+1)^2-1,3] for SH degree d.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    sh0: Tensor
    shN: Tensor

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return int(round((self.shN.shape[1] + 1) ** 0.5)) - 1

    def params(self) -> dict[str, Tensor]:
        return {k: getattr(self, k) for k in PARAM_NAMES}

    def activated(self) -> dict[str, Tensor]:
        """Inputs for ``rasterization``: means, quats, scales (m), opacities [0,1], colors (SH)."""
        return {
            "means": self.means,
            "quats": self.quats,
            "scales": torch.exp(self.scales),
            "opacities": torch.sigmoid(self.opacities),
            "colors": torch.cat([self.sh0, self.shN], dim=1),
        }

    def detach(self) -> Gaussians:
        return Gaussians(**{k: v.detach().clone() for k, v in self.params().items()})

    def to(self, device: torch.device | str) -> Gaussians:
        return Gaussians(**{k: v.to(device) for k, v in self.params().items()})


def rotmat_to_quat(R: Tensor) -> Tensor:
    """[N,3,3] rotation matrices -> [N,4] unit quaternions (w,x,y,z), w >= 0."""
    m = R
    t = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # [N,4 candidates,4]; the one with the largest norm is numerically best
    cands = torch.stack(
        [
            torch.stack([1 + t, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
            torch.stack(
                [
                    m[:, 2, 1] - m[:, 1, 2],
                    1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                    m[:, 0, 1] + m[:, 1, 0],
                    m[:, 0, 2] + m[:, 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 0, 1] + m[:, 1, 0],
                    1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
                    m[:, 1, 2] + m[:, 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 1, 0] - m[:, 0, 1],
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 1, 2] + m[:, 2, 1],
                    1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
                ],
                -1,
            ),
        ],
        dim=1,
    )
    best = cands.norm(dim=-1).argmax(dim=1)
    q = cands[torch.arange(R.shape[0]), best]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[:, :1] < 0, -q, q)


def from_points(
    points: np.ndarray | Tensor,
    colors: np.ndarray | Tensor,
    sh_degree: int = 3,
    opacity: float = 0.1,
    scale_factor: float = 1.0,
    dtype=torch.float32,
) -> Gaussians:
    """Initialise isotropic Gaussians on a coloured point cloud (as 3DGS does).

    Args:
        points: [N,3] world-frame positions, m. colors: [N,3] in [0,1].
        sh_degree: SH degree of the model, 0..3 (higher bands start at zero).
        opacity: initial opacity of every Gaussian.
        scale_factor: multiplies the initial scale (mean distance to the 3 nearest points).
    """
    pts = np.asarray(points.detach().cpu() if isinstance(points, Tensor) else points, dtype=np.float64)
    cols = np.asarray(colors.detach().cpu() if isinstance(colors, Tensor) else colors, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape:
        raise ValueError(f"points and colors must both be [N,3], got {pts.shape} and {cols.shape}")
    if len(pts) == 0:
        raise ValueError("cannot initialise Gaussians from an empty point cloud")
    if not np.isfinite(pts).all() or not np.isfinite(cols).all():
        raise ValueError("point cloud contains NaN or inf values")
    n = len(pts)
    k = min(4, n)
    if n > 1:
        d, _ = cKDTree(pts).query(pts, k=k)
        dist = np.sqrt(np.mean(np.square(d[:, 1:]), axis=1))
    else:
        dist = np.full(1, 0.01)
    dist = np.clip(dist, 1e-5, None) * scale_factor
    K = num_sh_bases(sh_degree)
    rgb = torch.tensor(np.clip(cols, 0, 1), dtype=dtype)
    return Gaussians(
        means=torch.tensor(pts, dtype=dtype),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=dtype).repeat(n, 1),
        scales=torch.log(torch.tensor(dist, dtype=dtype))[:, None].repeat(1, 3),
        opacities=torch.logit(torch.full((n,), opacity, dtype=dtype)),
        sh0=rgb_to_sh0(rgb)[:, None, :],
        shN=torch.zeros(n, K - 1, 3, dtype=dtype),
    )
