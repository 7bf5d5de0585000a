"""Reconstruction uncertainty from the blending weights along each ray (paper §III-C).

For pixel j with Gaussians i sorted by depth, w_i = alpha_i prod_{k<i}(1 - alpha_k).
The Gaussians' camera depths are binned into K bins spanning the object's depth range;
the per-bin weight sums come out of the rasterizer in the same pass as extra feature
channels. With a background bin holding 1 - sum(w):

    P_b = W_b / sum_b W_b,   xi_j = -sum_b P_b log P_b   (nats, 0 .. log(K+1))

A view's uncertainty Omega = (# pixels with xi_j > xi_t) / M over all M pixels (the
paper's definition, the default; ``normalise="footprint"`` divides by the pixels of the
object's region of interest instead, which does not favour close views). Pixels the model
does not cover (alpha < ``min_alpha``) inside the region of interest count as uncertain
too: nothing was reconstructed there (our decision; Lee et al. RA-L 2022 treat unobserved
space the same way). The region of interest is the object's projected bounding circle, or,
given the estimated box, the pixels whose rays meet that box: for an object far from round
(a tall box fills about a third of its bounding circle) the circle's empty rest would
otherwise read as a large, constant "uncertainty" that no view can lower. A surface
fitted by a thin opaque layer gives one dominant bin (xi ~ 0); a never-observed region
holds the loose initial cloud spread over many bins (xi high) or nothing at all
(uncovered).

Approximation: each Gaussian's weight goes to the bin of its *centre's* camera depth,
not spread over the depths its footprint covers along the ray (the paper bins the weight
distribution along the ray). Gaussians are small next to the bins (16 bins over the
object's diameter, a few cm each), so the two differ only for Gaussians that straddle a
bin edge; the crafted two-surface test in tests/test_uncertainty_planners.py shows the
entropy behaving as defined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .splat.gaussians import Gaussians
from .splat.rasterize import rasterization


@dataclass(frozen=True)
class UncertaintyConfig:
    n_bins: int = 16
    threshold: float = 0.5  # xi_t as a fraction of log(n_bins + 1)
    min_alpha: float = 0.5  # below this inside the object's footprint: not reconstructed
    normalise: str = "all"  # "all": / all pixels (paper); "footprint": / the object's projected pixels
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.normalise not in ("all", "footprint"):
            raise ValueError(f"UncertaintyConfig.normalise must be 'all' or 'footprint', got {self.normalise!r}")


@dataclass
class EntropyMap:
    """entropy [H,W] nats; alpha [H,W]; roi [H,W] bool (object footprint); uncertain [H,W]
    bool (xi > xi_t, or uncovered inside the roi); omega: uncertain fraction of all pixels
    (or of the footprint's, with ``normalise="footprint"``)."""

    entropy: np.ndarray
    alpha: np.ndarray
    roi: np.ndarray
    uncertain: np.ndarray
    omega: float


def depth_bins(camera_z: Tensor, near: float, far: float, n_bins: int) -> Tensor:
    """[N] camera depths -> [N,K] one-hot depth-bin indicators (clamped to the range)."""
    idx = ((camera_z - near) / max(far - near, 1e-9) * n_bins).floor().clamp(0, n_bins - 1).long()
    return torch.nn.functional.one_hot(idx, n_bins).to(camera_z.dtype)


def _pixel_rays(c2w: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The camera centre [3] and the unit rays [H*W,3] through the pixel centres (world)."""
    vv, uu = np.mgrid[0:height, 0:width] + 0.5
    d = (
        np.stack([(uu.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1], np.ones(uu.size)], 1)
        @ c2w[:3, :3].T
    )
    return c2w[:3, 3], d / np.linalg.norm(d, axis=1, keepdims=True)


def box_roi(
    c2w: np.ndarray, K: np.ndarray, width: int, height: int, box_pose: np.ndarray, box_extents: np.ndarray
) -> np.ndarray:
    """[H,W] bool: the pixels whose ray (in front of the camera) meets the box of centre and
    axes ``box_pose`` [4,4] and full side lengths ``box_extents`` [3] (slab test, world frame)."""
    o, d = _pixel_rays(c2w, K, width, height)
    R = box_pose[:3, :3]
    o_b = R.T @ (o - box_pose[:3, 3])
    d_b = d @ R
    half = np.asarray(box_extents, float) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_b
        t1, t2 = (-half - o_b) * inv, (half - o_b) * inv
    lo = np.nanmax(np.minimum(t1, t2), axis=1)
    hi = np.nanmin(np.maximum(t1, t2), axis=1)
    return ((hi >= np.maximum(lo, 0.0)) & (hi > 0)).reshape(height, width)


def _roi(c2w: np.ndarray, K: np.ndarray, width: int, height: int, center: np.ndarray, radius: float) -> np.ndarray:
    w2c = np.linalg.inv(c2w)
    p = w2c[:3, :3] @ center + w2c[:3, 3]
    if p[2] <= 1e-6:
        return np.zeros((height, width), bool)
    u = K[0, 0] * p[0] / p[2] + K[0, 2]
    v = K[1, 1] * p[1] / p[2] + K[1, 2]
    r = K[0, 0] * radius / math.sqrt(max(p[2] ** 2 - radius**2, 1e-12))
    vv, uu = np.mgrid[0:height, 0:width] + 0.5
    return (uu - u) ** 2 + (vv - v) ** 2 <= r**2


@torch.no_grad()
def entropy_map(
    g: Gaussians,
    c2w: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    center: np.ndarray,
    radius: float,
    cfg: UncertaintyConfig | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
) -> EntropyMap:
    """Per-pixel depth entropy and Omega of one view.

    Args:
        g: the model. c2w: [4,4] OpenCV camera-to-world. K: [3,3].
        center, radius: the object's bounding sphere (world, m): the depth bins span
            [d - radius, d + radius] around its camera depth d, and its projection is the
            region where missing coverage counts as uncertainty, unless ``box``
            (pose [4,4], extents [3], the estimated oriented box, same frame) is given:
            then it is the pixels whose rays meet the box.
    """
    cfg = cfg or UncertaintyConfig()
    a = g.activated()
    dt = a["means"].dtype
    viewmat = torch.tensor(np.linalg.inv(c2w), dtype=dt)
    z = a["means"] @ viewmat[:3, :3].T[:, 2] + viewmat[2, 3]
    d = float((np.linalg.inv(c2w)[:3, :3] @ center + np.linalg.inv(c2w)[:3, 3])[2])
    feats = depth_bins(z, d - radius, d + radius, cfg.n_bins)
    colors = a["colors"][:, 0, :] * 0  # colours are irrelevant here: degree-0, zero
    out = rasterization(
        a["means"],
        a["quats"],
        a["scales"],
        a["opacities"],
        colors,
        viewmat[None],
        torch.tensor(K, dtype=dt)[None],
        width,
        height,
        features=feats,
        render_depth=False,
        render_normals=False,
        backend=cfg.backend,
    )
    W = out.features[0].cpu().double()
    alpha = out.alphas[0, ..., 0].cpu().double()
    P = torch.cat([W, (1 - alpha)[..., None].clamp_min(0)], -1)
    P = P / P.sum(-1, keepdim=True).clamp_min(1e-12)
    ent = -(P * torch.log(P.clamp_min(1e-12))).sum(-1).numpy()
    roi = (
        _roi(c2w, K, width, height, np.asarray(center, float), radius)
        if box is None
        else box_roi(c2w, K, width, height, *box)
    )
    alpha_np = alpha.numpy()
    xi_t = cfg.threshold * math.log(cfg.n_bins + 1)
    uncertain = ((ent > xi_t) & (alpha_np > 1e-3)) | (roi & (alpha_np < cfg.min_alpha))
    omega = float(uncertain.mean()) if cfg.normalise == "all" else float(uncertain.sum() / max(int(roi.sum()), 1))
    return EntropyMap(
        entropy=ent.astype(np.float32), alpha=alpha_np.astype(np.float32), roi=roi, uncertain=uncertain, omega=omega
    )
