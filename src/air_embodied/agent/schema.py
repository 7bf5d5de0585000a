"""The reasoner's answer L_H = {l_t, l_Omega, l_o, l_d} as a validated schema.

Every reasoner (the offline ``rule`` one or a language model) answers in this schema; a
model's reply is parsed into it and rejected when it does not fit. Values that become
motions are bounded here (counts, distances, heights) and checked again by the robot's
own reachability and collision tests before anything moves. Nothing in a reply is ever
executed.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Cause = Literal["unseen", "under-sampled", "blurry", "contact face", "self-occluded"]


def _unit(v: list[float]) -> list[float]:
    a = np.asarray(v, float)
    n = float(np.linalg.norm(a))
    if not np.all(np.isfinite(a)) or n < 1e-6:
        raise ValueError(f"direction must be a finite non-zero 3-vector, got {v}")
    return (a / n).tolist()


class Target(BaseModel):
    """l_t, l_Omega, l_o: a region that needs more data."""

    model_config = ConfigDict(extra="forbid")
    region: str = Field(description="name of the region (e.g. '+x-z', 'contact')", max_length=32)
    direction: list[float] = Field(
        description="unit direction from the object's centre, object frame", min_length=3, max_length=3
    )
    cause: Cause
    omega: float = Field(ge=0.0, le=1.0, description="the map's uncertainty there")
    observable: bool = Field(description="some reachable view sees it (else only after a manipulation)")
    evidence: str = Field(default="", max_length=300)

    @field_validator("direction")
    @classmethod
    def _norm(cls, v):
        return _unit(v)


class Constraints(BaseModel):
    """How to take the views: how many, how far from the centre (m), and how far apart (m)."""

    model_config = ConfigDict(extra="forbid")
    n_views: int = Field(ge=1, le=4)
    distance_m: float = Field(ge=0.15, le=0.5)
    min_spacing_m: float = Field(ge=0.0, le=0.3)


class ManipulationPlan(BaseModel):
    """What to do to the object: push it or knock it over, along ``direction`` (world,
    horizontal part used; null: the synthesis chooses), touching it at ``contact_height``
    of its height; or reorient it (pick it up, turn it onto a side, put it down: the
    synthesis chooses the grasp and the turn, direction and contact_height are not used)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["knock_over", "push", "reorient"]
    direction: list[float] | None = Field(default=None, min_length=3, max_length=3)
    contact_height: float = Field(ge=0.2, le=0.95)

    @field_validator("direction")
    @classmethod
    def _horizontal(cls, v):
        if v is None:
            return v
        v = _unit(v)
        if np.hypot(v[0], v[1]) < 0.2:
            raise ValueError(f"a push direction needs a horizontal part, got {v}")
        return v


class Understanding(BaseModel):
    """L_H: the targets, the decision and its parameters, and why."""

    model_config = ConfigDict(extra="forbid")
    targets: list[Target] = Field(default_factory=list, max_length=8)
    decision: Literal["views", "manipulation", "stop"]
    reason: str = Field(max_length=500)
    constraints: Constraints | None = None
    manipulation: ManipulationPlan | None = None

    @model_validator(mode="after")
    def _consistent(self):
        if self.decision == "views" and (not self.targets or self.constraints is None):
            raise ValueError("decision 'views' needs at least one target and the constraints")
        if self.decision == "manipulation" and self.manipulation is None:
            raise ValueError("decision 'manipulation' needs the manipulation")
        return self

    def line(self) -> str:
        """One line for the run log: the targets, the decision and the reason."""
        t = (
            ", ".join(
                f"{x.region} ({x.cause}, omega {x.omega:.2f}{'' if x.observable else ', unobservable'})"
                for x in self.targets[:4]
            )
            or "none"
        )
        d = self.decision
        if self.decision == "views":
            d = f"{self.constraints.n_views} view(s) at {self.constraints.distance_m:.2f} m"
        elif self.decision == "manipulation":
            d = (
                "reorient (pick, turn onto a side, place)"
                if self.manipulation.kind == "reorient"
                else f"{self.manipulation.kind} at {self.manipulation.contact_height:.2f} of the height"
            )
        return f"targets: {t} -> {d}: {self.reason}"
