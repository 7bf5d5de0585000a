"""Next-best-view planners behind one interface, registered by name."""

from . import heuristic, information  # noqa: F401  (registration)
from .base import REGISTRY, Action, ManipulationAction, PlanContext, Planner, ViewAction, ViewCheck, make_planner

__all__ = [
    "REGISTRY",
    "Action",
    "ManipulationAction",
    "PlanContext",
    "Planner",
    "ViewAction",
    "ViewCheck",
    "make_planner",
]
