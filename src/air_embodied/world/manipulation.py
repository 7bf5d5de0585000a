"""Manipulation primitives (moved to ``air_embodied.primitives``, which needs no simulator)."""

from ..primitives import knock_over_waypoints, push_waypoints  # noqa: F401
