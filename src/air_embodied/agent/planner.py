"""The AIR agent as a planner: map -> reason -> synthesise, and the closed loop.

Registered as ``air`` (everything), ``air-no-manip`` (never manipulates),
``air-no-loop`` (no closed-loop correction) and ``llm-only`` (no uncertainty map, no
manipulation: the reasoner alone). Each decision builds the voxel map from the
current model, asks the reasoner for L_H, and turns it into a batch of views or one
manipulation; the views are then handed out one per ``select``. Decisions are logged in
``agent/log.jsonl`` and the map of each in ``agent/map_NNN.npz``; on resume the episode's
journal replays the decisions, so the reasoner is not asked again.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..fileio import write_jsonl
from ..geometry import inverse, pose_error, transform_points
from ..grasps import top_grasps
from ..perception import RGBD
from ..planners.base import Decision, ManipulationAction, PlanContext, Planner, PlannerSetup, ViewAction, ViewCheck
from ..planners.knock import can_topple
from ..planners.reorient import reorient_action
from .backends import make_reasoner
from .closed_loop import ModelSurface, check_view, training_offset
from .config import AgentConfig, MapConfig, ViewConfig, kappa_r
from .gain import estimate_gain
from .manipulation import synthesize_manipulation
from .mapping import MapState, build_map
from .reasoner import Reasoner, Situation
from .schema import Understanding
from .tools import Toolbox
from .view_value import CoverageValue, FisherValue, ViewValue
from .viewpoints import pick_candidates, synthesize_views

_STATE = (
    "queue",
    "pending",
    "failed",
    "moved_at",
    "records",
    "exposed",
    "supplement_left",
    "last_plan",
    "replan_left",
    "tried_dirs",
    "tried_grasps",
    "seen_manips",
    "stopped",
    "no_manip",
    "last_outcome",
    "corrections",
)


def _view_poses(ctx: PlanContext) -> np.ndarray:
    """Camera-to-world poses [T,4,4] of the views trained on so far (object frame)."""
    poses = [np.asarray(v.c2w, np.float64) for v in ctx.trainer.views]
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def _view_positions(ctx: PlanContext) -> np.ndarray:
    """Camera positions [T,3] of the views trained on so far (object frame)."""
    return _view_poses(ctx)[:, :3, 3]


def _camera_direction(ctx: PlanContext) -> list[float] | None:
    """Unit [3] from the object's centre to the camera of the last view (object frame)."""
    if not ctx.trainer.views:
        return None
    d = ctx.trainer.views[-1].c2w[:3, 3].numpy() - np.asarray(ctx.center, float)
    n = float(np.linalg.norm(d))
    return None if n < 1e-9 else (d / n).tolist()


