"""Heuristic baselines: Random and Uniform."""

from __future__ import annotations

import numpy as np

from .base import Decision, ManipulationAction, PlanContext, Planner, ViewAction
from .knock import knock_over_action
from .reorient import reorient_action


class RandomPlanner(Planner):
    """Uniformly random among the reachable, unused candidates."""

    name = "random"

    def select(self, ctx: PlanContext, k: int = 1) -> Decision:
        idx = np.flatnonzero(ctx.available)
        pick = ctx.rng.choice(idx, size=min(k, len(idx)), replace=False)
        return Decision([ViewAction(ctx.candidates[i], int(i)) for i in pick])


def spread_plan(taken: np.ndarray, candidates: np.ndarray, available: np.ndarray, n: int) -> list[int]:
    """Indices of ``n`` available candidates in farthest-point order from the positions
    [T,3] already taken (each pick is the available candidate farthest from all earlier)."""
    idx = np.flatnonzero(available)
    if len(idx) == 0 or n <= 0:
        return []
    pos = candidates[idx, :3, 3]
    d = np.min(np.linalg.norm(pos[:, None] - taken[None], axis=-1), axis=1) if len(taken) else np.full(len(idx), np.inf)
    plan: list[int] = []
    while len(plan) < min(n, len(idx)):
        j = int(np.argmax(np.where(np.isin(idx, plan), -1.0, d)))
        plan.append(int(idx[j]))
        d = np.minimum(d, np.linalg.norm(pos - pos[j], axis=1))
    return plan


def _taken_positions(ctx: PlanContext) -> np.ndarray:
    return np.stack([np.asarray(v.c2w)[:3, 3] for v in ctx.trainer.views])


class UniformPlanner(Planner):
    """A fixed trajectory of the budget's size, spread evenly over the candidates
    (farthest-point order from the views already taken), independent of the model. After
    the object moves, the rest of the trajectory is planned again the same way over the
    candidates that are reachable then."""

    name = "uniform"

    def __init__(self) -> None:
        self.plan: list[int] = []

    def reset(self, ctx: PlanContext) -> None:
        self.plan = spread_plan(_taken_positions(ctx), ctx.candidates, ctx.available, ctx.budget_left)

    def object_moved(self, ctx: PlanContext) -> None:
        self.reset(ctx)

    def select(self, ctx: PlanContext, k: int = 1) -> Decision:
        out = []
        for _ in range(k):
            nxt = next((i for i in self.plan if ctx.available[i] and i not in [a.candidate for a in out]), None)
            if nxt is None:  # every planned pose used or failed: the farthest available one
                rest = spread_plan(_taken_positions(ctx), ctx.candidates, ctx.available, 1)
                if not rest:
                    break
                nxt = rest[0]
            out.append(ViewAction(ctx.candidates[nxt], nxt))
        return Decision(out)

    def state_dict(self) -> dict:
        return {"plan": list(self.plan)}

    def load_state_dict(self, state: dict) -> None:
        self.plan = list(state.get("plan", []))


class _UniformOnceManipulating(UniformPlanner):
    """Uniform views; once half the view budget is spent, one scripted manipulation
    (``_manipulation``), then Uniform's spread again in the object frame, which now reaches
    the newly exposed face. A mechanical control: manipulation without any reasoning."""

    verb = ""

    def __init__(self) -> None:
        super().__init__()
        self.decided = False

    def _manipulation(self, ctx: PlanContext) -> tuple[ManipulationAction | None, str]:
        raise NotImplementedError

    def select(self, ctx: PlanContext, k: int = 1) -> Decision:
        if not self.decided and ctx.manipulations_left > 0 and ctx.views_total - ctx.budget_left >= ctx.views_total / 2:
            self.decided = True
            action, why = self._manipulation(ctx)
            if action is not None:
                return Decision([action], note=f"{self.verb}: {action.reason}")
            return Decision(super().select(ctx, k).actions, note=f"no {self.verb}: {why}")
        return super().select(ctx, k)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "decided": self.decided}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.decided = bool(state.get("decided", False))


class UniformKnockPlanner(_UniformOnceManipulating):
    """Uniform views and one scripted knock-over half-way, if the perceived geometry says
    the object can topple (``planners.knock``)."""

    name = "uniform-knock"
    verb = "knock over"

    def _manipulation(self, ctx: PlanContext) -> tuple[ManipulationAction | None, str]:
        return knock_over_action(ctx)


class UniformReorientPlanner(_UniformOnceManipulating):
    """Uniform views and one scripted reorientation half-way (``planners.reorient``: pick
    the object up, turn it onto a side, put it down), whatever its shape; a grasp that
    failed is tried once more with the next candidate. The counterpart of
    ``uniform-knock`` for objects that do not topple."""

    name = "uniform-reorient"
    verb = "reorient"

    def __init__(self) -> None:
        super().__init__()
        self.tried: list[dict] = []
        self.retried = False

    def _manipulation(self, ctx: PlanContext) -> tuple[ManipulationAction | None, str]:
        action, why = reorient_action(ctx, self.tried)
        if action is not None:
            self.tried.append(action.grasp)
        return action, why

    def object_moved(self, ctx: PlanContext) -> None:
        super().object_moved(ctx)
        last = ctx.last_manipulation or {}
        if last.get("outcome") == "grasp_failed" and not self.retried:
            self.retried, self.decided = True, False

    def state_dict(self) -> dict:
        return {**super().state_dict(), "tried": list(self.tried), "retried": self.retried}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.tried = list(state.get("tried", []))
        self.retried = bool(state.get("retried", False))
