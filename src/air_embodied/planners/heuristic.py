"""Heuristic baselines: Random and Uniform."""

from __future__ import annotations

import numpy as np

from .base import PlanContext, Planner, ViewAction, register


@register
class RandomPlanner(Planner):
    """Uniformly random among the reachable, unused candidates."""

    name = "random"

    def select(self, ctx: PlanContext, k: int = 1) -> list[ViewAction]:
        idx = np.flatnonzero(ctx.available)
        pick = ctx.rng.choice(idx, size=min(k, len(idx)), replace=False)
        return [ViewAction(ctx.candidates[i], int(i)) for i in pick]


@register
class UniformPlanner(Planner):
    """A fixed trajectory of the budget's size, spread evenly over the candidates
    (farthest-point order starting from the initial views), independent of the model."""

    name = "uniform"

    def __init__(self) -> None:
        self.plan: list[int] = []

    def reset(self, ctx: PlanContext) -> None:
        views = np.stack([v.c2w.numpy() if hasattr(v.c2w, "numpy") else v.c2w for v in ctx.trainer.views])[:, :3, 3]
        cand = ctx.candidates[:, :3, 3]
        pts = np.concatenate([views, cand])
        # farthest-point order seeded with the initial views: start from view 0 and
        # force the other initial views in first
        order = list(range(len(views)))
        d = np.min(np.linalg.norm(pts[:, None] - views[None], axis=-1), axis=1)
        while len(order) < len(views) + min(ctx.budget_left, len(cand)):
            d_c = np.where(np.isin(np.arange(len(pts)), order), -1, d)
            i = int(d_c.argmax())
            order.append(i)
            d = np.minimum(d, np.linalg.norm(pts - pts[i], axis=1))
        self.plan = [i - len(views) for i in order[len(views):]]

    def select(self, ctx: PlanContext, k: int = 1) -> list[ViewAction]:
        out = []
        for _ in range(k):
            nxt = next((i for i in self.plan if ctx.available[i] and i not in [a.candidate for a in out]), None)
            if nxt is None:  # every planned pose used or failed: the first available candidate
                idx = np.flatnonzero(ctx.available)
                if len(idx) == 0:
                    break
                nxt = int(idx[0])
            out.append(ViewAction(ctx.candidates[nxt], nxt))
        return out

    def state_dict(self) -> dict:
        return {"plan": list(self.plan)}

    def load_state_dict(self, state: dict) -> None:
        self.plan = list(state.get("plan", []))