class AirPlanner(Planner):
    """The AIR agent (module docstring; docs/agent.md)."""

    name = "air"
    variant: dict = {}

    takes_reasoner = True

    def __init__(
        self, config: AgentConfig | None = None, reasoner: Reasoner | None = None, run_dir: Path | None = None
    ) -> None:
        """``run_dir``: where the agent keeps its log and maps (``agent/`` in it; None: nowhere)."""
        self.cfg = replace(config or AgentConfig(), **self.variant)
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.reasoner = reasoner or make_reasoner(self.cfg.reasoner, rules=self.cfg.rules)
        self.queue: list[dict] = []  # planned views: c2w (object frame), target, terms
        self.pending = None  # (position, views then, manipulations then) of the last view handed out
        self.failed: list[np.ndarray] = []  # positions of views that could not be executed
        # (views, manipulations) when the arm last moved, and len(failed) then: the views
        # failed since, asked again from the same joints, fail again, so are not options
        self.moved_at: tuple[tuple[int, int], int] = ((-1, -1), 0)
        self.records: list[dict] = []
        self.exposed: dict | None = None
        self.supplement_left = 0
        self.last_plan: dict | None = None
        self.replan_left = False
        self.tried_dirs: list[np.ndarray] = []
        self.tried_grasps: list[dict] = []
        self.seen_manips = 0
        self.stopped: str | None = None
        self.no_manip = False
        self.last_outcome: dict | None = None
        self.corrections: list[np.ndarray] = []  # camera-frame ICP corrections of the views (t m, rotvec rad)
        self._surface: tuple[int, ModelSurface] | None = None
        self._map: tuple[tuple, MapState] | None = None  # (what it was built from, the map) of the last decision

    @classmethod
    def from_setup(cls, setup: PlannerSetup) -> AirPlanner:
        reasoner = make_reasoner(setup.reasoner, setup.llm) if setup.reasoner != "rule" else None
        return cls(reasoner=reasoner, run_dir=setup.run_dir)

    # ------------------------------------------------------------------ select
    def select(self, ctx: PlanContext, k: int = 1) -> Decision:
        n = len(ctx.trainer.views)
        here = (n, ctx.manipulations_done)
        if tuple(self.moved_at[0]) != here:
            self.moved_at = (here, len(self.failed))
        if self.pending is not None and here == tuple(self.pending[1:]):
            self.failed.append(np.asarray(self.pending[0]))
        self.pending = None
        if ctx.manipulations_done > self.seen_manips:
            self._manipulated(ctx)
        if self.stopped:
            return Decision()
        note = ""
        if not self.queue:
            act, note = self._decide(ctx)
            if act is not None:
                return Decision([act], note)
        if not self.queue:
            return Decision(note=note)
        v = self.queue.pop(0)
        self.pending = (v["c2w"][:3, 3].copy(), n, ctx.manipulations_done)
        return Decision([ViewAction(v["c2w"], v.get("candidate"), v["terms"]["score"])], note)

    def _manipulated(self, ctx: PlanContext) -> None:
        """Take in the outcome of the manipulation the episode executed (closed loop)."""
        self.seen_manips = ctx.manipulations_done
        lm = dict(ctx.last_manipulation or {"kind": "knock_over", "outcome": "not_executed"})
        plan = self.last_plan or {}
        lm.update(contact_height=plan.get("contact_height", 2 / 3), direction=plan.get("direction"))
        self.last_outcome = lm
        self.queue.clear()
        if lm["outcome"] in ("toppled", "reoriented") and plan.get("down") is not None:
            self.exposed = {"name": "exposed", "direction": plan["down"]}
            self.supplement_left = self.cfg.rules.supplement_views
            self.replan_left = False
        else:
            self.replan_left = not plan.get("replanned", False)
        self._log(
            {
                "event": "outcome",
                "n_views": len(ctx.trainer.views),
                "outcome": lm,
                "expected_tilt_deg": plan.get("expected_tilt_deg"),
            }
        )

    # ------------------------------------------------------------------ decide
    def _decide(self, ctx: PlanContext) -> tuple[ManipulationAction | None, str]:
        """Map once, then reason and synthesise; a manipulation that cannot be executed is
        ruled out and the reasoner asked once more, on the same map. The manipulation (None:
        views were queued, or the agent stops) and the decision's line for the run log."""
        t0 = time.perf_counter()
        mc = self.cfg.map
        # Nothing the map depends on changes until a view is taken, a manipulation is done or
        # the object estimate moves: a view the motion planner turned down reuses the map.
        key = (
            len(ctx.trainer.views),
            ctx.manipulations_done,
            np.asarray(ctx.T_world_object).tobytes(),
            ctx.estimate.obb_pose.tobytes(),
            ctx.estimate.obb_extents.tobytes(),
            float(ctx.radius),
        )
        if self._map is not None and self._map[0] == key:
            state, reused = self._map[1], True
        else:
            box = (ctx.estimate.obb_pose, ctx.estimate.obb_extents * mc.box_margin)
            state = build_map(
                ctx.trainer.gaussians,
                ctx.center,
                ctx.radius,
                ctx.T_world_object,
                ctx.reachable,
                ctx.table_z,
                mc,
                self.cfg.views.min_camera_z,
                uncertainty=self.cfg.use_map,
                box=box,
                taken=_view_positions(ctx),
                taken_poses=_view_poses(ctx),
            )
            self._map, reused = (key, state), False
        t_map = time.perf_counter() - t0
        # the estimate in the world, once per decision
        world = ctx.estimate.transformed(ctx.T_world_object, support_z=ctx.table_z)
        images = self._images(ctx, state) if getattr(self.reasoner, "wants_images", False) else None
        last_mask = (
            ctx.trainer.views[-1].mask.numpy() if ctx.trainer.views and ctx.trainer.views[-1].mask is not None else None
        )
        for attempt in range(2):
            t1 = time.perf_counter()
            sit = self._situation(ctx, state, world)
            und = self.reasoner.decide(sit, images, Toolbox(state, ctx.estimate, world, last_mask))
            und = Understanding.model_validate(und.model_dump())  # whatever the backend, the schema holds
            t_reason = time.perf_counter() - t1
            rec = {
                "event": "decision",
                "decision_index": sit.decision_index,
                "n_views": len(ctx.trainer.views),
                "reasoner": self.reasoner.name,
                "situation": sit.text(),
                "gain": sit.gain,
                "understanding": und.model_dump(),
                "map_reused": reused or attempt > 0,
            }
            if getattr(self.reasoner, "transcript", None) is not None:
                rec["llm"], self.reasoner.transcript = self.reasoner.transcript, []
            action, notes = None, []
            if und.decision == "views":
                notes += self._plan_views(ctx, state, und, rec)
            elif und.decision == "manipulation":
                action, why = self._plan_manipulation(ctx, state, world, und, rec)
                if action is None:
                    notes.append(why)
                    self.no_manip = True
            else:
                self.stopped = und.reason
            # decision_s includes the map on the first
            note = self._finish_record(
                rec, state, und, notes, t0 if attempt == 0 else t1, t_map if attempt == 0 else 0.0, t_reason
            )
            if not (und.decision == "manipulation" and action is None):
                break
        return action, note

    def _finish_record(
        self, rec, state: MapState, und: Understanding, notes: list[str], t0: float, t_map: float, t_reason: float
    ) -> str:
        """Complete and keep the decision's record; its line for the run log."""
        rec.update(
            notes=notes,
            map_s=t_map,
            reason_s=t_reason,
            decision_s=time.perf_counter() - t0,
            regions=[r.summary() for r in state.regions],
        )
        if self.run_dir is not None:
            (self.run_dir / "agent").mkdir(exist_ok=True)
            state.map.save(
                self.run_dir / "agent" / f"map_{rec['decision_index']:03d}.npz",
                samples=state.samples,
                sample_omega=state.sample_omega,
                sample_observable=state.sample_observable,
            )
        self._log(rec)
        return und.line() + ("" if not notes else " [" + "; ".join(notes) + "]")

    def _situation(self, ctx: PlanContext, state: MapState, world) -> Situation:
        """What the reasoner is told; ``world``: the object estimate in the world frame."""
        ok, why = can_topple(world)
        grasps_, no_grasp = top_grasps(world.points, ctx.table_z)
        fovx = 2 * math.atan(ctx.width / 2 / ctx.K[0, 0])
        kr = kappa_r(ctx.radius, fovx, self.cfg.views.fill, self.cfg.map.r_min, self.cfg.map.r_max)
        exposed = None
        if self.exposed is not None:
            exposed = state.region_along(
                self.exposed["name"], np.asarray(self.exposed["direction"]), self.cfg.map.cone_deg
            ).summary()
        regions = [r.summary() for r in state.regions] + ([exposed] if exposed else [])
        kinds = [k for k, fits in (("knock_over", ok), ("reorient", bool(grasps_))) if fits]
        allowed = self.cfg.manipulate and not self.no_manip and ctx.manipulations_left > 0
        views_left = ctx.views_total - len(ctx.trainer.views)
        gain = None
        if allowed and kinds and views_left > ctx.reperception_views:
            gain = estimate_gain(
                ctx.estimate.obb_pose,
                ctx.estimate.obb_extents,
                state.taken,  # the views taken, as the map was built from them
                state.samples[state.sample_observable],
                -state.down,
                views_left,
                ctx.reperception_views,
                self.cfg.rules.max_views,
                kinds,
                self.cfg.gain,
            ).summary()
        return Situation(
            regions=regions,
            height=world.height,
            footprint=world.footprint,
            can_topple=ok,
            topple_why=why,
            views_taken=len(ctx.trainer.views),
            views_total=ctx.views_total,
            manipulations_left=ctx.manipulations_left,
            manipulation_allowed=self.cfg.manipulate and not self.no_manip,
            reperception_views=ctx.reperception_views,
            kappa_r=kr,
            kappa_m=self.cfg.views.kappa_m,
            last_manipulation=self.last_outcome,
            replan_left=self.replan_left,
            exposed=exposed,
            supplement_left=self.supplement_left,
            decision_index=sum(r["event"] == "decision" for r in self.records),
            can_reorient=bool(grasps_),
            reorient_why=no_grasp,
            gain=gain,
            camera_direction=_camera_direction(ctx),
        )

    def _images(self, ctx: PlanContext, state: MapState) -> list[np.ndarray]:
        """Renders of the model from the 3 map samples with the highest Omega (64 px)."""
        K = ctx.K * (64 / ctx.width)
        K[2, 2] = 1.0
        out = []
        for i in np.argsort(-state.sample_omega, kind="stable")[:3]:
            with torch.no_grad():
                out.append(
                    ctx.trainer.render(
                        torch.as_tensor(state.sample_poses[i]),
                        torch.as_tensor(K, dtype=torch.float32),
                        64,
                        64,
                        depth=False,
                    )
                    .colors[0]
                    .numpy()
                )
        return out

    def _taken(self, ctx: PlanContext) -> np.ndarray:
        """Camera positions [T,3] of the views taken and of those that failed (object frame)."""
        pos = list(_view_positions(ctx)) + [np.asarray(p) for p in self.failed]
        return np.stack(pos) if pos else np.zeros((0, 3))

    def _plan_views(self, ctx: PlanContext, state: MapState, und: Understanding, rec: dict) -> list[str]:
        c = und.constraints
        vc = replace(self.cfg.views, kappa_m=c.min_spacing_m)
        n = min(c.n_views, ctx.budget_left)
        if vc.options == "candidates":  # every reachable candidate, valued by the measure
            motion_time = ctx.motion_time if vc.path_cost == "time" else None
            picks = pick_candidates(
                ctx.candidates,
                ctx.available,
                n,
                self._taken(ctx),
                ctx.T_world_object,
                ctx.joint_distance,
                vc,
                self._view_value(ctx, state),
                state.map.read("omega", ctx.candidates[:, :3, 3]),
                motion_time=motion_time,
            )
            by_time = motion_time is not None
            notes = [
                f"the views: {len(picks)} of {int(ctx.available.sum())} reachable candidates, by {vc.measure}"
                + (", paying for the arm's motion time" if by_time else "")
                + (" (no motion planner: by joint distance)" if vc.path_cost == "time" and not by_time else "")
                + " (the targets and the distance above are the reasoner's, logged; the candidates keep their own)"
            ]
        else:  # free space toward the reasoner's targets
            since = self.failed[self.moved_at[1] :]
            vps, notes = synthesize_views(
                state,
                [(t.region, np.asarray(t.direction)) for t in und.targets],
                n,
                c.distance_m,
                self._taken(ctx),
                ctx.T_world_object,
                ctx.joint_distance,
                ctx.table_z,
                vc,
                (self.cfg.map.r_min, self.cfg.map.r_max),
                np.stack(since) if since else np.zeros((0, 3)),
                self._view_value(ctx, state),
            )
            picks = [(None, v) for v in vps]
        self.queue = [{"c2w": v.c2w, "target": v.target, "terms": v.terms, "candidate": k} for k, v in picks]
        if self.exposed is not None and any(t.region == self.exposed["name"] for t in und.targets):
            self.supplement_left = max(0, self.supplement_left - len(picks))
            if not picks:
                self.supplement_left = 0
        if not picks and vc.options != "candidates":  # nothing reachable toward the targets
            avail = np.flatnonzero(ctx.available)
            if len(avail):  # the best reachable candidate by the map
                phi = state.map.read("omega", ctx.candidates[avail, :3, 3])
                i = int(avail[int(np.argmax(phi))])
                self.queue = [
                    {
                        "c2w": ctx.candidates[i],
                        "target": "fallback",
                        "terms": {"score": float(phi.max()), "candidate": i},
                        "candidate": None,
                    }
                ]
                notes.append(f"fallback to candidate {i} (the map's highest Omega among reachable candidates)")
        if not self.queue:
            self.stopped = "no reachable viewpoint is left"
        rec["viewpoints"] = [
            {"target": q["target"], "position": q["c2w"][:3, 3].tolist(), **q["terms"]} for q in self.queue
        ]
        return notes

    def _view_value(self, ctx: PlanContext, state: MapState) -> ViewValue | None:
        """The measure ``ViewConfig.measure`` names, on what the robot has now (None: phi)."""
        m = self.cfg.views.measure
        if m == "fisher":
            return FisherValue(
                ctx.trainer.gaussians, list(_view_poses(ctx)), ctx.K, ctx.width, ctx.height, seed=ctx.step
            )
        if m == "coverage":
            return CoverageValue(ctx.estimate.obb_pose, ctx.estimate.obb_extents, state.taken, self.cfg.gain)
        return None

    def _plan_manipulation(
        self, ctx: PlanContext, state: MapState, world, und: Understanding, rec: dict
    ) -> tuple[ManipulationAction | None, str]:
        plan = und.manipulation
        if plan.kind == "reorient":
            return self._plan_reorientation(ctx, state, und, rec)
        T_ow = inverse(ctx.T_world_object)
        u = (state.samples - state.center) / np.linalg.norm(state.samples - state.center, axis=1, keepdims=True)

        def seen(d_world: np.ndarray) -> float:  # reachable share of the samples within 45 deg of a world direction
            cone = u @ (T_ow[:3, :3] @ d_world) >= math.cos(math.radians(45))
            return float(state.sample_observable[cone].mean()) if cone.any() else 0.0

        m, cands = synthesize_manipulation(world, plan, ctx.table_z, ctx.can_execute, tried=self.tried_dirs, seen=seen)
        if cands:
            state.map.write(
                "action",
                transform_points(T_ow, np.stack([c.contact_world for c in cands])),
                np.array([max(c.phi_a, 1e-3) for c in cands]),
            )
        rec["manipulation_candidates"] = [
            {"direction": c.direction.tolist(), "height_fraction": c.height_fraction, "phi_a": c.phi_a}
            for c in cands[:8]
        ]
        if m is None:
            return None, f"no executable {plan.kind} among {len(cands)} scored contact points"
        self.tried_dirs.append(m.direction)
        replanned = self.last_outcome is not None and self.last_outcome.get("outcome") != "toppled" and self.replan_left
        expected = 90.0 if plan.kind == "knock_over" else 0.0
        self.last_plan = {
            "kind": plan.kind,
            "contact_height": m.height_fraction,
            "direction": m.direction.tolist(),
            "down": state.down.tolist(),
            "replanned": replanned,
            "expected_tilt_deg": expected,
        }
        self.replan_left = False
        rec["manipulation"] = {
            "direction": m.direction.tolist(),
            "height_fraction": m.height_fraction,
            "phi_a": m.phi_a,
            "contact_world": m.contact_world.tolist(),
        }
        return ManipulationAction(
            m.waypoints, kind=plan.kind, reason=und.reason, expected_tilt_deg=expected, direction=m.direction
        ), ""

    def _plan_reorientation(
        self, ctx: PlanContext, state: MapState, und: Understanding, rec: dict
    ) -> tuple[ManipulationAction | None, str]:
        """The best executable pick-turn-place (``planners.reorient``), grasps tried before skipped."""
        action, why = reorient_action(ctx, self.tried_grasps, reason=und.reason)
        if action is None:
            return None, f"no executable reorientation: {why}"
        self.tried_grasps.append(action.grasp)
        replanned = self.last_outcome is not None and self.last_outcome.get("kind") == "reorient" and self.replan_left
        self.last_plan = {
            "kind": "reorient",
            "down": state.down.tolist(),
            "replanned": replanned,
            "expected_tilt_deg": action.expected_tilt_deg,
            "turn_deg": action.turn_deg,
        }
        self.replan_left = False
        rec["manipulation"] = {"turn_deg": action.turn_deg, **action.grasp}
        return action, ""

    # ------------------------------------------------------------------ closed loop
    def verify_view(
        self, ctx: PlanContext, action: ViewAction, capture: RGBD, commanded: np.ndarray, moves_done: int
    ) -> ViewCheck | None:
        if not self.cfg.closed_loop:
            return None
        n = len(ctx.trainer.views)
        if self._surface is None or self._surface[0] != n:
            self._surface = (n, ModelSurface.from_views([RGBD.of(v) for v in ctx.trainer.views]))
        H, W = capture.depth.shape
        Kt = torch.as_tensor(capture.K, dtype=torch.float32)

        def alpha(c2w):
            with torch.no_grad():
                return ctx.trainer.render(torch.as_tensor(c2w), Kt, W, H, depth=False).alphas[0, ..., 0].numpy()

        offset, estimate = training_offset(self.corrections, self.cfg.loop)
        chk = check_view(action.c2w, commanded, capture, self._surface[1], alpha, moves_done, self.cfg.loop, offset)
        if "camera_correction" in chk.record:
            self.corrections.append(np.asarray(chk.record["camera_correction"]))
        if estimate is not None:
            t, r = pose_error(estimate, np.eye(4))
            chk.record["hand_eye_estimate"] = {"mm": 1000 * t, "deg": float(np.degrees(r))}
        self._log({"event": "view_check", "n_views": n, **chk.record})
        return chk

    # ------------------------------------------------------------------ bookkeeping
    def summary(self) -> dict:
        """The reasoner's record: decisions, how many a valid answer of the reasoner itself
        decided (a rule or replayed decision is valid by construction), and the fallbacks to
        the rules by kind (``llm.FALLBACKS``) with their reasons."""
        return reasoner_summary([r for r in self.records if r["event"] == "decision"], self.reasoner.name)

    def _log(self, rec: dict) -> None:
        self.records.append(rec)
        if self.run_dir is not None:
            (self.run_dir / "agent").mkdir(exist_ok=True)
            write_jsonl(self.run_dir / "agent" / "log.jsonl", self.records)

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in _STATE}

    def load_state_dict(self, state: dict) -> None:
        for k in _STATE:
            if k in state:
                setattr(self, k, state[k])
        self._surface = None
        self._map = None


