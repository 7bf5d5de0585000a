"""Image and geometry losses for training Gaussians (3DGS, PGSR)."""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .l1_kernel import view_l1_value_grad
from .ssim_kernel import C1, C2, ssim_value_grad


@functools.lru_cache(maxsize=16)
def _gauss_1d(size: int, sigma: float, dtype, device) -> Tensor:
    """The normalised 1D Gaussian window [size] (kept: every SSIM call asks for it; the
    callers only read it)."""
    x = torch.arange(size, dtype=dtype, device=device) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _blur(t: Tensor, g: Tensor) -> Tensor:
    """Gaussian blur of every channel of t [B,C,H,W], zero padding, same size. The 2D window
    is the outer product of the 1D one ``g``, and zero padding commutes with that: two 1D
    passes (2 x 11 taps) equal the 11x11 convolution. Symmetric, so it is its own adjoint."""
    C, k = t.shape[1], g.shape[0]
    t = F.conv2d(t, g.view(1, 1, 1, k).expand(C, 1, 1, k), padding=(0, k // 2), groups=C)
    return F.conv2d(t, g.view(1, 1, k, 1).expand(C, 1, k, 1), padding=(k // 2, 0), groups=C)


def _ssim_terms(x: Tensor, y: Tensor, g: Tensor) -> tuple[Tensor, ...]:
    """Local moments (one blur of the five maps stacked) and the SSIM map's factors:
    mu_x, mu_y, A1 = 2 mu_x mu_y + C1, A2 = 2 s_xy + C2, D1, D2 (the denominators)."""
    C = x.shape[1]
    mu_x, mu_y, exx, eyy, exy = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1), g).split(C, dim=1)
    a1 = 2 * mu_x * mu_y + C1
    a2 = 2 * (exy - mu_x * mu_y) + C2
    d1 = mu_x**2 + mu_y**2 + C1
    d2 = (exx - mu_x**2) + (eyy - mu_y**2) + C2
    return mu_x, mu_y, a1, a2, d1, d2


class _SSIM(torch.autograd.Function):
    """Mean SSIM with the analytic gradient to the first image only: with s = A1 A2 / (D1 D2)
    and the moments mu_x = B x, e_xx = B x^2, e_xy = B xy (B the blur), dS/dx = B(G_mu) +
    2x B(G_xx) + y B(G_xy), where G_* are the per-pixel derivatives of s / N with respect to
    each moment; three blurs instead of autograd through five."""

    @staticmethod
    def forward(ctx, x, y, g):
        mu_x, mu_y, a1, a2, d1, d2 = _ssim_terms(x, y, g)
        smap = a1 * a2 / (d1 * d2)
        ctx.save_for_backward(x, y, g, mu_x, mu_y, a1, a2, d1, d2, smap)
        return smap.mean()

    @staticmethod
    def backward(ctx, grad):
        x, y, g, mu_x, mu_y, a1, a2, d1, d2, smap = ctx.saved_tensors
        w = grad / smap.numel()
        ds_a1, ds_a2 = a2 / (d1 * d2), a1 / (d1 * d2)
        ds_d1, ds_d2 = -smap / d1, -smap / d2
        g_mu = w * (2 * mu_y * (ds_a1 - ds_a2) + 2 * mu_x * (ds_d1 - ds_d2))
        g_xx = w * ds_d2
        g_xy = w * 2 * ds_a2
        C = x.shape[1]
        b_mu, b_xx, b_xy = _blur(torch.cat([g_mu, g_xx, g_xy], dim=1), g).split(C, dim=1)
        return b_mu + 2 * x * b_xx + y * b_xy, None, None


class _SSIMCompiled(torch.autograd.Function):
    """``_SSIM`` on CPU tensors in one compiled call (``ssim_kernel``): the gradient is
    computed with the value when ``x`` requires it and scaled in backward.
    x, y: [B,H,W,C]; g: the 1D window."""

    @staticmethod
    def forward(ctx, x, y, g):
        want = bool(ctx.needs_input_grad[0])
        xn = x.detach().numpy()  # may be strided (a render's colour channels): ssim_value_grad copies what it uses
        value, grad = ssim_value_grad(xn, np.asarray(y.detach().numpy(), dtype=xn.dtype), g.numpy(), want)
        ctx.grad = torch.from_numpy(grad) if want else None
        return torch.tensor(value, dtype=x.dtype)

    @staticmethod
    def backward(ctx, grad):
        return grad * ctx.grad, None, None


def ssim(img: Tensor, ref: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM as in 3DGS: Gaussian 11x11 window (sigma 1.5), zero padding, C1=0.01^2, C2=0.03^2.

    Args: img, ref [H,W,C] or [B,H,W,C] in [0,1]. Returns a scalar. The gradient to ``img``
    is analytic: compiled on CPU tensors (``_SSIMCompiled``), torch ops elsewhere
    (``_SSIM``); a ``ref`` that requires grad goes through autograd instead.
    """
    if img.shape != ref.shape:
        raise ValueError(f"ssim: shapes differ, {tuple(img.shape)} vs {tuple(ref.shape)}")
    x = img if img.ndim == 4 else img[None]
    y = ref if ref.ndim == 4 else ref[None]
    ref_grad = y.requires_grad and torch.is_grad_enabled()
    if x.device.type == "cpu" and not ref_grad:
        return _SSIMCompiled.apply(x, y, _gauss_1d(window, sigma, x.dtype, x.device))
    x, y = x.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2)
    g = _gauss_1d(window, sigma, x.dtype, x.device)
    if not ref_grad:
        return _SSIM.apply(x, y, g)
    _, _, a1, a2, d1, d2 = _ssim_terms(x, y, g)
    return (a1 * a2 / (d1 * d2)).mean()


def psnr(img: Tensor, ref: Tensor, mask: Tensor | None = None) -> float:
    """PSNR in dB for images in [0,1]; over ``mask`` pixels only when given ([H,W] bool)."""
    err = (img.detach() - ref.detach()) ** 2
    if mask is not None:
        err = err[mask]
    mse = float(err.mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def _view_l1_torch(img, alpha, depth, rgb, mask, ref_depth, ignore, background, w_rgb, w_mask, w_depth) -> Tensor:
    target = rgb.to(img.dtype)
    if mask is not None:
        target = torch.where(mask[..., None], target, background.to(img.dtype))
    if ignore is not None:  # the model's own value there: zero error
        target = torch.where(ignore[..., None], img.detach(), target)
    loss = w_rgb * (img - target).abs().mean()
    if mask is not None and w_mask != 0:
        mask_t = mask.to(alpha.dtype)
        if ignore is not None:
            mask_t = torch.where(ignore, alpha.detach(), mask_t)
        loss = loss + w_mask * (alpha - mask_t).abs().mean()
    if ref_depth is not None and w_depth != 0:
        valid = ref_depth > 0
        if mask is not None:
            valid = valid & mask
        if ignore is not None:
            valid = valid & ~ignore
        if valid.any():
            loss = loss + w_depth * (depth[valid] - ref_depth[valid].to(depth.dtype)).abs().mean()
    return loss, target.detach()


class _ViewL1Compiled(torch.autograd.Function):
    """``_view_l1_torch`` on CPU tensors in one compiled call (``l1_kernel``): the
    gradients come with the value and are scaled in backward."""

    @staticmethod
    def forward(ctx, img, alpha, depth, consts):
        rgb, mask, ref_depth, ignore, background, w_rgb, w_mask, w_depth = consts
        dt = img.detach().numpy().dtype

        # a missing [H,W] input is a [0,0] array; strided ones as they are (the render's channels: no copies)
        def arr(t, absent_dtype):
            return np.zeros((0, 0), absent_dtype) if t is None else t.detach().numpy()

        value, gi, ga, gd, target = view_l1_value_grad(
            arr(img, dt),
            arr(alpha, dt),
            arr(depth, dt),
            arr(rgb, dt),
            arr(mask, bool),
            arr(ref_depth, dt),
            arr(ignore, bool),
            np.asarray(background.detach().numpy(), np.float64),
            float(w_rgb),
            float(w_mask),
            float(w_depth),
        )
        ctx.grads = (torch.from_numpy(gi), torch.from_numpy(ga), torch.from_numpy(gd) if gd.size else None)
        target = torch.from_numpy(target)
        ctx.mark_non_differentiable(target)
        return torch.tensor(value, dtype=img.dtype), target

    @staticmethod
    def backward(ctx, grad, _):
        gi, ga, gd = ctx.grads
        return grad * gi, grad * ga, (grad * gd if gd is not None and ctx.needs_input_grad[2] else None), None


def view_l1(
    img: Tensor,
    alpha: Tensor,
    depth: Tensor | None,
    rgb: Tensor,
    mask: Tensor | None,
    ref_depth: Tensor | None,
    ignore: Tensor | None,
    background: Tensor,
    w_rgb: float,
    w_mask: float,
    w_depth: float,
) -> tuple[Tensor, Tensor]:
    """A view's L1 terms: w_rgb mean |img - target| + w_mask mean |alpha - mask| +
    w_depth mean over valid pixels |depth - ref_depth|.

    Args:
        img [H,W,3], alpha [H,W], depth [H,W] or None: the render.
        rgb [H,W,3] the capture, mask [H,W] bool or None, ref_depth [H,W] metres (0 = no
        data) or None, ignore [H,W] bool or None (pixels left out: zero error there, still
        counted in the means), background [3]: the target is rgb on the mask and the
        background off it.
        valid: ref_depth > 0, on the mask, not ignored; no valid pixel, no depth term.
    Returns (the loss, a scalar; the colours' target [H,W,3], detached: img's own value at
    ignored pixels, the one SSIM compares against). Compiled on CPU tensors
    (``l1_kernel``), torch ops elsewhere.
    """
    if depth is None:
        w_depth = 0.0
    if img.device.type == "cpu":
        return _ViewL1Compiled.apply(
            img, alpha, depth, (rgb, mask, ref_depth, ignore, background, w_rgb, w_mask, w_depth)
        )
    return _view_l1_torch(img, alpha, depth, rgb, mask, ref_depth, ignore, background, w_rgb, w_mask, w_depth)


def flatten_loss(scales: Tensor) -> Tensor:
    """PGSR flattening: mean of each Gaussian's smallest scale. scales: [N,3] in metres."""
    return scales.min(dim=-1).values.mean()


def depth_to_normals(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame normals from a planar-z depth map by central differences.

    Args: depth [H,W] metres, K [3,3]. Returns [H,W,3] unit normals facing the camera
    (zero on the 1-pixel border).
    """
    H, W = depth.shape
    v, u = torch.meshgrid(
        torch.arange(H, dtype=depth.dtype, device=depth.device) + 0.5,
        torch.arange(W, dtype=depth.dtype, device=depth.device) + 0.5,
        indexing="ij",
    )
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
