"""Information-based NBV baselines: Uncertainty (Lee et al., RA-L 2022) and FisherRF
(Jiang et al., ECCV 2024), both on the 3DGS model."""

from __future__ import annotations

import numpy as np
import torch

from ..splat.gaussians import Gaussians
from ..splat.rasterize import rasterization
from ..uncertainty import UncertaintyConfig, entropy_map
from .base import PlanContext, Planner, ViewAction, best_available, register


@register
class UncertaintyPlanner(Planner):
    """The candidate with the highest Omega (share of uncertain pixels)."""

    name = "uncertainty"

    def __init__(self, config: UncertaintyConfig | None = None) -> None:
        self.cfg = config or UncertaintyConfig()

    def select(self, ctx: PlanContext, k: int = 1) -> list[ViewAction]:
        g = ctx.trainer.gaussians
        scores = np.full(len(ctx.candidates), -np.inf)
        for i in np.flatnonzero(ctx.available):
            scores[i] = entropy_map(g, ctx.candidates[i], ctx.K, ctx.width, ctx.height, ctx.center, ctx.radius, self.cfg).omega
        self.scores = scores
        return best_available(scores, ctx, k)


@register
class UncertaintyFootprintPlanner(UncertaintyPlanner):
    """``uncertainty`` with Omega over the object's projected pixels rather than all
    pixels (the paper's M), so that a close view does not win by filling the image."""

    name = "uncertainty-footprint"

    def __init__(self, config: UncertaintyConfig | None = None) -> None:
        super().__init__(config or UncertaintyConfig(normalise="footprint"))


FISHER_PARAMS = ("means", "quats", "scales", "opacities", "sh0")


def fisher_diagonal(g: Gaussians, c2w: np.ndarray, K: np.ndarray, width: int, height: int, n_samples: int, gen: torch.Generator, background=(1.0, 1.0, 1.0)) -> torch.Tensor:
    """Hutchinson estimate of diag(J^T J) for the rendered RGB image of one view.

    J = d(image)/d(params) over ``FISHER_PARAMS``; E[(J^T v)^2] = diag(J^T J) for
    Rademacher v. Returns a flat [P] tensor (concatenated parameters).
    """
    params = [getattr(g, k).detach().clone().requires_grad_(True) for k in FISHER_PARAMS]
    means, quats, scales, opac, sh0 = params
    colors = torch.cat([sh0, g.shN.detach()], 1)
    dt = means.dtype
    vm = torch.tensor(np.linalg.inv(c2w), dtype=dt)[None]
    Kt = torch.tensor(K, dtype=dt)[None]
    out = rasterization(means, quats, torch.exp(scales), torch.sigmoid(opac), colors, vm, Kt, width, height, sh_degree=g.sh_degree, backgrounds=torch.tensor([background], dtype=dt), render_depth=False, render_normals=False)
    img = out.colors
    acc = None
    for s in range(n_samples):
        v = torch.randint(0, 2, img.shape, generator=gen).to(dt) * 2 - 1
        grads = torch.autograd.grad(img, params, grad_outputs=v, retain_graph=s < n_samples - 1)
        sq = torch.cat([gr.reshape(-1) for gr in grads]) ** 2
        acc = sq if acc is None else acc + sq
    return acc / n_samples


@register
class FisherRFPlanner(Planner):
    """Expected information gain sum(H_cand / (H_train + lambda)) with diagonal Fisher
    information; greedy for batches (each pick is added to H_train).

    lambda = ``lam`` x mean(H_train): relative, so that parameters no training view
    constrains (H_train ~ 0) weigh in boundedly whatever the image size and model scale.
    """

    name = "fisherrf"

    def __init__(self, lam: float = 0.1, n_samples: int = 2, seed: int = 0) -> None:
        self.lam = lam
        self.n_samples = n_samples
        self.seed = seed

    def select(self, ctx: PlanContext, k: int = 1) -> list[ViewAction]:
        g = ctx.trainer.gaussians
        gen = torch.Generator().manual_seed(self.seed * 100_003 + ctx.step)
        H_train = None
        for v in ctx.trainer.views:
            c2w = v.c2w.numpy() if isinstance(v.c2w, torch.Tensor) else v.c2w
            h = fisher_diagonal(g, c2w, ctx.K, ctx.width, ctx.height, self.n_samples, gen)
            H_train = h if H_train is None else H_train + h
        avail = np.flatnonzero(ctx.available)
        H_cand = {int(i): fisher_diagonal(g, ctx.candidates[i], ctx.K, ctx.width, ctx.height, self.n_samples, gen) for i in avail}
        out: list[ViewAction] = []
        for _ in range(min(k, len(avail))):
            inv = 1.0 / (H_train + self.lam * float(H_train.mean()) + 1e-30)
            scores = np.full(len(ctx.candidates), -np.inf)
            for i, h in H_cand.items():
                if all(a.candidate != i for a in out):
                    scores[i] = float((h * inv).sum())
            if not out:
                self.scores = scores
            i = int(np.argmax(scores))
            out.append(ViewAction(ctx.candidates[i], i, float(scores[i])))
            H_train = H_train + H_cand[i]
        return out
