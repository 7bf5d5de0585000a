"""The planner interface: given the model, the candidates and the budget, choose actions.

Planners see observations (through the trainer's views), the model and candidate poses,
and return actions; they never touch the world. The AIR agent (a later planner) will
also return ``ManipulationAction``s and may see the object move.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Union

import numpy as np

from ..splat.trainer import Trainer


@dataclass
class ViewAction:
    """Move the camera to ``c2w`` ([4,4] OpenCV); ``candidate`` indexes the candidate set."""

    c2w: np.ndarray
    candidate: int | None = None
    score: float | None = None


@dataclass
class ManipulationAction:
    """Execute tool-centre-point ``waypoints`` [M,4,4] (e.g. knock the object over)."""

    waypoints: np.ndarray
    reason: str = ""


Action = Union[ViewAction, ManipulationAction]


@dataclass
class PlanContext:
    """What a planner may look at.

    candidates [M,4,4] reachable camera poses; available [M] bool (not used, not failed);
    trainer: the model and the views so far; K [3,3], width, height: the camera used for
    scoring; center [3], radius: the object's bounding sphere (m, world); budget_left:
    views still to capture; rng: the planner's random generator; step: index of the pick.
    """

    candidates: np.ndarray
    available: np.ndarray
    trainer: Trainer
    K: np.ndarray
    width: int
    height: int
    center: np.ndarray
    radius: float
    budget_left: int
    rng: np.random.Generator
    step: int


class Planner(ABC):
    name: ClassVar[str] = ""

    def reset(self, ctx: PlanContext) -> None:
        """Called once, after the initial views, before the first ``select``."""

    @abstractmethod
    def select(self, ctx: PlanContext, k: int = 1) -> list[Action]:
        """Choose up to ``k`` actions."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


REGISTRY: dict[str, type[Planner]] = {}


def register(cls: type[Planner]) -> type[Planner]:
    REGISTRY[cls.name] = cls
    return cls


def make_planner(name: str, **kwargs) -> Planner:
    if name not in REGISTRY:
        raise ValueError(f"unknown planner {name!r}; available: {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name](**kwargs)


def best_available(scores: np.ndarray, ctx: PlanContext, k: int) -> list[ViewAction]:
    """The k highest-scoring available candidates (ties: lowest index)."""
    s = np.where(ctx.available, scores, -np.inf)
    order = np.argsort(-s, kind="stable")[: min(k, int(ctx.available.sum()))]
    return [ViewAction(ctx.candidates[i], int(i), float(s[i])) for i in order]
