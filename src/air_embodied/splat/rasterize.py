"""``rasterization``: one function, several backends, the semantics of ``gsplat.rasterization``.

Backends:
    ``"cpu"``    the compiled numba projection with its analytic backward
                 (``projection_kernel.py``, rotations and normals included) and SH
                 (``sh_kernel.py``) + tile binning + the compiled compositing
                 kernel (``kernel.py``). The default without CUDA.
    ``"torch"``  the pure-torch projection (``projection.py``, autograd) and the same
                 binning with pure-torch compositing (``reference.py``); the test reference.
    ``"gsplat"`` gsplat's CUDA rasterizer (``gsplat_backend.py``); the default when the
                 inputs live on a CUDA device and gsplat is installed.

All backends render, in one pass, colours, expected depth, alpha, camera-frame normals of
the flattened Gaussians and any extra per-Gaussian feature channels.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from .binning import TileBins, bin_gaussians
from .gsplat_backend import rasterize_gsplat
from .kernel import DEPTH_ALPHA_MIN, composite_backward, composite_forward, finish, finish_backward, footprint_boxes
from .projection import Projected, camera_centre, project, quat_to_rotmat
from .projection_kernel import project_compiled
from .projection_kernel import quat_to_rotmat as quat_to_rotmat_compiled
from .reference import composite_reference
from .sh import eval_sh, num_sh_bases
from .sh_kernel import eval_sh as eval_sh_compiled
from .types import RenderOutput

Backend = Literal["auto", "cpu", "torch", "gsplat"]


def gsplat_available() -> bool:
    """True when gsplat is importable and a CUDA device is present."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def _resolve_backend(backend: Backend, device: torch.device) -> str:
    if backend == "auto":
        return "gsplat" if device.type == "cuda" and gsplat_available() else "cpu"
    if backend not in ("cpu", "torch", "gsplat"):
        raise ValueError(f"unknown backend {backend!r}; choose 'auto', 'cpu', 'torch' or 'gsplat'")
    if backend == "gsplat" and not gsplat_available():
        raise RuntimeError(
            "backend 'gsplat' needs an NVIDIA GPU and the gsplat package: "
            "install with `pip install air-embodied[cuda]`, or use backend='cpu'"
        )
    if backend in ("cpu", "torch") and device.type != "cpu":
        raise ValueError(
            f"backend {backend!r} runs on CPU tensors; got tensors on {device}. Move them with .cpu() or use "
            "backend='gsplat'"
        )
    return backend


