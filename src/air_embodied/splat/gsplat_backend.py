"""The CUDA backend: gsplat's rasterizer behind our ``rasterization`` signature.

Imported only when used (gsplat JIT-compiles CUDA on first use and needs a GPU). SH are
evaluated here with our own ``eval_sh`` so that colours, normals and extra features can
travel as one multi-channel colour tensor through a single gsplat pass ("RGB+ED").
"""

from __future__ import annotations

import torch
from torch import Tensor

from .projection import flat_normals, quat_to_rotmat
from .sh import eval_sh
from .types import RenderOutput


def rasterize_gsplat(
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
    near_plane: float,
    far_plane: float,
    eps2d: float,
    sh_degree: int | None,
    backgrounds: Tensor | None,
    features: Tensor | None,
    render_depth: bool,
    render_normals: bool,
    tile_size: int,
):
    import gsplat

    C = viewmats.shape[0]
    N = means.shape[0]
    c2w = torch.linalg.inv(viewmats)
    if sh_degree is None:
        col = colors if colors.ndim == 3 else colors[None].expand(C, -1, -1)
    else:
        dirs = means[None] - c2w[:, None, :3, 3]
        col = torch.clamp_min(eval_sh(sh_degree, colors[None].expand(C, -1, -1, -1), dirs) + 0.5, 0.0)
    D = col.shape[-1]
    parts = [col]
    if render_normals:
        rot = quat_to_rotmat(quats)
        normals = []
        for ci in range(C):
            R = viewmats[ci, :3, :3]
            p = means @ R.T + viewmats[ci, :3, 3]
            normals.append(flat_normals(rot, scales, R, p))
        parts.append(torch.stack(normals))
    if features is not None:
        parts.append(features if features.ndim == 3 else features[None].expand(C, -1, -1))
    allc = torch.cat(parts, -1)
    if N == 0:
        z = allc.new_zeros(C, height, width, allc.shape[-1] + 1)
        rc, ra, meta = (
            z,
            allc.new_zeros(C, height, width, 1),
            {
                "means2d": means.new_zeros(C, 0, 2),
                "radii": torch.zeros(C, 0, 2, dtype=torch.int32, device=means.device),
                "depths": means.new_zeros(C, 0),
            },
        )
    else:
        rc, ra, meta = gsplat.rasterization(
            means,
            quats,
            scales,
            opacities,
            allc,
            viewmats,
            Ks,
            width,
            height,
            near_plane=near_plane,
            far_plane=far_plane,
            eps2d=eps2d,
            sh_degree=None,
            packed=False,
            tile_size=tile_size,
            render_mode="RGB+ED",
            rasterize_mode="classic",
        )
    rgb = rc[..., :D]
    if backgrounds is not None:
        rgb = rgb + (1.0 - ra) * backgrounds[:, None, None, :]
    j = D
    nrm = None
    if render_normals:
        nrm = rc[..., j : j + 3]
        j += 3
    feat = rc[..., j:-1] if features is not None else None
    depth = None
    if render_depth:
        ed = rc[..., -1:]
        depth = torch.where(ra > 1e-6, ed, torch.zeros_like(ed))
    radii = meta["radii"]
    if radii.ndim == 2:  # gsplat < 1.5: one radius per Gaussian
        radii = radii[..., None].expand(*radii.shape, 2)
    m2d = meta["means2d"]
    if m2d.requires_grad:
        m2d.retain_grad()
    return RenderOutput(
        colors=rgb,
        alphas=ra,
        depths=depth,
        normals=nrm,
        features=feat,
        meta={"means2d": list(m2d.unbind(0)), "radii": list(radii.unbind(0)), "depths": list(meta["depths"].unbind(0))},
    )