def reasoner_summary(decisions: list[dict], name: str) -> dict:
    """``summary`` of decision records (``agent/log.jsonl``): each LLM decision's transcript
    ends in ``validated`` or ``fallback``."""
    fallbacks: dict[str, int] = {}
    reasons: list[str] = []
    for d in decisions:
        last = (d.get("llm") or [{}])[-1]
        if last.get("event") == "fallback":
            kind = last.get("kind", "invalid")
            fallbacks[kind] = fallbacks.get(kind, 0) + 1
            reasons.append(last.get("reason", ""))
    s = [d["reason_s"] for d in decisions if "reason_s" in d]
    return {
        "reasoner": name,
        "reasoner_decisions": len(decisions),
        "reasoner_valid": len(decisions) - len(reasons),
        "reasoner_fallbacks": fallbacks,
        "reasoner_fallback_reasons": reasons[:20],
        "reasoner_s_median": float(np.median(s)) if s else None,
    }


class AirNoManipPlanner(AirPlanner):
    """The agent without manipulation."""

    name = "air-no-manip"
    variant = {"manipulate": False}


class LLMOnlyPlanner(AirPlanner):
    """The paper's "GPT-4o only" control: the reasoner chooses from the object's box and
    images (with ``--vision``) without the uncertainty map (every region reads Omega = 1),
    and never manipulates. With the ``rule`` reasoner it spreads views over the reachable
    directions."""

    name = "llm-only"
    variant = {"use_map": False, "manipulate": False, "views": ViewConfig(options="voxels", measure="omega")}


