"""Image and geometry losses for training Gaussians (3DGS, PGSR)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def _gauss_window(size: int, sigma: float, channels: int, dtype, device) -> Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    w = g[:, None] * g[None, :]
    return w.expand(channels, 1, size, size).contiguous()


def ssim(img: Tensor, ref: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM as in 3DGS: Gaussian 11x11 window (sigma 1.5), zero padding, C1=0.01^2, C2=0.03^2.

    Args: img, ref [H,W,C] or [B,H,W,C] in [0,1]. Returns a scalar.
    """
    if img.shape != ref.shape:
        raise ValueError(f"ssim: shapes differ, {tuple(img.shape)} vs {tuple(ref.shape)}")
    x = img if img.ndim == 4 else img[None]
    y = ref if ref.ndim == 4 else ref[None]
    x, y = x.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2)
    C = x.shape[1]
    w = _gauss_window(window, sigma, C, x.dtype, x.device)
    pad = window // 2
    conv = lambda t: F.conv2d(t, w, padding=pad, groups=C)
    mu_x, mu_y = conv(x), conv(y)
    sxx = conv(x * x) - mu_x**2
    syy = conv(y * y) - mu_y**2
    sxy = conv(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.mean()


def psnr(img: Tensor, ref: Tensor, mask: Tensor | None = None) -> float:
    """PSNR in dB for images in [0,1]; over ``mask`` pixels only when given ([H,W] bool)."""
    err = (img.detach() - ref.detach()) ** 2
    if mask is not None:
        err = err[mask]
    mse = float(err.mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def photometric_loss(img: Tensor, ref: Tensor, lambda_dssim: float = 0.2) -> Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), the 3DGS image loss. img, ref: [H,W,3]."""
    l1 = (img - ref).abs().mean()
    return (1 - lambda_dssim) * l1 + lambda_dssim * (1 - ssim(img, ref))


def flatten_loss(scales: Tensor) -> Tensor:
    """PGSR flattening: mean of each Gaussian's smallest scale. scales: [N,3] in metres."""
    return scales.min(dim=-1).values.mean()


def depth_to_normals(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame normals from a planar-z depth map by central differences.

    Args: depth [H,W] metres, K [3,3]. Returns [H,W,3] unit normals facing the camera
    (zero on the 1-pixel border).
    """
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device) + 0.5, torch.arange(W, dtype=depth.dtype, device=depth.device) + 0.5, indexing="ij")
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    P = torch.stack([x, y, depth], -1)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    n = torch.linalg.cross(dy, dx, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where((n * P[1:-1, 1:-1]).sum(-1, keepdim=True) > 0, -n, n)
    return F.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def depth_normal_loss(depth: Tensor, normals: Tensor, K: Tensor, weight: Tensor) -> Tensor:
    """PGSR-style consistency: 1 - cos between rendered normals and normals of rendered depth.

    Args: depth [H,W], normals [H,W,3] (any length), K [3,3], weight [H,W] (e.g. alpha).
    """
    nd = depth_to_normals(depth, K)
    nr = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    valid = (nd.norm(dim=-1) > 0.5).to(depth.dtype) * weight
    return ((1 - (nd * nr).sum(-1)) * valid).sum() / valid.sum().clamp_min(1.0)