class _Composite(torch.autograd.Function):
    """Autograd wrapper around the numba kernels (one camera): composited channels [H,W,K]
    with the colours over ``background`` and the depth channel normalised
    (``kernel.finish``), and alpha [H,W]."""

    @staticmethod
    def forward(
        ctx,
        means2d,
        conics,
        opacities,
        feats,
        bins: TileBins,
        width: int,
        height: int,
        background: np.ndarray,
        depth_channel: int,
    ):
        arrs = [np.ascontiguousarray(t.detach().numpy()) for t in (means2d, conics, opacities, feats)]
        record = any(ctx.needs_input_grad[:4])  # the backward takes the composited pairs from the forward
        out_f, out_a, n_used, *contribs = composite_forward(
            *arrs,
            bins.offsets,
            bins.gaussian_ids,
            width,
            height,
            bins.tiles_x,
            bins.tile_size,
            record=record,
            footprints=bins.footprints,
        )
        background = background.astype(out_f.dtype)
        finish(out_f, out_a, background, depth_channel)
        ctx.arrs = arrs
        ctx.bins = bins
        ctx.size = (width, height)
        ctx.out = (out_a, n_used, contribs[0] if record else None)
        # a copy: the outputs are views of out_f that a caller may change in place
        ctx.finish = (
            out_f[:, :, depth_channel].copy() if depth_channel >= 0 else np.zeros((0, 0), out_f.dtype),
            background,
            depth_channel,
        )
        return torch.from_numpy(out_f), torch.from_numpy(out_a)

    @staticmethod
    def backward(ctx, g_feat, g_alpha):
        bins: TileBins = ctx.bins
        width, height = ctx.size
        out_a, n_used, contribs = ctx.out
        dt = ctx.arrs[3].dtype
        gf = (
            np.ascontiguousarray(g_feat.numpy(), dtype=dt)
            if g_feat is not None
            else np.zeros(out_a.shape + (ctx.arrs[3].shape[1],), dt)
        )
        ga = np.ascontiguousarray(g_alpha.numpy(), dtype=dt) if g_alpha is not None else np.zeros(out_a.shape, dt)
        gf, ga = finish_backward(out_a, gf, ga, *ctx.finish)
        gm, gc, go, gff = composite_backward(
            *ctx.arrs,
            bins.offsets,
            bins.gaussian_ids,
            width,
            height,
            bins.tiles_x,
            bins.tile_size,
            out_a,
            n_used,
            gf,
            ga,
            contribs,
        )
        return (
            torch.from_numpy(gm),
            torch.from_numpy(gc),
            torch.from_numpy(go),
            torch.from_numpy(gff),
            None,
            None,
            None,
            None,
            None,
        )


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, features):
    N = means.shape[0] if means.ndim == 2 else -1
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be [N,3], got {tuple(means.shape)}")
    for name, t, shape in (("quats", quats, (N, 4)), ("scales", scales, (N, 3)), ("opacities", opacities, (N,))):
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must be {list(shape)} for N={N} Gaussians, got {tuple(t.shape)}")
    if viewmats.ndim != 3 or viewmats.shape[1:] != (4, 4):
        raise ValueError(f"viewmats must be [C,4,4], got {tuple(viewmats.shape)}")
    C = viewmats.shape[0]
    if tuple(Ks.shape) != (C, 3, 3):
        raise ValueError(f"Ks must be [C,3,3] = [{C},3,3], got {tuple(Ks.shape)}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got width={width} height={height}")
    if sh_degree is None:
        if not (colors.ndim in (2, 3) and colors.shape[-2] == N and (colors.ndim == 2 or colors.shape[0] == C)):
            raise ValueError(
                f"colors must be [N,D] or [C,N,D] (N={N}, C={C}) when sh_degree is None, got {tuple(colors.shape)}"
            )
    else:
        if colors.ndim != 3 or colors.shape[0] != N or colors.shape[1] < num_sh_bases(sh_degree):
            raise ValueError(
                f"SH colors must be [N,K,D] with K >= {num_sh_bases(sh_degree)} for sh_degree={sh_degree}, got "
                f"{tuple(colors.shape)}"
            )
    if features is not None and not (
        features.ndim in (2, 3) and features.shape[-2] == N and (features.ndim == 2 or features.shape[0] == C)
    ):
        raise ValueError(f"features must be [N,F] or [C,N,F], got {tuple(features.shape)}")


def _finite_rows(t: Tensor, n: int, axis: int = 0) -> Tensor:
    """[n] bool: every entry belonging to Gaussian i (index along ``axis``) is finite."""
    if n == 0:
        return torch.ones(0, dtype=torch.bool)
    return torch.isfinite(t.detach().movedim(axis, 0).reshape(n, -1)).all(1)


def _finite_gaussians(means, quats, scales, opacities, colors, features, sh_degree) -> Tensor:
    """[N] bool: Gaussians whose parameters, colours and features are all finite and whose
    quaternion is non-zero."""
    n = means.shape[0]
    nonzero = quats.detach().norm(dim=-1) > 0
    tensors = [t for t in (means, quats, scales, opacities, colors, features) if t is not None]
    # the common case in one sum per tensor: any inf or NaN makes its sum non-finite (a
    # sum that overflows only sends us to the per-Gaussian check below)
    if bool(nonzero.all()) and all(bool(torch.isfinite(t.detach().sum())) for t in tensors):
        return nonzero
    ok = _finite_rows(means, n) & _finite_rows(quats, n) & _finite_rows(scales, n) & _finite_rows(opacities, n)
    ok &= nonzero
    ok &= _finite_rows(colors, n, 1 if (sh_degree is None and colors.ndim == 3) else 0)
    if features is not None:
        ok &= _finite_rows(features, n, 1 if features.ndim == 3 else 0)
    return ok


@dataclass
class Sanitised:
    """(Package-internal; ``fisher.py`` shares it.) Inputs of ``rasterization`` with non-finite
    Gaussians replaced by harmless ones
    that ``finite`` = False then culls (the tensors are the inputs themselves when all
    are finite, so the autograd graph has no sanitising ops)."""

    means: Tensor
    rotmats: Tensor
    scales: Tensor
    opacities: Tensor  # clamped to [0, 1]
    colors: Tensor
    features: Tensor | None
    sh_degree: int | None
    finite: Tensor  # [N] bool
    all_finite: bool