class AirNoLoopPlanner(AirPlanner):
    """The agent without closed-loop correction (views are trained with the reported pose)."""

    name = "air-no-loop"
    variant = {"closed_loop": False}


class AirNoManipFisherPlanner(AirPlanner):
    """``air-no-manip`` whose views are picked by FisherRF's information gain on the model
    (``ViewConfig.measure="fisher"``): an ablation of the view measure."""

    name = "air-no-manip-fisher"
    variant = {"manipulate": False, "views": ViewConfig(options="voxels", measure="fisher")}


class AirNoManipCoveragePlanner(AirPlanner):
    """``air-no-manip`` whose views are picked by the perceived box's coverage
    (``ViewConfig.measure="coverage"``): an ablation of the view measure."""

    name = "air-no-manip-coverage"
    variant = {"manipulate": False, "views": ViewConfig(options="voxels", measure="coverage")}


class AirNoManipSpherePlanner(AirPlanner):
    """``air-no-manip`` whose option set lies on spheres at the framing distance, directions
    5 deg apart, instead of the map's voxel centres (``ViewConfig.options="sphere"``): an
    ablation of where Stage II's candidate positions come from."""

    name = "air-no-manip-sphere"
    variant = {"manipulate": False, "views": ViewConfig(options="sphere", measure="omega")}


