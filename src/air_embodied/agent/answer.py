"""The answer a language model writes, built per decision from the situation.

A model does not write L_H (``schema.Understanding``) itself: it picks from the choices
the situation offers, in a compact form, and ``to_understanding`` fills in the rest from
the situation (directions, Omega, observability, cause). ``answer_model(situation)`` is a
pydantic model and its JSON schema is what the server's grammar enforces, so the schema
sent is the schema checked: a discriminated union on ``decision``

- ``{"decision": "views", "targets": [REGION, ...], "n_views": N, "distance_m": D,
  "min_spacing_m": S, "reason": TEXT}``: the targets are names of observable regions;
- ``{"decision": "manipulation", "kind": KIND, "direction": DIR, "contact_height": H,
  "reason": TEXT}``: the kinds the object allows (``push`` always, ``knock_over`` when it
  can topple, ``reorient`` when a grasp fits); DIR is ``auto`` (the synthesis chooses),
  ``last`` (the last manipulation's, after one) or a horizontal world axis;
- ``{"decision": "stop", "reason": TEXT}``,

where every number is one of a few values (enums: llama.cpp's grammar cannot bound a
float) and the reason is plain text of bounded length. A decision the situation rules out
(a manipulation with none left, views with no observable region) is not in the union.
What the shape cannot say (whether a view toward the target is reachable, whether a
manipulation can be executed) is still checked by the planner.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated, Literal, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, create_model

from .reasoner import Situation, region_target
from .schema import Constraints, ManipulationPlan, Understanding

REASON_CHARS = 160
# One byte a character (so the answer's length bounds its tokens); no quotes or escapes.
REASON_PATTERN = r"^[A-Za-z0-9 ,.;:()+\-/%'=<>]{0,%d}$".replace("%d", str(REASON_CHARS))
MAX_TARGETS = 4
AXES = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0)}


@dataclass(frozen=True)
class Choices:
    """What one decision may answer (each tuple non-empty where its decision is offered)."""

    decisions: tuple[str, ...]
    regions: tuple[str, ...] = ()
    n_views: tuple[int, ...] = ()
    distances: tuple[float, ...] = ()
    spacings: tuple[float, ...] = ()
    kinds: tuple[str, ...] = ()
    directions: tuple[str, ...] = ()
    heights: tuple[float, ...] = ()


def _grid(values, lo: float, hi: float) -> tuple[float, ...]:
    return tuple(sorted({round(min(max(v, lo), hi), 2) for v in values}))


def choices(s: Situation) -> Choices:
    """The situation's choices: observable regions to look at, the budget's view counts,
    distances about kappa_r (m), spacings about kappa_m (m), and the manipulations left."""
    regions = tuple(r["name"] for r in s.regions if r["observable"] and not r["contact"])
    decisions = ["stop"]
    kw: dict = {}
    if regions and s.views_left >= 1:
        decisions.insert(0, "views")
        kw.update(
            regions=regions,
            n_views=tuple(range(1, min(MAX_TARGETS, s.views_left) + 1)),
            distances=_grid([0.8 * s.kappa_r, s.kappa_r, 1.25 * s.kappa_r], 0.15, 0.5),
            spacings=_grid([0.5 * s.kappa_m, s.kappa_m, 2 * s.kappa_m], 0.0, 0.3),
        )
    if s.manipulation_allowed and s.manipulation_usable:
        kinds = (("knock_over",) if s.can_topple else ()) + ("push",) + (("reorient",) if s.can_reorient else ())
        last = s.last_manipulation or {}
        dirs = ("auto",) + (("last",) if last.get("direction") is not None else ()) + tuple(AXES)
        decisions.insert(len(decisions) - 1, "manipulation")
        kw.update(kinds=kinds, directions=dirs, heights=(0.5, 0.67, 0.8, 0.9))
    return Choices(decisions=tuple(decisions), **kw)


def _not_bool(v):
    if isinstance(v, bool):  # Literal[1] would take True (True == 1); JSON schema does not
        raise ValueError("a number is expected, not a boolean")
    return v


def _lit(values: tuple):
    lit = Literal[values]  # type: ignore[valid-type]
    return Annotated[lit, BeforeValidator(_not_bool)] if not isinstance(values[0], str) else lit


_REASON = Field(max_length=REASON_CHARS, pattern=REASON_PATTERN, description="why, in a few words")
_STRICT = ConfigDict(extra="forbid")


@lru_cache(maxsize=256)
def _model(c: Choices) -> type[BaseModel]:
    branches = []
    if "views" in c.decisions:
        branches.append(
            create_model(
                "Views",
                __config__=_STRICT,
                decision=(Literal["views"], ...),
                targets=(list[_lit(c.regions)], Field(min_length=1, max_length=min(MAX_TARGETS, len(c.regions)))),
                n_views=(_lit(c.n_views), ...),
                distance_m=(_lit(c.distances), ...),
                min_spacing_m=(_lit(c.spacings), ...),
                reason=(str, _REASON),
            )
        )
    if "manipulation" in c.decisions:
        branches.append(
            create_model(
                "Manipulation",
                __config__=_STRICT,
                decision=(Literal["manipulation"], ...),
                kind=(_lit(c.kinds), ...),
                direction=(_lit(c.directions), ...),
                contact_height=(_lit(c.heights), ...),
                reason=(str, _REASON),
            )
        )
    branches.append(create_model("Stop", __config__=_STRICT, decision=(Literal["stop"], ...), reason=(str, _REASON)))
    if len(branches) == 1:
        return branches[0]
    union = Annotated[Union[tuple(branches)], Field(discriminator="decision")]  # noqa: UP007
    return create_model("Answer", __config__=_STRICT, answer=(union, ...))


def answer_model(s: Situation) -> type[BaseModel]:
    """The pydantic model of this situation's answers. A union is wrapped in a root field
    ``answer`` for pydantic only; ``parse`` and ``answer_schema`` hide it."""
    return _model(choices(s))


def parse(obj: dict, s: Situation) -> BaseModel:
    """Validate a reply's JSON object against the situation's answers (raises pydantic's
    ValidationError, a ValueError)."""
    m = answer_model(s)
    if "answer" in m.model_fields:
        return m.model_validate({"answer": obj}).answer
    return m.model_validate(obj)


def _inline(node, defs: dict):
    """The schema with local ``$ref``s replaced by their definitions, titles and pydantic's
    discriminator hints dropped (every server's grammar converter reads plain JSON schema)."""
    if isinstance(node, dict):
        if "$ref" in node:
            return _inline(defs[node["$ref"].rsplit("/", 1)[-1]], defs)
        return {k: _inline(v, defs) for k, v in node.items() if k not in ("title", "discriminator", "$defs")}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


def answer_schema(s: Situation) -> dict:
    """The JSON schema sent to the server for this situation (self-contained, no refs)."""
    m = answer_model(s)
    raw = m.model_json_schema()
    out = _inline(raw, raw.get("$defs", {}))
    if "answer" in m.model_fields:
        out = out["properties"]["answer"]
        out = {"anyOf": out.pop("oneOf")} if "oneOf" in out else out
    return out


def to_understanding(a: BaseModel, s: Situation) -> Understanding:
    """L_H from a parsed answer: region names become the situation's directions, Omega,
    observability and cause; ``auto`` becomes no direction (the synthesis chooses)."""
    by_name = {r["name"]: r for r in s.regions}
    if a.decision == "views":
        names = list(dict.fromkeys(a.targets))  # repeats add nothing
        targets = [region_target(by_name[n], None, "the model's choice") for n in names]
        return Understanding(
            targets=targets,
            decision="views",
            reason=a.reason,
            constraints=Constraints(n_views=a.n_views, distance_m=a.distance_m, min_spacing_m=a.min_spacing_m),
        )
    if a.decision == "manipulation":
        contact = next((r for r in s.regions if r["contact"]), None)
        if a.direction == "last":
            direction = list((s.last_manipulation or {}).get("direction") or ())
        else:
            direction = list(AXES[a.direction]) if a.direction in AXES else None
        return Understanding(
            targets=[region_target(contact, "contact face", "the model's choice")] if contact else [],
            decision="manipulation",
            reason=a.reason,
            manipulation=ManipulationPlan(kind=a.kind, direction=direction or None, contact_height=a.contact_height),
        )
    return Understanding(decision="stop", reason=a.reason, targets=[])


# ------------------------------------------------------------------ the longest answer
_NUMBER_CHARS = 52  # llama.cpp's JSON number: sign, 16 integral, 16 decimal digits, exponent


def longest(schema: dict) -> int:
    """Characters of the longest JSON text ``schema`` admits, written with one space after
    each ``:`` and ``,`` (tokens never outnumber characters, so this bounds the reply's
    tokens up to whitespace). Unbounded strings or arrays raise ValueError."""
    if "const" in schema:
        return len(_dumps(schema["const"]))
    if "enum" in schema:
        return max(len(_dumps(v)) for v in schema["enum"])
    for key in ("anyOf", "oneOf"):
        if key in schema:
            return max(longest(b) for b in schema[key])
    t = schema.get("type")
    if t == "object":
        props = schema.get("properties", {})
        if schema.get("additionalProperties", True) not in (False, None) and not props:
            raise ValueError("an object without properties is unbounded")
        inner = sum(len(_dumps(k)) + 2 + longest(v) for k, v in props.items())
        return 2 + inner + 2 * max(0, len(props) - 1)
    if t == "array":
        n = schema.get("maxItems")
        if n is None:
            raise ValueError("an array without maxItems is unbounded")
        return 2 + n * longest(schema["items"]) + 2 * max(0, n - 1)
    if t == "string":
        n = schema.get("maxLength")
        if n is None:
            raise ValueError("a string without maxLength is unbounded")
        return n + 2
    if t == "integer":
        lo, hi = schema.get("minimum"), schema.get("maximum")
        return max(len(str(lo)), len(str(hi))) if lo is not None and hi is not None else 17
    if t == "number":
        return _NUMBER_CHARS
    if t in ("boolean", "null"):
        return 5
    raise ValueError(f"no bound for schema {str(schema)[:80]}")


def max_tokens(schema: dict, margin: float = 1.2, extra: int = 16) -> int:
    """``max_tokens`` for a reply in ``schema``: its longest answer with a margin for the
    whitespace a server's grammar lets a model put between tokens."""
    return int(math.ceil(margin * longest(schema))) + extra


def _dumps(v) -> str:
    return json.dumps(v)
