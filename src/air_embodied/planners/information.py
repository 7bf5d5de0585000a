"""Information-based NBV baselines: Uncertainty (Lee et al., RA-L 2022) and FisherRF
(Jiang et al., ECCV 2024), both on the 3DGS model."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..splat.fisher import FISHERRF_PARAMS, Activation, Method, fisher_diagonal, flatten
from ..splat.gaussians import Gaussians
from ..uncertainty import UncertaintyConfig, entropy_map
from .base import Decision, PlanContext, Planner, PlannerSetup, ViewAction, best_available


class UncertaintyPlanner(Planner):
    """The candidate with the highest Omega (share of uncertain pixels)."""

    name = "uncertainty"

    def __init__(self, config: UncertaintyConfig | None = None) -> None:
        self.cfg = config or UncertaintyConfig()

    def select(self, ctx: PlanContext, k: int = 1) -> Decision:
        g = ctx.trainer.gaussians
        scores = np.full(len(ctx.candidates), -np.inf)
        for i in np.flatnonzero(ctx.available):
            scores[i] = entropy_map(
                g, ctx.candidates[i], ctx.K, ctx.width, ctx.height, ctx.center, ctx.radius, self.cfg
            ).omega
        return Decision(best_available(scores, ctx, k), scores=scores)


class UncertaintyFootprintPlanner(UncertaintyPlanner):
    """``uncertainty`` with Omega over the object's projected pixels rather than all
    pixels (the paper's M), so that a close view does not win by filling the image."""

    name = "uncertainty-footprint"

    def __init__(self, config: UncertaintyConfig | None = None) -> None:
        super().__init__(config or UncertaintyConfig(normalise="footprint"))


def expected_information_gain(H_train: torch.Tensor, H_cands: list[torch.Tensor], lam: float) -> np.ndarray:
    """FisherRF's acquisition of each candidate: sum(H_cand / (H_train + lambda)), all
    diagonals flat [P]."""
    inv = 1.0 / (H_train + lam + 1e-30)
    return np.array([float((h * inv).sum()) for h in H_cands])


def view_fisher(
    g: Gaussians,
    c2w: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    params: Sequence[str] = FISHERRF_PARAMS,
    method: Method | None = None,
    n_samples: int = 64,
    generator: torch.Generator | None = None,
    activation: Activation = "exact",
) -> torch.Tensor:
    """[P] the diagonal Fisher information of ``g`` rendered from camera-to-world ``c2w``
    [4,4] with intrinsics ``K`` at ``width`` x ``height`` px, flattened over ``params``."""
    H = fisher_diagonal(
        g,
        np.linalg.inv(c2w),
        K,
        width,
        height,
        params=params,
        method=method,
        n_samples=n_samples,
        generator=generator,
        activation=activation,
    )
    return flatten(H, params)


class FisherRFPlanner(Planner):
    """FisherRF's acquisition: the candidate maximising sum(H_cand / (H_train + lambda)),
    H the diagonal Fisher information of a rendered view (``splat.fisher``); greedy for
    batches (each pick is added to H_train).

    Defaults are FisherRF's: lambda = ``lam`` = 1e-6 absolute (``reg_lambda``), every
    parameter but the rotations, all SH coefficients. ``relative=True`` makes lambda
    ``lam`` x mean(H_train) instead. On CPU the diagonal is exact (the kernel's squared
    per-pixel gradients); on CUDA it is Hutchinson's estimate with ``n_samples`` probes.
    """

    name = "fisherrf"

    def __init__(
        self,
        lam: float = 1e-6,
        relative: bool = False,
        params: Sequence[str] = FISHERRF_PARAMS,
        method: Method | None = None,
        n_samples: int = 64,
        activation: Activation = "exact",
        seed: int = 0,
    ) -> None:
        if lam < 0:
            raise ValueError(f"fisherrf: lam must be >= 0, got {lam}")
        self.lam = lam
        self.relative = relative
        self.params = tuple(params)
        self.method = method
        self.n_samples = n_samples
        self.activation = activation
        self.seed = seed

    def diagonal(self, ctx: PlanContext, c2w: np.ndarray, gen: torch.Generator) -> torch.Tensor:
        """[P] Fisher diagonal of the model seen from camera-to-world ``c2w``."""
        return view_fisher(
            ctx.trainer.gaussians,
            c2w,
            ctx.K,
            ctx.width,
            ctx.height,
            self.params,
            method=self.method,
            n_samples=self.n_samples,
            generator=gen,
            activation=self.activation,
        )

    @classmethod
    def from_setup(cls, setup: PlannerSetup) -> FisherRFPlanner:
        return cls(seed=setup.seed, n_samples=setup.fisher_samples)

    def select(self, ctx: PlanContext, k: int = 1) -> Decision:
        gen = torch.Generator().manual_seed(self.seed * 100_003 + ctx.step)
        H_train = torch.stack(
            [
                self.diagonal(ctx, v.c2w.numpy() if isinstance(v.c2w, torch.Tensor) else np.asarray(v.c2w), gen)
                for v in ctx.trainer.views
            ]
        ).sum(0)
        avail = np.flatnonzero(ctx.available)
        H_cand = {int(i): self.diagonal(ctx, ctx.candidates[i], gen) for i in avail}
        out: list[ViewAction] = []
        first = None
        for _ in range(min(k, len(avail))):
            lam = self.lam * float(H_train.mean()) if self.relative else self.lam
            left = [i for i in H_cand if all(a.candidate != i for a in out)]
            scores = np.full(len(ctx.candidates), -np.inf)
            scores[left] = expected_information_gain(H_train, [H_cand[i] for i in left], lam)
            if not out:
                first = scores
            i = int(np.argmax(scores))
            out.append(ViewAction(ctx.candidates[i], i, float(scores[i])))
            H_train = H_train + H_cand[i]
        return Decision(out, scores=first)