class AirNoManipFisherMapPlanner(AirPlanner):
    """``air-no-manip`` whose map reads FisherRF's information gain of each sample view
    instead of the depth-weight entropy (``MapConfig.measure="fisher"``): an ablation of
    the map's measure."""

    name = "air-no-manip-fmap"
    variant = {
        "manipulate": False,
        "map": MapConfig(measure="fisher", n_samples=72),
        "views": ViewConfig(options="voxels", measure="omega"),
    }


class AirJointsPlanner(AirPlanner):
    """The agent paying for its views in the joint distance from where the arm is
    (``ViewConfig(path_cost="joints")``, eq. 1's own path cost and the default until the
    robot's motion time measured better), instead of the motion time: an ablation of eq.
    1's path cost (docs/agent.md, Stage II)."""

    name = "air-joints"
    variant = {"views": ViewConfig(path_cost="joints")}


class AirNoManipJointsPlanner(AirPlanner):
    """``air-no-manip`` with ``air-joints``'s path cost."""

    name = "air-no-manip-joints"
    variant = {"manipulate": False, "views": ViewConfig(path_cost="joints")}


class AirNoManipVoxelsPlanner(AirPlanner):
    """``air-no-manip`` with the paper's Stage II: views synthesised in free space on the
    map's voxel centres toward the reasoner's targets, picked by phi
    (``ViewConfig(options="voxels", measure="omega")``, the default until the candidates
    measured better: docs/agent.md, Stage II)."""

    name = "air-no-manip-voxels"
    variant = {"manipulate": False, "views": ViewConfig(options="voxels", measure="omega")}
