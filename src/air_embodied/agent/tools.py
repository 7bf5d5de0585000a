"""The perception and voxel tools a model may call (VoxPoser's APIs, as named functions).

A model never writes code that runs: it names one of these tools with JSON arguments,
the arguments are validated against the tool's schema, and our function answers with
JSON. Unknown tools and bad arguments get an error message back, never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..perception import ObjectEstimate
from .mapping import MapState


class _NoArgs(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Region(BaseModel):
    model_config = ConfigDict(extra="forbid")
    region: str = Field(max_length=32, description="a region name from the situation (e.g. '+x-z', 'contact')")


class _Point(BaseModel):
    model_config = ConfigDict(extra="forbid")
    point: list[float] = Field(min_length=3, max_length=3, description="object-frame position, m")


class _Mark(BaseModel):
    model_config = ConfigDict(extra="forbid")
    region: str = Field(max_length=32)
    label: int = Field(ge=1, le=8, description="target index to record in phi_t")


class ToolRequest(BaseModel):
    """What a model answers to call a tool instead of deciding (structured-output form)."""

    model_config = ConfigDict(extra="forbid")
    tool: Literal["get_bbox", "get_centroid", "get_mask_summary", "read_voxels", "read_voxel_at", "mark_voxels"]
    arguments: dict[str, Any] = Field(default_factory=dict)


TOOL_ARGS: dict[str, type[BaseModel]] = {
    "get_bbox": _NoArgs,
    "get_centroid": _NoArgs,
    "get_mask_summary": _NoArgs,
    "read_voxels": _Region,
    "read_voxel_at": _Point,
    "mark_voxels": _Mark,
}
TOOL_DOCS = {
    "get_bbox": "the object's estimated boxes: axis-aligned (object frame) and oriented (world), m",
    "get_centroid": "the object's estimated centroid, object frame, m",
    "get_mask_summary": "the object's 2D mask in the last captured view: area (px), centroid (px), bounding box (px)",
    "read_voxels": "the voxel map along a region: mean Omega, whether a reachable view sees it, samples",
    "read_voxel_at": "Omega and observability of the voxel at an object-frame point",
    "mark_voxels": "record a region as target `label` in the map's phi_t",
}


def tool_request_schema() -> dict:
    """JSON schema of a tool request: one branch per tool with its exact arguments (so a
    server's grammar cannot let a model ramble inside them)."""
    branches = []
    for name, model in TOOL_ARGS.items():
        args = model.model_json_schema()
        args.pop("title", None)
        branches.append(
            {
                "type": "object",
                "properties": {"tool": {"const": name}, "arguments": args},
                "required": ["tool", "arguments"],
                "additionalProperties": False,
            }
        )
    return {"anyOf": branches}


def openai_tools() -> list[dict]:
    """The tools in the OpenAI ``tools`` format."""
    out = []
    for name, model in TOOL_ARGS.items():
        schema = model.model_json_schema()
        schema.pop("title", None)
        out.append(
            {"type": "function", "function": {"name": name, "description": TOOL_DOCS[name], "parameters": schema}}
        )
    return out


@dataclass
class Toolbox:
    """The tools bound to one decision's state (object frame unless named otherwise)."""

    state: MapState
    estimate: ObjectEstimate
    world_estimate: ObjectEstimate
    last_mask: np.ndarray | None = None

    def call(self, name: str, arguments: Any) -> dict:
        """Run tool ``name`` with ``arguments`` (validated); errors come back as
        ``{"error": ...}``."""
        if name not in TOOL_ARGS:
            return {"error": f"unknown tool {str(name)[:40]!r}; tools: {', '.join(TOOL_ARGS)}"}
        if isinstance(arguments, str):
            import json

            try:
                arguments = json.loads(arguments or "{}")
            except json.JSONDecodeError as e:
                return {"error": f"arguments are not JSON: {e}"}
        try:
            args = TOOL_ARGS[name].model_validate(arguments if arguments is not None else {})
        except ValidationError as e:
            return {"error": f"bad arguments for {name}: {e.errors(include_url=False)[:3]}"}
        return getattr(self, "_" + name)(args)

    def _get_bbox(self, a) -> dict:
        e, w = self.estimate, self.world_estimate
        return {
            "aabb_object": np.round(e.aabb, 4).tolist(),
            "obb_world_center": np.round(w.obb_pose[:3, 3], 4).tolist(),
            "obb_world_extents": np.round(w.obb_extents, 4).tolist(),
            "height_world": round(w.height, 4),
            "footprint_world": [round(v, 4) for v in w.footprint],
        }

    def _get_centroid(self, a) -> dict:
        return {"centroid_object": np.round(self.estimate.centroid, 4).tolist()}

    def _get_mask_summary(self, a) -> dict:
        m = self.last_mask
        if m is None or not m.any():
            return {"area_px": 0}
        v, u = np.nonzero(m)
        return {
            "area_px": int(m.sum()),
            "centroid_px": [round(float(u.mean()), 1), round(float(v.mean()), 1)],
            "bbox_px": [int(u.min()), int(v.min()), int(u.max()), int(v.max())],
            "image_px": list(m.shape[::-1]),
        }

    def _region(self, name: str):
        return next((r for r in self.state.regions if r.name == name), None)

    def _read_voxels(self, a) -> dict:
        r = self._region(a.region)
        return (
            r.summary()
            if r is not None
            else {"error": f"no region {a.region!r}; regions: {', '.join(x.name for x in self.state.regions)}"}
        )

    def _read_voxel_at(self, a) -> dict:
        p = np.asarray(a.point, float)
        if not np.all(np.isfinite(p)):
            return {"error": "the point must be finite"}
        vm = self.state.map
        return {
            "omega": float(vm.read("omega", p[None], default=math.nan)[0]),
            "observable": bool(vm.read("observable", p[None])[0] > 0.5),
            "inside_map": bool(vm.index(p[None])[1][0]),
        }

    def _mark_voxels(self, a) -> dict:
        r = self._region(a.region)
        if r is None:
            return {"error": f"no region {a.region!r}"}
        c = self.state.map.centers()
        rel = c - self.state.center
        cone = (rel @ r.direction) >= math.cos(math.radians(30)) * np.linalg.norm(rel, axis=1)
        self.state.map.write("target", c[cone], float(a.label))
        return {"marked_voxels": int(cone.sum())}
