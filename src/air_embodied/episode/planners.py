"""The planners an episode can run, by name.

Every built-in planner is listed here explicitly (the baselines from ``planners``, the
agent's from ``agent``), so which names exist never depends on which modules happen to
have been imported. A planner of your own joins with ``register_planner``::

    @register_planner
    class MyPlanner(Planner):
        name = "mine"
        def select(self, ctx, k=1): ...

and runs as ``EpisodeConfig(planner="mine")`` (in this process; ``bench`` workers must
import your module too).
"""

from __future__ import annotations

from ..agent.planner import (
    AirJointsPlanner,
    AirNoLoopPlanner,
    AirNoManipCoveragePlanner,
    AirNoManipFisherMapPlanner,
    AirNoManipFisherPlanner,
    AirNoManipJointsPlanner,
    AirNoManipPlanner,
    AirNoManipSpherePlanner,
    AirNoManipVoxelsPlanner,
    AirPlanner,
    LLMOnlyPlanner,
)
from ..planners.base import Planner, PlannerSetup
from ..planners.heuristic import RandomPlanner, UniformKnockPlanner, UniformPlanner, UniformReorientPlanner
from ..planners.information import FisherRFPlanner, UncertaintyFootprintPlanner, UncertaintyPlanner

PLANNERS: dict[str, type[Planner]] = {
    cls.name: cls
    for cls in (
        AirPlanner,
        AirNoManipPlanner,
        AirNoLoopPlanner,
        LLMOnlyPlanner,
        AirNoManipFisherPlanner,
        AirNoManipCoveragePlanner,
        AirNoManipSpherePlanner,
        AirNoManipFisherMapPlanner,
        AirNoManipVoxelsPlanner,
        AirJointsPlanner,
        AirNoManipJointsPlanner,
        RandomPlanner,
        UniformPlanner,
        UniformKnockPlanner,
        UniformReorientPlanner,
        UncertaintyPlanner,
        UncertaintyFootprintPlanner,
        FisherRFPlanner,
    )
}
_BUILTIN = frozenset(PLANNERS)


def register_planner(cls: type[Planner]) -> type[Planner]:
    """Add a planner class under its ``name`` (usable as a decorator); a name already taken
    by another class is an error."""
    if not getattr(cls, "name", ""):
        raise ValueError(f"{cls.__qualname__}: a planner needs a non-empty class attribute `name`")
    have = PLANNERS.get(cls.name)
    if have is not None and have is not cls:
        raise ValueError(f"planner name {cls.name!r} is taken by {have.__module__}.{have.__qualname__}")
    PLANNERS[cls.name] = cls
    return cls


def unregister_planner(name: str) -> None:
    """Remove a planner added with ``register_planner`` (the built-in ones stay)."""
    if name not in _BUILTIN:
        PLANNERS.pop(name, None)


def planner_class(name: str) -> type[Planner]:
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; available: {', '.join(PLANNERS)}")
    return PLANNERS[name]


def make_planner(name: str, setup: PlannerSetup | None = None) -> Planner:
    """The planner ``name`` as an episode with ``setup`` runs it."""
    return planner_class(name).from_setup(setup or PlannerSetup())
