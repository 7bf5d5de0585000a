"""Diagonal Fisher information of a rendered image w.r.t. the Gaussians' parameters, as
FisherRF defines it (Jiang et al., "FisherRF: Active View Selection and Uncertainty
Quantification for Radiance Fields using Fisher Information", ECCV 2024).

FisherRF back-propagates ones from the rendered RGB image (background included) and
accumulates the *squares* of each pixel's gradient. With I_p the sum of pixel p's colour
channels, the diagonal is

    H_theta = sum_p (dI_p / dtheta)^2 = diag(J^T J),   J = dI / dtheta  [pixels, params].

Two methods compute it:

``"exact"`` (CPU): the compositing kernel accumulates for every Gaussian the outer
    products M = sum_p v_p v_p^T of its per-pixel gradients v_p w.r.t. its 2D inputs
    (mean, conic, opacity, colour: 9 numbers; ``kernel.composite_fisher``). Each Gaussian's
    2D inputs depend on its own parameters only, so 9 batched backward passes through the
    projection and the SH evaluation give every Gaussian's Jacobian G [9, params], and
    H = diag(G^T M G) exactly.
``"hutchinson"`` (any backend; the only one on gsplat/CUDA, which has no squared
    accumulation): E[(J^T z)^2] = diag(J^T J) for z Rademacher per pixel (shared by the
    channels, so that it estimates the same quantity). With n probes the relative standard
    deviation of an entry is at most sqrt(2/n) (100% at n = 2).

Parameters are named as in ``Gaussians``. FisherRF's code takes the squared gradients
w.r.t. the *activated* scale and opacity, and its autograd then multiplies them by the
activation's derivative once (``activation="fisherrf"``); ``activation="exact"`` (the
default) applies the chain rule to the square, giving the diagonal w.r.t. the raw
log-scales and opacity logits.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from .gaussians import PARAM_NAMES, Gaussians
from .kernel import composite_fisher, composite_forward
from .rasterize import camera_inputs, rasterization, sanitise

FISHERRF_PARAMS = ("means", "scales", "opacities", "sh0", "shN")
"""FisherRF's default set: every parameter but the rotations (``--filter_out_grad rotation``)."""

Method = Literal["exact", "hutchinson"]
Activation = Literal["exact", "fisherrf"]


def _leaves(g: Gaussians, params: Sequence[str]) -> dict[str, Tensor]:
    """Detached copies of the parameters with scales and opacities already activated;
    those named in ``params`` require grad."""
    leaves = {
        "means": g.means.detach().clone(),
        "quats": g.quats.detach().clone(),
        "scales": torch.exp(g.scales.detach()),
        "opacities": torch.sigmoid(g.opacities.detach()),
        "sh0": g.sh0.detach().clone(),
        "shN": g.shN.detach().clone(),
    }
    for k in params:
        leaves[k].requires_grad_(True)
    return leaves


def _chain_activation(H: dict[str, Tensor], leaves: dict[str, Tensor], activation: Activation) -> dict[str, Tensor]:
    """Diagonal w.r.t. activated scale / opacity -> w.r.t. the raw log-scale / logit."""
    power = 2 if activation == "exact" else 1
    deriv = {
        "scales": leaves["scales"].detach(),
        "opacities": leaves["opacities"].detach() * (1 - leaves["opacities"].detach()),
    }
    return {k: h * deriv[k] ** power if k in deriv else h for k, h in H.items()}


def _exact(
    leaves, params, sh_degree, vm: Tensor, K: Tensor, width: int, height: int, background: Tensor
) -> dict[str, Tensor]:
    colors = torch.cat([leaves["sh0"], leaves["shN"]], 1)
    s = sanitise(
        leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"], colors, None, sh_degree, compiled=True
    )
    # rasterization's defaults (near 0.01 m, far 1e10, eps2d 0.3 px², 16 px tiles), RGB only
    proj, col, _, bins = camera_inputs(
        s,
        vm,
        K,
        width,
        height,
        ci=0,
        near_plane=0.01,
        far_plane=1e10,
        eps2d=0.3,
        render_depth=False,
        render_normals=False,
        tile_size=16,
        compiled=True,
    )
    y = torch.cat([proj.means2d, proj.conics, s.opacities[:, None], col], 1)  # [N, 9]: the kernel's inputs
    inputs = [leaves[k] for k in params]
    rows: list[list[Tensor]] = []  # rows[a][i]: d y[:, a] / d param_i, per Gaussian
    for a in range(y.shape[1]):
        grads = torch.autograd.grad(y[:, a].sum(), inputs, retain_graph=a < y.shape[1] - 1, allow_unused=True)
        rows.append([torch.zeros_like(x) if gr is None else gr for gr, x in zip(grads, inputs)])
    arrs = [np.ascontiguousarray(t.detach().numpy()) for t in (proj.means2d, proj.conics, s.opacities, col)]
    dt = arrs[3].dtype
    _, out_a, n_used, contribs = composite_forward(
        *arrs,
        bins.offsets,
        bins.gaussian_ids,
        width,
        height,
        bins.tiles_x,
        bins.tile_size,
        record=True,
        footprints=bins.footprints,
    )
    g_feat = np.ones((height, width, col.shape[1]), dt)
    g_alpha = np.full((height, width), -float(background.sum()), dt)  # d(sum_c I_c)/d alpha
    M = torch.from_numpy(
        composite_fisher(
            *arrs,
            bins.offsets,
            bins.gaussian_ids,
            width,
            height,
            bins.tiles_x,
            bins.tile_size,
            out_a,
            n_used,
            g_feat,
            g_alpha,
            contribs,
        )
    )
    n = y.shape[0]
    H = {}
    for i, k in enumerate(params):
        G = torch.stack([rows[a][i].reshape(n, -1) for a in range(y.shape[1])], 1)  # [N, 9, p]
        H[k] = torch.einsum("nap,nab,nbp->np", G, M.to(G.dtype), G).reshape(inputs[i].shape)
    return H