def sanitise(means, quats, scales, opacities, colors, features, sh_degree, compiled: bool = False) -> Sanitised:
    """``Sanitised`` inputs; ``compiled``: the rotations through the compiled
    ``projection_kernel.quat_to_rotmat`` (CPU tensors) instead of torch ops."""
    finite = _finite_gaussians(means, quats, scales, opacities, colors, features, sh_degree)
    all_finite = bool(finite.all())
    fin3 = finite[:, None]
    if all_finite:  # the common case: no sanitising ops in the autograd graph
        means_s, quats_s, scales_s, opac_s = means, quats, scales, opacities.clamp(0.0, 1.0)
    else:  # replace bad Gaussians by harmless ones that finite=False then culls
        means_s = torch.where(fin3, means, torch.zeros_like(means))
        quats_s = torch.where(fin3, quats, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=quats.dtype))
        scales_s = torch.where(fin3, scales, torch.full_like(scales, 1e-3))
        opac_s = torch.where(finite, opacities, torch.zeros_like(opacities)).clamp(0.0, 1.0)
    rotmats = quat_to_rotmat_compiled(quats_s) if compiled else quat_to_rotmat(quats_s)
    return Sanitised(means_s, rotmats, scales_s, opac_s, colors, features, sh_degree, finite, all_finite)


def camera_inputs(
    s: Sanitised,
    viewmat,
    K,
    width,
    height,
    ci,
    near_plane,
    far_plane,
    eps2d,
    render_depth,
    render_normals,
    tile_size,
    compiled,
):
    """Everything the compositing kernel needs for camera ``ci``: the projection, the
    colours [N,D], the blended channels [N,D(+1)(+3)(+F)] and the tile bins, cut to the
    Gaussians' footprint boxes (``kernel.footprint_boxes``, of the very arrays
    ``_Composite`` hands the kernel, which reuses them)."""
    fin3 = s.finite[:, None]
    project_fn = project_compiled if compiled else project
    proj: Projected = project_fn(
        s.means, s.rotmats, s.scales, s.finite, viewmat, K, width, height, near_plane, far_plane, eps2d
    )
    if s.sh_degree is None:
        col = s.colors if s.colors.ndim == 2 else s.colors[ci]
    else:
        campos = camera_centre(viewmat)
        sh = eval_sh_compiled if compiled else eval_sh
        col = torch.clamp_min(sh(s.sh_degree, s.colors, s.means - campos) + 0.5, 0.0)
    if not s.all_finite:
        col = torch.where(fin3, col, torch.zeros_like(col))
    parts = [col]
    if render_depth:
        parts.append(proj.depths[:, None])
    if render_normals:
        parts.append(proj.normals)
    if s.features is not None:
        f = s.features if s.features.ndim == 2 else s.features[ci]
        parts.append(f if s.all_finite else torch.where(fin3, f, torch.zeros_like(f)))
    feats = torch.cat(parts, dim=-1)
    with torch.no_grad():
        fp = footprint_boxes(
            *(np.ascontiguousarray(t.detach().numpy()) for t in (proj.means2d, proj.conics, s.opacities)), width, height
        )
        bins = bin_gaussians(
            proj.means2d.detach().cpu().double().numpy(),
            proj.depths.detach().cpu().double().numpy(),
            proj.radii.cpu().numpy(),
            width,
            height,
            tile_size,
            fp,
        )
    return proj, col, feats, bins


