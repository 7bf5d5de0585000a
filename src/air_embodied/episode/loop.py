"""One active-reconstruction episode: plan -> execute -> integrate, then evaluate.

Protocol, identical for every planner (docs/episode.md): a survey view from above the
workspace and 3 spread views make the 4 initial views; the object is perceived from them
(``perception``), which fixes the object frame (the world frame as it is then) and the
candidate views around the estimated centre. The planner then picks views, or a
manipulation, until the view budget is spent. A manipulation is executed in physics,
the object is found again and its new pose registered to the model, which updates the
estimated ``T_world_object``; the re-perception views count as views and are trained on.

Run directory::

    config.json              what was run
    code.json                the code that started it (``provenance.code_version``)
    journal/NNNNN_<kind>.pkl every world action, planner decision, registration and step,
                             with the states after it (see ``journal.py``)
    checkpoints/model_NNN.pt trainer state after integration unit NNN
    capture/                 the dataset (transforms.json: object-frame poses, world poses beside)
    capture/object.json      ground-truth mesh path and pose (for other tools)
    candidates.json          the candidate camera poses (object frame), for the viewer
    steps.jsonl              one record per view, failed view and manipulation (its TCP
                             waypoints; a scoring planner's score of every candidate)
    estimates.jsonl          every object estimate and T_world_object
    gaussians.ply  mesh.ply  metrics.json  curve.png  renders.png   (at the end)

A killed run resumes from its directory bit-identically: nothing captured is re-captured.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from ..dataset import DatasetWriter, as_stored
from ..eval.images import average_contribution_rate
from ..fileio import atomic_write, write_jsonl
from ..geometry import farthest_point_order, inverse, look_at
from ..perception import RGBD, AcceptPolicy, RegistrationResult, Verdict, estimate_object
from ..planners import ManipulationAction, PlanContext, PlannerSetup, ViewAction
from ..progress import bar as progress_bar
from ..progress import write as write_line
from ..provenance import code_version, same_code
from ..splat.ply import save_ply
from ..splat.trainer import Trainer, View
from ..world import CameraConfig, SimWorld, WorldConfig
from ..world.base import MotionCost, Observation
from ..world.scene import SceneConfig
from . import reperception as rp
from .candidates import BAND_DEG, CandidateSet, candidate_poses
from .config import PROFILES, EpisodeConfig, config_differences
from .evaluation import Evaluation, quality_at
from .journal import Journal
from .manipulation import EXTRA_VIEWS, ManipulationChain, Unregistered, sees_object
from .model import Reconstruction
from .planners import make_planner, planner_class

SURVEY_HEIGHT = 0.45  # m: the first view looks straight down from this high above the workspace point


# what planners may see of a manipulation
OBSERVED_OUTCOME = (
    "kind",
    "at_view",
    "executed",
    "outcome",
    "tilt_deg",
    "displacement_m",
    "registration_fitness",
    "registration_refused",
    "refusal_reason",
    "registered_after_views",
    "grip",
    "turn_deg",
)
MAX_REJECTED = 20  # picks per decision the motion planner may turn down before one is executed regardless
MAX_CORRECTIONS = 2  # corrective moves per view, whatever a planner asks


class EpisodeError(RuntimeError):
    """The episode cannot go on (the object is not found, too few reachable views)."""


def episode_world(cfg: EpisodeConfig) -> SimWorld:
    """The simulated world an episode of ``cfg`` runs in (reset it to the object yourself)."""
    res = PROFILES[cfg.profile].resolution
    return SimWorld(
        WorldConfig(
            camera=CameraConfig(res, res),
            scene=SceneConfig(lights=cfg.lighting),
            pose_error=cfg.pose_error,
            hand_eye_error=cfg.hand_eye_error,
            hand_eye_seed=cfg.seed,
        )
    )


class Episode:
    """Set up (or resume) an episode in ``out``; ``run()`` completes it.

    ``world``: a ``World`` (default: a ``SimWorld`` for the config); evaluation needs the
    simulator's ground truth (``GroundTruth`` methods), nothing else does.
    """

    def __init__(self, cfg: EpisodeConfig, out: str | Path, progress: bool = True, log=write_line, world=None) -> None:
        self.cfg = cfg
        self.p = PROFILES[cfg.profile]
        self.out = Path(out)
        self.progress = progress
        self.log = log
        # everything is checked before anything is written to ``out``: a bad object, planner or
        # reasoner setting leaves no directory behind to block the corrected command
        cfg_path = self.out / "config.json"
        if cfg_path.exists():
            differ = config_differences(json.loads(cfg_path.read_text()), cfg)
            if differ:
                said = ", ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in differ.items())
                raise ValueError(
                    f"{cfg_path}: this directory holds a different run ({said}); choose another --out or delete it"
                )
        if cfg.reasoner != "rule" and not planner_class(cfg.planner).takes_reasoner:
            raise ValueError(f"EpisodeConfig.reasoner={cfg.reasoner!r}: planner {cfg.planner!r} has no reasoner")
        res = self.p.resolution
        self.world = world or episode_world(cfg)
        self.world.reset(cfg.object, seed=cfg.seed)
        self.K = self.world.cfg.camera.K
        self.eval = Evaluation(self.world, cfg, self.p)  # ground truth, for evaluation only
        setup = PlannerSetup(
            seed=cfg.seed, fisher_samples=self.p.fisher_samples, reasoner=cfg.reasoner, llm=cfg.llm, run_dir=self.out
        )
        self.planner = make_planner(cfg.planner, setup)
        self.out.mkdir(parents=True, exist_ok=True)
        if not cfg_path.exists():
            cfg_path.write_text(json.dumps(asdict(cfg), indent=1))
        self.code_started = self._record_code()
        self.journal = Journal(self.out / "journal")
        self.writer = DatasetWriter(
            self.out / "capture",
            self.K,
            res,
            res,
            meta={
                "object": self.world.obj.name,
                "planner": cfg.planner,
                "frame": "object (the world as the object was first seen); world poses in world_transform_matrix",
            },
        )
        (self.out / "capture" / "object.json").write_text(
            json.dumps(self.world.object_record(self.out / "capture"), indent=1)
        )
        self.rng = np.random.default_rng(cfg.seed)
        # what the robot knows (object frame unless named otherwise)
        self.T_wo = np.eye(4)
        self.estimate = None
        self.model = Reconstruction(
            self.p, cfg.seed, self.K, self.out / "checkpoints", cfg.n_initial, shading_degree=cfg.shading_degree
        )
        self.committed = 0
        self.steps: list[dict] = []
        self.estimates: list[dict] = []
        self.manipulations: list[dict] = []
        self.manip_left = cfg.manipulations
        self.cost = MotionCost()
        self.failed_views = 0
        self.rejected_picks = 0
        self.cands: CandidateSet | None = None  # set with the initial views
        self.stop_reason: str | None = None
        self.unregistered: Unregistered | None = None  # a manipulation whose registration was refused, waiting
        self.chain = ManipulationChain(
            move=self._move,
            journaled=self._journaled,
            reachable=self.world.reachable,
            radius=cfg.candidate_radii[0],
            workspace_xy=cfg.workspace_xy,
            table_z=self.world.table_z,
            seed=cfg.seed,
            # when a registration is trusted (perception.render_check)
            accept=AcceptPolicy(min_score=self.p.registration_min_score) if cfg.verify_registration else None,
        )
        self.t_start = time.perf_counter()

    # ---------------------------------------------------------------- journal
    def _snapshot(self) -> dict:
        return {
            "world": self.world.get_state(),
            "planner": self.planner.state_dict(),
            "rng": self.rng.bit_generator.state,
        }

    def _journaled(self, kind: str, fn):
        """``fn()``'s result, recorded; or, when resuming, the recorded one (states restored)."""
        e = self.journal.next(kind)
        if e is not None:
            self._restore(e)
            return e["result"]
        result = fn()
        self.journal.append(kind, {"result": result, **self._snapshot()})
        return result

    def _restore(self, e: dict) -> None:
        self.world.set_state(e["world"])
        self.planner.load_state_dict(e["planner"])
        self.rng.bit_generator.state = e["rng"]

    def _move(self, c2w_world: np.ndarray) -> Observation:
        obs = self._journaled("capture", lambda: self.world.move_camera(c2w_world))
        self.cost = self.cost + obs.cost
        if obs.success and self.cands is not None:
            self.cands.arm_moved()
        return obs

    # ---------------------------------------------------------------- model
    @property
    def radius(self) -> float:
        """The perceived object's bounding-sphere radius with a 10% margin, m."""
        return self.estimate.radius * 1.1

    @property
    def views(self) -> list[View]:
        return self.model.views

    @property
    def views_left(self) -> int:
        """Views the budget still allows; captures waiting for a registration count."""
        waiting = len(self.unregistered.found) if self.unregistered else 0
        return self.cfg.views - len(self.views) - waiting

    def _ensure_trainer(self) -> Trainer:
        return self.model.current(self.radius)

    def _integrate(self, new: list[View], rec: dict) -> None:
        """Train on new views (one unit: the initial views, or one view), checkpoint, and
        record the step with the curve quality."""
        e = self.journal.next("step")
        if e is not None:  # replayed: trained before the kill
            self.model.replayed(new)
            self._restore(e)
            self._add_step(e["result"])
            return
        trained = self.model.train(new, self.radius, progress=self.progress)
        rec = {**rec, "n_views": len(self.views), **trained, **self.eval.curve_quality(self._render_for_evaluation)}
        self.journal.append("step", {"result": rec, **self._snapshot()})
        self._add_step(rec)

    def _add_step(self, rec: dict) -> None:
        self.steps.append(rec)
        write_jsonl(self.out / "steps.jsonl", self.steps)

    def _commit(
        self, obs: Observation, kind: str, candidate: int | None = None, c2w_train: np.ndarray | None = None
    ) -> View:
        """Write a capture to the dataset with its object-frame pose (unless a resumed run
        already did) and return it as a training view. ``c2w_train``: a pose the closed loop
        estimated for it (object frame), used instead of the reported one."""
        T_ow = inverse(self.T_wo)
        c2w = T_ow @ obs.c2w if c2w_train is None else np.asarray(c2w_train, np.float64)
        if self.committed >= len(self.writer):
            extra = {
                "kind": kind,
                "joints": obs.joints.tolist(),
                "candidate": candidate,
                "T_world_object": self.T_wo.tolist(),
            }
            if c2w_train is not None:
                extra["reported_transform_matrix"] = (T_ow @ obs.c2w).tolist()  # OpenCV, object frame
            self.writer.add(obs.rgb, obs.depth, obs.mask, c2w, T_ow @ obs.c2w_commanded, world_c2w=obs.c2w, extra=extra)
        self.committed += 1
        rgb, depth = as_stored(obs.rgb, obs.depth)
        return View(
            rgb=torch.as_tensor(rgb),
            c2w=torch.as_tensor(c2w),
            K=torch.as_tensor(self.K, dtype=torch.float32),
            depth=torch.as_tensor(depth),
            mask=torch.as_tensor(obs.mask),
            ignore=torch.as_tensor(np.asarray(obs.robot_mask, bool) & ~np.asarray(obs.mask)),
            R_world=torch.as_tensor(self.T_wo[:3, :3]),
        )

    def _context(self) -> PlanContext:
        s = self.p.score_resolution
        K = self.K * (s / self.p.resolution)
        K[2, 2] = 1.0
        return PlanContext(
            candidates=self.cands.poses,
            available=self.cands.available,
            trainer=self._ensure_trainer(),
            K=K,
            width=s,
            height=s,
            center=self.estimate.center,
            radius=self.radius,
            budget_left=self.views_left,
            rng=self.rng,
            step=len(self.steps),
            estimate=self.estimate,
            T_world_object=self.T_wo.copy(),
            manipulations_left=0 if self.unregistered else self.manip_left,
            views_total=self.cfg.views,
            can_execute=self.world.tcp_reachable,
            can_grasp=lambda w: self.world.tcp_reachable(w, gripper_closed=False),
            table_z=self.world.table_z,
            manipulations_done=len(self.manipulations),
            reachable=self.world.reachable,
            joint_distance=self.world.joint_distance,
            motion_time=getattr(self.world, "motion_time", None),
            last_manipulation={k: v for k, v in self.manipulations[-1].items() if k in OBSERVED_OUTCOME}
            if self.manipulations
            else None,
            reperception_views=self.cfg.reperception_views,
        )

    def _render_for_evaluation(self, c2w: np.ndarray):
        """The model over the ground-truth renders' background, whatever it was trained on."""
        return self.model.render(c2w, background=self.eval.background)

    def _record_estimate(self, kind: str, **extra) -> None:
        self.estimates.append(
            {
                "kind": kind,
                "n_views": len(self.views),
                "T_world_object": self.T_wo.tolist(),
                "object": self.estimate.summary(),
                **extra,
            }
        )
        write_jsonl(self.out / "estimates.jsonl", self.estimates)

    def _perceive(self, views: list[View]) -> None:
        """Estimate the object (object frame) from ``views``; it rested on the table when
        first seen, so the table height bounds it below in the object frame too."""
        self.estimate = estimate_object([RGBD.of(v) for v in views], support_z=self.world.table_z)

    # ---------------------------------------------------------------- the loop
    def initial_views(self) -> None:
        """The 4 initial views (a survey from above the workspace point, then views spread
        around what it saw), the first object estimate, the candidates, the first training."""
        cfg = self.cfg
        z0 = self.world.table_z
        prior = np.array([*cfg.workspace_xy, z0])
        survey = self._move(look_at(prior + [0.0, 0.0, SURVEY_HEIGHT], prior, up=(1.0, 0.0, 0.0)))
        if not sees_object(survey):
            raise EpisodeError(
                f"the survey view from {SURVEY_HEIGHT} m above the workspace point {cfg.workspace_xy} does not see the "
                f"object ({survey.detail or 'no object pixels'}); put the object there or set workspace_xy"
            )
        rough = estimate_object([RGBD.of(survey)], support_z=z0)
        prov = candidate_poses(rough.center, cfg.candidate_radii, self.p.n_candidates, BAND_DEG, cfg.seed)
        prov = prov[self.world.reachable(prov)]
        # spread from the survey view; the seed turns the candidate spheres
        order = farthest_point_order(np.concatenate([survey.c2w[None, :3, 3], prov[:, :3, 3]]), len(prov) + 1, start=0)[
            1:
        ]
        obs = [survey]
        for i in order:
            if len(obs) >= cfg.n_initial:
                break
            o = self._move(prov[i - 1])
            if sees_object(o):
                obs.append(o)
        if len(obs) < cfg.n_initial:
            raise EpisodeError(
                f"only {len(obs)} of the {cfg.n_initial} initial views could be captured around the object"
            )
        views = [self._commit(o, "initial") for o in obs]
        self._perceive(views)
        poses = candidate_poses(
            self.estimate.center, cfg.candidate_radii, self.p.n_candidates, cfg.candidate_elev_deg, cfg.seed
        )
        # for the viewer
        atomic_write(self.out / "candidates.json", json.dumps({"frame": "object", "c2w": poses.tolist()}).encode())
        self.cands = CandidateSet.of(poses)
        self.cands.refresh_reach(self.T_wo, self.world.reachable)
        if self.cands.available.sum() < cfg.views - cfg.n_initial:
            raise EpisodeError(
                f"only {int(self.cands.available.sum())} reachable candidate views for a budget of "
                f"{cfg.views - cfg.n_initial} more"
            )
        self._record_estimate("initial")
        self._integrate(
            views,
            {
                "kind": "initial",
                "initial": True,
                "select_s": 0.0,
                "cost": sum((o.cost for o in obs), MotionCost()).as_dict(),
                "object": self.estimate.summary(),
            },
        )

    def run(self) -> dict:
        cfg = self.cfg
        self.initial_views()
        self._journaled("reset", lambda: self.planner.reset(self._context()))
        bar = progress_bar(
            cfg.views,
            f"{cfg.planner} on {self.world.obj.name}",
            "view",
            cfg.views - self.views_left,
            disable=not self.progress,
        )
        attempts = 0
        while self.views_left > 0 and self.stop_reason is None:
            if attempts >= 4 * cfg.views:
                self.stop_reason = f"{attempts} planner picks without filling the budget"
                break
            if not self.cands.available.any():
                self.stop_reason = "no reachable candidate view is left"
                break
            attempts += 1
            res = self._journaled("plan", self._select)
            for r in res.get("rejected", []):  # also when the plan was replayed from the journal
                if r["candidate"] is not None:  # (a free-space view is no candidate to set aside)
                    self.cands.rejected[r["candidate"]] = True
            self.rejected_picks += len(res.get("rejected", []))
            if res["note"]:
                self.log(f"  {cfg.planner}: {res['note']}")
            if not res["actions"]:
                self.stop_reason = (
                    f"the planner stopped: {res['note']}" if res["note"] else "the planner chose no action"
                )
                break
            a = res["actions"][0]
            n0 = self.views_left
            if isinstance(a, ManipulationAction):
                self._manipulate(a, res)
            else:
                self._take_view(a, res)
            if self.steps and "psnr" in self.steps[-1]:
                bar.set_postfix(refresh=False, psnr=f"{self.steps[-1]['psnr']:.2f}")
            bar.update(n0 - self.views_left)
        bar.close()
        if self.stop_reason:
            self.log(f"  stopped with {len(self.views)} of {cfg.views} views: {self.stop_reason}")
        if self.unregistered is not None:
            u = self.unregistered
            self.log(
                f"  the registration after the {u.action.kind} was never trusted: the {len(u.found)} views since are "
                "not merged, the model is as it was before it"
            )
        return self.finish()

    def _select(self) -> dict:
        """The planner's pick, checked by the motion planner from where the arm is now (what
        execution checks): a view with no collision-free motion from here is not executed
        and the planner picks again (a candidate is set aside until the arm next moves; a
        free-space view, the agent's, is seen as not taken by the planner's next select)."""
        t0 = time.perf_counter()
        rejected: list[dict] = []
        notes: list[str] = []
        while True:
            d = self.planner.select(self._context(), k=1)
            actions, scores = d.actions, d.scores
            if d.note:  # every pick's note counts, a turned-down pick's too
                notes.append(d.note)
            a = actions[0] if actions else None
            if not isinstance(a, ViewAction) or len(rejected) >= MAX_REJECTED:
                break
            fail, detail = self.world.plan_camera(self.T_wo @ a.c2w)
            if fail is None:
                break
            what = (
                f"candidate {a.candidate}"
                if a.candidate is not None
                else "the view at [" + ", ".join(f"{x:.3f}" for x in a.c2w[:3, 3]) + "] (object frame)"
            )
            rejected.append(
                {
                    "candidate": a.candidate,
                    "position": np.asarray(a.c2w[:3, 3]).tolist(),
                    "failure": fail.value,
                    "detail": detail,
                }
            )
            self.log(f"  {self.cfg.planner}: {what} has no motion from here ({fail.value}: {detail}); it picks again")
            if a.candidate is None:  # a free-space view: the planner sees it was not taken
                continue
            self.cands.rejected[a.candidate] = True
            if not self.cands.available.any():
                actions = []
                notes.append("no candidate view can be reached from where the arm is")
                break
        return {
            "actions": actions,
            "select_s": time.perf_counter() - t0,
            "note": "; ".join(dict.fromkeys(notes)),
            "scores": scores,
            "rejected": rejected,
        }

    def _take_view(self, a: ViewAction, plan: dict) -> None:
        c2w_world = self.T_wo @ a.c2w
        obs = self._move(c2w_world)
        rec = {
            "kind": "view",
            "candidate": a.candidate,
            "score": a.score,
            "select_s": plan["select_s"],
            "note": plan["note"],
            "requested": c2w_world.tolist(),
            "success": obs.success,
            "failure": obs.failure.value if obs.failure else None,
            "detail": obs.detail,
            "cost": obs.cost.as_dict(),
        }
        if plan.get("rejected"):
            rec["rejected"] = plan["rejected"]  # picks the motion planner turned down first (not executed)
        if plan.get("scores") is not None:  # every candidate's score (None: not scored), for the viewer
            rec["candidate_scores"] = [float(x) if np.isfinite(x) else None for x in plan["scores"]]
        if not obs.success:
            if a.candidate is not None:
                self.cands.failed[a.candidate] = True
            self.failed_views += 1
            self.log(f"  view failed ({rec['failure']}: {rec['detail']}); the planner picks again")
            self._add_step(rec)
            return
        if a.candidate is not None:
            self.cands.used[a.candidate] = True
        if self.unregistered is not None:  # no closed loop: it would check the view against a guessed pose
            self._wait_for_registration(obs, rec)
            return
        obs, c2w_train, checks = self._closed_loop(a, obs)
        rec["achieved"] = obs.c2w.tolist()
        rec["pose_error_m"], rec["pose_error_rad"] = obs.pose_error
        rec["object_moved_m"] = obs.object_moved
        if checks:
            rec["loop"] = checks
            rec["corrective_moves"] = sum(1 for c in checks if c.get("moved"))
        rec.update(
            self.eval.camera_error(c2w_world, c2w_train if c2w_train is not None else inverse(self.T_wo) @ obs.c2w)
        )
        if obs.object_moved:
            self.log(f"  warning: {obs.detail}")
        self._integrate([self._commit(obs, "view", a.candidate, c2w_train)], rec)

    def _closed_loop(self, a: ViewAction, obs: Observation) -> tuple[Observation, np.ndarray | None, list[dict]]:
        """The planner's checks of a view and its corrective moves (at most
        ``MAX_CORRECTIONS``): the capture to keep, the pose to train it with (object frame,
        None: as reported) and the checks' records."""
        checks: list[dict] = []
        commanded = a.c2w
        T_ow = inverse(self.T_wo)
        for moves in range(MAX_CORRECTIONS + 1):
            cap = RGBD(obs.rgb, obs.depth, obs.mask, obs.K, T_ow @ obs.c2w)
            chk = self._journaled("verify", lambda: self.planner.verify_view(self._context(), a, cap, commanded, moves))
            if chk is None:
                return obs, None, checks
            checks.append(dict(chk.record))
            if chk.move is None or moves == MAX_CORRECTIONS:
                return obs, chk.c2w_train, checks
            o2 = self._move(self.T_wo @ chk.move)
            if not o2.success:
                checks[-1]["moved"] = False
                checks[-1]["verdict"] += f"; the corrective move failed ({o2.detail}), the capture is kept"
                return obs, chk.c2w_train, checks
            checks[-1]["moved"] = True
            obs, commanded = o2, chk.move
        return obs, None, checks

    # ---------------------------------------------------------------- manipulation
    def _manipulate(self, a: ManipulationAction, plan: dict) -> None:
        cfg = self.cfg
        rec = {
            "kind": "manipulation",
            "manipulation": a.kind,
            "reason": a.reason,
            "select_s": plan["select_s"],
            "at_view": len(self.views),
            "waypoints": np.asarray(a.waypoints).tolist(),
        }
        if plan.get("rejected"):
            rec["rejected"] = plan["rejected"]
        if self.manip_left <= 0 or self.unregistered is not None:
            why = "the manipulation budget is spent" if self.manip_left <= 0 else "the object's pose is unknown"
            self._add_step({**rec, "success": False, "detail": f"refused: {why}"})
            return
        self.manip_left -= 1
        self.log(f"  {a.kind}: {a.reason}")
        grasping = a.kind == "reorient"
        if grasping:
            rec.update(phases=list(a.phases), turn_deg=a.turn_deg, grasp=a.grasp)
            res = self._journaled("manipulation", lambda: self.world.execute_reorientation(a.waypoints, a.phases))
        else:
            res = self._journaled("manipulation", lambda: self.world.execute_trajectory(a.waypoints))
        self.cost = self.cost + res.cost
        rec.update(
            success=res.success,
            failure=res.failure.value if res.failure else None,
            detail=res.detail,
            waypoints_done=res.waypoints_done,
            settled=res.settled,
            settle_s=res.settle_s,
            cost=res.cost.as_dict(),
            **self.eval.true_motion(res),
        )
        summary = {
            "kind": a.kind,
            "at_view": len(self.views),
            "executed": res.waypoints_done > 0,
            "cost": res.cost.as_dict(),
        }
        if grasping:
            summary.update(turn_deg=a.turn_deg, grip=res.grip or None)
            rec.update(
                grip=res.grip,
                events=res.events,
                true_max_penetration_m=res.max_penetration_m,
                true_up_error_deg=self.eval.up_error_deg(res, a.expected_up),
            )
        if res.waypoints_done == 0:
            summary["outcome"] = rp.not_executed(a.kind, res.failure)
            self.manipulations.append(summary)
            self._add_step({**rec, "outcome": summary["outcome"]})
            self.log(f"  {a.kind} not executed: {res.detail}")
            return
        planned = a
        if grasping and res.grip != "held":  # the object is not where the plan put it: look for it without a prior
            self.log(f"  {a.kind}: {res.detail}")
            a = replace(a, expected_up=None, expected_rotation=None, expected_center=None)
        # re-perceive: find the object, view it, register the views to the model
        T_prev = self.T_wo
        budget = min(cfg.reperception_views, self.views_left)
        before = self.estimate.transformed(T_prev, support_z=self.world.table_z)
        seen = self.chain.reperceive(a, before, budget) if budget > 0 else None
        found = seen.found if seen else []
        if not found:
            summary["outcome"] = "lost" if budget > 0 else "not_perceived"
            self.stop_reason = (
                "the object was not found after the manipulation (it fell off the table or out of reach)"
                if budget > 0
                else "no view left to re-perceive the object"
            )
            self.manipulations.append(summary)
            self._add_step({**rec, "outcome": summary["outcome"]})
            return
        if self.chain.accept is not None:
            self._ensure_trainer()  # the check renders the model as it is now
        reg, verdict = self.chain.register(a, found, self.views, self.model.render)
        extra = min(EXTRA_VIEWS, self.views_left - len(found), len(seen.spare))
        if verdict is not None and not verdict.accepted and extra > 0:
            self.log(f"  registration not trusted ({verdict.reason}); {extra} more view(s) of the object")
            self.chain.more_views(seen, extra)
            reg, verdict = self.chain.register(a, found, self.views, self.model.render, again=True)
        u = Unregistered(a, planned, res.grip if grasping else None, T_prev, rec, summary, found)
        self.manipulations.append(summary)
        truth = self._truth(reg)
        if verdict is not None and not verdict.accepted:
            self._refuse(u, reg, verdict, truth)
            return
        self._registered(u, reg, verdict, truth)

    def _truth(self, reg: RegistrationResult) -> list[dict]:
        """Each alternative's true error (ground truth: logged, never used)."""
        return [
            dict(zip(("error_mm", "error_deg"), self.eval.registration_error(inverse(f.T)))) for f in reg.alternatives
        ]

    def _record_registration(
        self,
        u: Unregistered,
        reg: RegistrationResult,
        verdict: Verdict | None,
        truth: list[dict],
        head: dict,
        **extra,
    ) -> None:
        """The registration's numbers into ``u``'s summary (beside the outcome the caller
        set), and its step: ``head``, the summary, the registration, its verdict, each
        alternative's true error and ``extra``."""
        u.summary.update(
            registration_fitness=reg.fitness,
            registration_check=verdict.score if verdict else None,
            registration_error_mm=truth[0]["error_mm"],
            registration_error_deg=truth[0]["error_deg"],
            true_tilt_deg=u.rec["true_tilt_deg"],
            true_displacement_m=u.rec["true_displacement_m"],
        )
        self._add_step(
            {
                **head,
                **{k: v for k, v in u.summary.items() if k != "kind"},
                "registration": reg.summary(),
                "registration_verdict": verdict.summary() if verdict else None,
                "alternatives_truth": truth,
                **extra,
            }
        )

    def _registered(
        self, u: Unregistered, reg: RegistrationResult, verdict: Verdict | None, truth: list[dict], late: bool = False
    ) -> None:
        """The registration after ``u``'s manipulation is trusted: the object's new pose is
        known, its outcome is named and every capture since is trained on. ``late``: it
        was refused first, the views since waited for this one. ``truth``: ``_truth(reg)``."""
        self.T_wo = inverse(reg.T)
        if u.grip is not None:
            label, tilt, disp = rp.reorientation_outcome(
                u.grip, u.T_prev, self.T_wo, rp.expected_up(u.planned), self.estimate.center
            )
        else:
            label, tilt, disp = rp.outcome(u.T_prev, self.T_wo, self.estimate.center)
        err_mm, err_deg = truth[0]["error_mm"], truth[0]["error_deg"]  # of the chosen fit
        self.cands.refresh_reach(self.T_wo, self.world.reachable)
        if not self.cands.available.any():
            label = "out_of_reach"
        first = u.summary.pop("refusal_reason", None)
        u.summary.update(outcome=label, tilt_deg=tilt, displacement_m=disp, registration_refused=False)
        if late:
            u.summary.update(first_refusal=first, registered_after_views=len(u.found))
        checked = f", {verdict.reason}" if verdict else ""
        when = f" with the {len(u.found)} views since the {u.action.kind}" if late else ""
        self.log(
            f"  outcome: {label} (tilt {tilt:.0f} deg, moved {disp * 1000:.0f} mm); registration{when} fitness "
            f"{reg.fitness:.2f}{checked}; error {err_mm:.1f} mm / {err_deg:.2f} deg"
        )
        head = {"kind": "registration", "manipulation": u.action.kind, "at_view": len(self.views)} if late else u.rec
        self._record_registration(u, reg, verdict, truth, head)
        for o, kind in zip(u.found, u.kinds):
            rec = {"kind": kind, "select_s": 0.0, "achieved": o.c2w.tolist()}
            if kind == "reperception":  # a waiting view's cost is in its own record already
                rec["cost"] = o.cost.as_dict()
            else:
                rec["registered_late"] = True
            self._integrate([self._commit(o, kind)], rec)
        self._perceive(self.views)
        self._record_estimate("registration", registration=reg.summary(), outcome=label)
        self._journaled("replan", lambda: self.planner.object_moved(self._context()))

    def _refuse(self, u: Unregistered, reg: RegistrationResult, verdict: Verdict, truth: list[dict]) -> None:
        """Keep the model as it was before the manipulation: the new views are not merged (a
        wrong merge would corrupt it). With ``register_later`` and views left, the episode
        goes on: the views wait, untrained, and each tries the registration again with all
        of them (``_wait_for_registration``); otherwise it ends. ``truth``: ``_truth(reg)``."""
        u.summary.update(outcome="unknown", registration_refused=True, refusal_reason=verdict.reason)
        wait = self.cfg.register_later and self.views_left > 0
        what = f"true error of the refused fit {truth[0]['error_mm']:.1f} mm / {truth[0]['error_deg']:.1f} deg"
        if wait:
            self.unregistered = u
            # a guess, to aim the views at the object: nothing is trained with it
            self.T_wo = inverse(reg.T)
            self.cands.refresh_reach(self.T_wo, self.world.reachable)
            self.log(
                f"  registration refused: {verdict.reason}; the model stays as it was before the {u.action.kind}, the "
                f"views go on untrained and each tries again ({what})"
            )
        else:
            self.stop_reason = (
                f"registration refused after the {u.action.kind} ({verdict.reason}): the model is kept as it was "
                f"before it, and the {len(u.found)} views taken since are not merged"
            )
            self.log(
                f"  registration refused: {verdict.reason}; the model stays as it was before the {u.action.kind} "
                f"({what})"
            )
        self._record_registration(u, reg, verdict, truth, u.rec, unmerged_views=len(u.found))

    def _wait_for_registration(self, obs: Observation, rec: dict) -> None:
        """A view while the object's pose is unknown: kept untrained, then the registration
        is tried again with every capture since the manipulation; trusted, they are all
        trained on (``_registered``)."""
        u = self.unregistered
        u.found.append(obs)
        u.kinds.append("view")
        reg, verdict = self.chain.register(u.action, u.found, self.views, self.model.render, again=True)
        truth = self._truth(reg)
        rec.update(
            achieved=obs.c2w.tolist(),
            unregistered=True,
            registration_again={"accepted": verdict.accepted, "reason": verdict.reason, **truth[0]},
        )
        self._add_step(rec)
        if verdict.accepted:
            self.unregistered = None
            self._registered(u, reg, verdict, truth, late=True)
        else:
            self.log(f"  registration with {len(u.found)} views still not trusted: {verdict.reason}")

    def _pose_error_summary(self) -> dict:
        """Mean true camera errors over the planner's views (ground truth, mm / deg): where
        the camera was against where it was sent, and the pose trained with against the truth."""
        v = [s for s in self.steps if s.get("kind") == "view" and "camera_error_mm" in s]
        mean = lambda k: float(np.mean([s[k] for s in v])) if v else None
        return {
            k + "_mean": mean(k)
            for k in ("camera_error_mm", "camera_error_deg", "train_pose_error_mm", "train_pose_error_deg")
        }

    # ---------------------------------------------------------------- evaluation
    def finish(self) -> dict:
        cfg = self.cfg
        trainer = self._ensure_trainer()
        m, renders, mesh = self.eval.final(self._render_for_evaluation, self.K, self.log)
        curve = [s for s in self.steps if "psnr" in s]
        reg = [mv for mv in self.manipulations if "registration_error_mm" in mv]
        select_s = [s["select_s"] for s in self.steps if s.get("kind") in ("view", "manipulation")]
        metrics = {
            "object": cfg.object,
            "planner": cfg.planner,
            "seed": cfg.seed,
            "profile": cfg.profile,
            **m,
            "acr": average_contribution_rate([s["psnr"] for s in curve]),
            "acr_measure": "psnr on the curve test views",
            "n_views": len(self.views),
            "n_gaussians": len(trainer.gaussians),
            "failed_views": self.failed_views,
            "rejected_picks": self.rejected_picks,
            "stop_reason": self.stop_reason,
            "manipulations": self.manipulations,
            "registration_error_mm": max((mv["registration_error_mm"] for mv in reg), default=None),
            "registration_error_deg": max((mv["registration_error_deg"] for mv in reg), default=None),
            "motion_cost": self.cost.as_dict(),
            "robot_time_s": self.cost.time_s,
            "tcp_path_m": self.cost.tool_m,
            "wall_s": time.perf_counter() - self.t_start,
            "code": code_version(),
            **({"code_started": self.code_started} if self.code_started else {}),
            "select_s_mean": float(np.mean(select_s or [0.0])),
            "select_s_median": float(np.median(select_s or [0.0])),
            "views_unspent": self.views_left,
            "unmerged_views": len(self.unregistered.found) if self.unregistered else 0,
            "corrective_moves": sum(s.get("corrective_moves", 0) for s in self.steps),
            **self._pose_error_summary(),
            "curve": [{"n_views": s["n_views"], "psnr": s["psnr"], "ssim": s.get("ssim")} for s in curve],
            **quality_at(curve, cfg.views),
            **self.planner.summary(),
            "renders_png": "top row: the model, bottom row: ground truth; left: test views above the object's centre, "
            "right: below",
        }
        save_ply(trainer.gaussians, self.out / "gaussians.ply")
        if len(mesh.faces):
            mesh.export(self.out / "mesh.ply")
        atomic_write(self.out / "metrics.json", json.dumps(metrics, indent=1).encode())
        self.eval.plots(renders, metrics, self.out)
        return metrics

    def _record_code(self) -> dict | None:
        """Write ``code.json`` for a new run; for a resumed one started by other code, say
        so and return that code's record (the episode then mixes both)."""
        path = self.out / "code.json"
        if not path.exists():
            atomic_write(path, json.dumps(code_version(), indent=1).encode())
            return None
        started = json.loads(path.read_text())
        if same_code(started):
            return None
        self.log(
            f"warning: {self.out} was started by other code (source {started.get('source')}, this is "
            f"{code_version()['source']}); it resumes, and its metrics.json records both (code_started)"
        )
        return started


def run_episode(cfg: EpisodeConfig, out: str | Path, progress: bool = True, log=write_line) -> dict:
    ep = Episode(cfg, out, progress=progress, log=log)
    try:
        return ep.run()
    finally:
        ep.world.close()