def _hutchinson(
    leaves, params, sh_degree, vm, K, width, height, background, n_samples: int, generator: torch.Generator
) -> dict[str, Tensor]:
    colors = torch.cat([leaves["sh0"], leaves["shN"]], 1)
    out = rasterization(
        leaves["means"],
        leaves["quats"],
        leaves["scales"],
        leaves["opacities"],
        colors,
        vm[None],
        K[None],
        width,
        height,
        sh_degree=sh_degree,
        backgrounds=background[None],
        render_depth=False,
        render_normals=False,
    )
    img = out.colors  # [1,H,W,3]
    inputs = [leaves[k] for k in params]
    acc = [torch.zeros_like(x) for x in inputs]
    for s in range(n_samples):
        z = (torch.randint(0, 2, (1, height, width, 1), generator=generator) * 2 - 1).to(img.dtype).to(img.device)
        grads = torch.autograd.grad(
            img, inputs, grad_outputs=z.expand_as(img), retain_graph=s < n_samples - 1, allow_unused=True
        )
        for a, gr in zip(acc, grads):
            if gr is not None:
                a += gr.detach() ** 2
    return {k: a / n_samples for k, a in zip(params, acc)}


def fisher_diagonal(
    g: Gaussians,
    viewmat: Tensor | np.ndarray,
    K: Tensor | np.ndarray,
    width: int,
    height: int,
    *,
    params: Sequence[str] = FISHERRF_PARAMS,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    method: Method | None = None,
    n_samples: int = 2,
    generator: torch.Generator | None = None,
    activation: Activation = "exact",
) -> dict[str, Tensor]:
    """diag(J^T J) of one view's rendered RGB (channels summed per pixel, background
    included) w.r.t. the named raw parameters.

    Args:
        g: the model (raw parameters, any device).
        viewmat: [4,4] world-to-camera (OpenCV). K: [3,3] intrinsics. width, height: px.
        params: names from ``Gaussians.PARAM_NAMES``; default FisherRF's (no rotations).
        background: RGB behind the Gaussians, in [0,1].
        method: "exact" (CPU only) or "hutchinson"; None = exact on CPU, Hutchinson on CUDA.
        n_samples: Hutchinson probes (ignored by "exact").
        activation: "exact" or "fisherrf" (see the module docstring).

    Returns:
        {name: tensor shaped like that parameter}, >= 0; zero for Gaussians the view does
        not render.
    """
    bad = [k for k in params if k not in PARAM_NAMES]
    if bad:
        raise ValueError(f"unknown Fisher parameters {bad}; choose from {list(PARAM_NAMES)}")
    if activation not in ("exact", "fisherrf"):
        raise ValueError(f"activation must be 'exact' or 'fisherrf', got {activation!r}")
    device = g.means.device
    method = method or ("exact" if device.type == "cpu" else "hutchinson")
    if method == "exact" and device.type != "cpu":
        raise ValueError("the exact Fisher diagonal runs on the CPU kernel; use method='hutchinson' on CUDA")
    if method not in ("exact", "hutchinson"):
        raise ValueError(f"method must be 'exact' or 'hutchinson', got {method!r}")
    if method == "hutchinson" and n_samples < 1:
        raise ValueError(f"n_samples must be >= 1 for Hutchinson's estimator, got {n_samples}")
    dt = g.means.dtype
    vm = torch.as_tensor(viewmat, dtype=dt, device=device)
    Kt = torch.as_tensor(K, dtype=dt, device=device)
    bg = torch.as_tensor(background, dtype=dt, device=device)
    leaves = _leaves(g, params)
    if method == "exact":
        H = _exact(leaves, params, g.sh_degree, vm, Kt, int(width), int(height), bg)
    else:
        H = _hutchinson(
            leaves,
            params,
            g.sh_degree,
            vm,
            Kt,
            int(width),
            int(height),
            bg,
            n_samples,
            generator or torch.Generator().manual_seed(0),
        )
    return _chain_activation(H, leaves, activation)


def flatten(H: dict[str, Tensor], params: Sequence[str]) -> Tensor:
    """The named entries of ``fisher_diagonal``'s result concatenated into one [P] vector."""
    return torch.cat([H[k].reshape(-1) for k in params])