def rasterization(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    sh_degree: int | None = None,
    backgrounds: Tensor | None = None,
    features: Tensor | None = None,
    render_depth: bool = True,
    render_normals: bool = True,
    backend: Backend = "auto",
    tile_size: int = 16,
) -> RenderOutput:
    """Rasterize N 3D Gaussians into C pinhole cameras.

    Args:
        means: [N,3] world-frame centres, metres.
        quats: [N,4] rotations (w,x,y,z), need not be normalised.
        scales: [N,3] standard deviations along the local axes, metres (already activated).
        opacities: [N] in [0,1] (already activated).
        colors: [N,D] or [C,N,D] per-Gaussian colours (any D) when ``sh_degree`` is None;
            otherwise [N,K,D] SH coefficients, evaluated per camera and mapped to
            ``max(sh + 0.5, 0)`` as 3DGS does.
        viewmats: [C,4,4] rigid world-to-camera transforms (OpenCV: x right, y down, z
            forward; the SH view directions take the camera centre as -R^T t).
        Ks: [C,3,3] pinhole intrinsics, pixel centres at (u+0.5, v+0.5).
        width, height: image size in pixels, > 0.
        near_plane, far_plane: Gaussians with camera z outside (near, far) are culled.
        eps2d: screen-space low-pass added to the 2D covariance, px^2.
        backgrounds: [C,D] colour behind the Gaussians, or None for black.
        features: [N,F] or [C,N,F] extra channels blended like colours (no background).
        backend: "auto" | "cpu" | "torch" | "gsplat" (see module docstring).

    Gaussians with any non-finite parameter, behind the camera or outside the image are
    ignored; N = 0 renders the background.
    """
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, features)
    if int(tile_size) <= 0:
        raise ValueError(f"tile_size={tile_size}: a tile's side must be a positive number of pixels (16 by default)")
    width, height = int(width), int(height)
    impl = _resolve_backend(backend, means.device)
    if impl == "gsplat":
        return rasterize_gsplat(
            means,
            quats,
            scales,
            opacities,
            colors,
            viewmats,
            Ks,
            width,
            height,
            near_plane=near_plane,
            far_plane=far_plane,
            eps2d=eps2d,
            sh_degree=sh_degree,
            backgrounds=backgrounds,
            features=features,
            render_depth=render_depth,
            render_normals=render_normals,
            tile_size=tile_size,
        )

    scene = sanitise(means, quats, scales, opacities, colors, features, sh_degree, compiled=impl == "cpu")
    C = viewmats.shape[0]
    outs_c, outs_a, outs_d, outs_n, outs_f = [], [], [], [], []
    meta: dict = {"means2d": [], "radii": [], "depths": []}
    # the compiled projection gives the camera no gradient: camera-pose optimisation goes through autograd
    compiled = impl == "cpu" and not (viewmats.requires_grad and torch.is_grad_enabled())
    for ci in range(C):
        proj, col, feats, bins = camera_inputs(
            scene,
            viewmats[ci],
            Ks[ci],
            width,
            height,
            ci,
            near_plane,
            far_plane,
            eps2d,
            render_depth,
            render_normals,
            tile_size,
            compiled,
        )
        if means.requires_grad and torch.is_grad_enabled():
            proj.means2d.retain_grad()
        D = col.shape[-1]
        # on CPU the kernel also lays the colours over the background and normalises the
        # depth (``kernel.finish``): a few dozen torch ops fewer per render and backward
        bg_fused = (
            impl == "cpu" and backgrounds is not None and not (backgrounds.requires_grad and torch.is_grad_enabled())
        )
        if impl == "cpu":
            bg = backgrounds[ci].detach().numpy() if bg_fused else np.zeros(0)
            out_f, out_a = _Composite.apply(
                proj.means2d, proj.conics, scene.opacities, feats, bins, width, height, bg, D if render_depth else -1
            )
        else:
            out_f, out_a = composite_reference(proj.means2d, proj.conics, scene.opacities, feats, bins, width, height)
        alpha = out_a[..., None]
        rgb = out_f[..., :D]
        if backgrounds is not None and not bg_fused:
            rgb = rgb + (1.0 - alpha) * backgrounds[ci]
        outs_c.append(rgb)
        outs_a.append(alpha)
        j = D
        if render_depth:
            acc = out_f[..., j : j + 1]
            outs_d.append(
                acc
                if impl == "cpu"
                else torch.where(alpha > DEPTH_ALPHA_MIN, acc / alpha.clamp_min(DEPTH_ALPHA_MIN), torch.zeros_like(acc))
            )
            j += 1
        if render_normals:
            outs_n.append(out_f[..., j : j + 3])
            j += 3
        if features is not None:
            outs_f.append(out_f[..., j:])
        meta["means2d"].append(proj.means2d)
        meta["radii"].append(proj.radii)
        meta["depths"].append(proj.depths)

    return RenderOutput(
        colors=_stack(outs_c),
        alphas=_stack(outs_a),
        depths=_stack(outs_d) if render_depth else None,
        normals=_stack(outs_n) if render_normals else None,
        features=_stack(outs_f) if features is not None else None,
        meta=meta,
    )


def _stack(per_camera: list[Tensor]) -> Tensor:
    """[C,...]; one camera's output as a view, not a copy."""
    return per_camera[0][None] if len(per_camera) == 1 else torch.stack(per_camera)
