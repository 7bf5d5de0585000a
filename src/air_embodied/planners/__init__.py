"""Next-best-view planners behind one interface (``base``): the baselines Random and
Uniform (``heuristic``), Uncertainty and FisherRF (``information``), and the scripted
knock-over (``knock``). The planners an episode runs by name: ``episode.planners``."""

from .base import (
    Action,
    Decision,
    ManipulationAction,
    PlanContext,
    Planner,
    PlannerSetup,
    ViewAction,
    ViewCheck,
)

__all__ = [
    "Action",
    "Decision",
    "ManipulationAction",
    "PlanContext",
    "Planner",
    "PlannerSetup",
    "ViewAction",
    "ViewCheck",
]
