"""One active-reconstruction episode (DESIGN §6) and its run directory.

Protocol, identical for every planner: the same candidate poses, the same 4 initial views
and initial point cloud (back-projected masked depth, subsampled), the same training
schedule per added view, the same seeds; the planner picks views until the budget is
spent. After each captured view: Gaussians are seeded from its depth where the model has
none, training continues for ``iters_per_view``, a checkpoint is written, and the quality
on a fixed subset of the test views is recorded (the curve).

Run directory::

    config.json              what was run
    capture/                 the captured dataset (transforms.json, images, depth, masks)
    capture/object.json      ground-truth mesh path and pose
    checkpoints/capture_NNN.pkl   world + planner state right after capture NNN
    checkpoints/model_NNN.pt      trainer state after training on captures 0..NNN
    steps.jsonl              one record per step (requested/achieved pose, timings, quality)
    gaussians.ply  mesh.ply  metrics.json  curve.png  renders.png   (at the end)

A killed run resumes from its directory: captured frames are reused, never re-captured,
and the continuation is bit-identical to an uninterrupted run with the same seed.
"""

from __future__ import annotations

import json
import os
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from .dataset import DatasetWriter, as_stored, load_frames
from .eval.geometry import point_metrics, sample_surface, tsdf_fusion, tsdf_mesh
from .eval.images import LPIPS, average_contribution_rate, psnr, ssim
from .planners import PlanContext, ViewAction, make_planner
from .splat.gaussians import Gaussians, from_points
from .splat.ply import save_ply
from .splat.trainer import TrainConfig, Trainer, View
from .world import CameraConfig, SimWorld, WorldConfig
from .world.camera import backproject
from .world.viewpoints import farthest_point_order, sphere_poses


@dataclass(frozen=True)
class Profile:
    """Everything that sets an episode's cost. ``smoke`` is for tests (<= 60 s here);
    ``default`` is the benchmark protocol (a 20-view episode <= 10 min here)."""

    name: str
    resolution: int
    init_iters: int
    iters_per_view: int
    n_candidates: int  # before the reachability filter, over two radii
    init_points: int
    grow_points: int  # at most this many Gaussians seeded per new view
    grow_dist: float  # m: depth points farther than this from any Gaussian seed new ones
    n_test_views: int
    curve_views: int  # test views used for the per-step curve
    score_resolution: int  # image side for planner scoring renders
    tsdf_voxel: float  # m
    sh_degree: int = 1
    fisher_samples: int = 2


PROFILES = {
    "smoke": Profile("smoke", resolution=64, init_iters=150, iters_per_view=25, n_candidates=48, init_points=1500, grow_points=300, grow_dist=0.004, n_test_views=24, curve_views=6, score_resolution=32, tsdf_voxel=0.004, sh_degree=0, fisher_samples=1),
    "default": Profile("default", resolution=128, init_iters=600, iters_per_view=150, n_candidates=160, init_points=5000, grow_points=1500, grow_dist=0.003, n_test_views=120, curve_views=12, score_resolution=64, tsdf_voxel=0.002, sh_degree=1, fisher_samples=2),
}


@dataclass
class EpisodeConfig:
    object: str = "tall_box"
    planner: str = "uniform"
    views: int = 20  # total budget, including the 4 initial views
    seed: int = 0
    profile: str = "smoke"
    pose_error: str = "realistic"
    n_initial: int = 4
    test_radius: float = 0.25  # m
    candidate_radii: tuple[float, float] = (0.25, 0.35)  # m
    fscore_tau: float = 0.005  # m

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; choose {', '.join(PROFILES)}")
        if self.views <= self.n_initial:
            raise ValueError(f"--views must exceed the {self.n_initial} initial views, got {self.views}")


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _uniform_sphere(n: int, radius: float, center: np.ndarray, seed: int) -> np.ndarray:
    from .world.camera import look_at

    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.stack([look_at(center + radius * v, center) for v in d])


def _view(rgb, depth, mask, c2w, K, robot_mask=None) -> View:
    """A training view from stored frame data; robot pixels (not the object) are ignored."""
    return View(
        rgb=torch.as_tensor(rgb, dtype=torch.float32),
        c2w=torch.as_tensor(c2w, dtype=torch.float64),
        K=torch.as_tensor(K, dtype=torch.float32),
        depth=torch.as_tensor(depth, dtype=torch.float32),
        mask=torch.as_tensor(mask),
        ignore=None if robot_mask is None else torch.as_tensor(np.asarray(robot_mask, dtype=bool) & ~np.asarray(mask)),
    )


def _frame_view(frame, cap: dict, K) -> View:
    return _view(frame.rgb, frame.depth, frame.mask, frame.c2w, K, cap["record"].get("_robot_mask"))


class Episode:
    """Set up (or resume) an episode in ``out``; ``run()`` completes it."""

    def __init__(self, cfg: EpisodeConfig, out: str | Path, progress: bool = True, log=print) -> None:
        self.cfg = cfg
        self.p = PROFILES[cfg.profile]
        self.out = Path(out)
        self.progress = progress
        self.log = log
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "checkpoints").mkdir(exist_ok=True)
        cfg_path = self.out / "config.json"
        if cfg_path.exists():
            old = json.loads(cfg_path.read_text())
            if old != json.loads(json.dumps(asdict(cfg))):
                raise ValueError(f"{cfg_path}: this directory holds a different run ({old}); choose another --out or delete it")
        else:
            cfg_path.write_text(json.dumps(asdict(cfg), indent=1))
        res = self.p.resolution
        self.world = SimWorld(WorldConfig(camera=CameraConfig(res, res), pose_error=cfg.pose_error))
        self.world.reset(cfg.object, seed=cfg.seed)
        self.K = self.world.cfg.camera.K
        obj_ext = self.world.obj.extents
        self.center = self.world.object_pose()[:3, 3] + np.array([0, 0, obj_ext[2] / 2])
        self.radius = float(np.linalg.norm(obj_ext) / 2) * 1.1
        # candidates and test poses depend on the object and seed only: the same for all planners
        cands = np.concatenate([sphere_poses(self.center, r, self.p.n_candidates // 2, seed=cfg.seed + i) for i, r in enumerate(cfg.candidate_radii)])
        self.candidates = cands[self.world.reachable(cands)]
        if len(self.candidates) < cfg.views:
            raise RuntimeError(f"only {len(self.candidates)} reachable candidate views for a budget of {cfg.views}")
        self.test_poses = _uniform_sphere(self.p.n_test_views, cfg.test_radius, self.center, seed=1000 + cfg.seed)
        self.curve_idx = np.linspace(0, len(self.test_poses) - 1, self.p.curve_views).round().astype(int)
        self.gt_test = self.world.render_object_only(self.test_poses)
        self.planner = make_planner(cfg.planner, **({"seed": cfg.seed} if cfg.planner == "fisherrf" else {}))
        self.rng = np.random.default_rng(cfg.seed)
        self.available = np.ones(len(self.candidates), bool)
        self.writer = DatasetWriter(self.out / "capture", self.K, res, res, meta={"object": self.world.obj.name, "planner": cfg.planner})
        (self.out / "capture" / "object.json").write_text(json.dumps(self.world.object_record(self.out / "capture"), indent=1))
        self.trainer: Trainer | None = None
        self.steps: list[dict] = []
        self.t_start = time.perf_counter()

    # ---------------------------------------------------------------- persistence
    def _save_capture_state(self, i: int, record: dict) -> None:
        state = {"world": self.world.get_state(), "planner": self.planner.state_dict(), "rng": self.rng.bit_generator.state, "available": self.available.copy(), "record": record}
        _atomic_write(self.out / "checkpoints" / f"capture_{i:03d}.pkl", pickle.dumps(state))

    def _save_model(self, i: int) -> None:
        path = self.out / "checkpoints" / f"model_{i:03d}.pt"
        tmp = path.with_suffix(".pt.tmp")
        torch.save({"trainer": self.trainer.state_dict(), "steps": self.steps}, tmp)
        os.replace(tmp, path)

    def _resume(self) -> int:
        """Restore from the directory; returns the number of views already trained on."""
        n_frames = len(self.writer)
        if n_frames == 0:
            return 0
        models = sorted((self.out / "checkpoints").glob("model_*.pt"))
        frames, _ = load_frames(self.out / "capture")
        last_model = int(models[-1].stem.split("_")[1]) if models else -1
        self.log(f"resuming: {n_frames} captured views, model trained on {last_model + 1}")
        caps = [pickle.loads((self.out / "checkpoints" / f"capture_{i:03d}.pkl").read_bytes()) for i in range(n_frames)]
        st = caps[-1]
        self.world.set_state(st["world"])
        self.planner.load_state_dict(st["planner"])
        self.rng.bit_generator.state = st["rng"]
        self.available = st["available"]
        views = [_frame_view(fr, cap, self.K) for fr, cap in zip(frames, caps)]
        self._on_disk = (views, caps)
        if last_model < self.cfg.n_initial - 1:  # died during the initial views
            return -n_frames
        ck = torch.load(models[-1], weights_only=False)
        self.steps = ck["steps"]
        self.trainer = self._new_trainer(views[: self.cfg.n_initial])
        self.trainer.load_state_dict(ck["trainer"])
        self.trainer.views = views[: last_model + 1]
        self._pending = views[last_model + 1 :]
        self._pending_records = [c["record"] for c in caps[last_model + 1 :]]
        return last_model + 1

    # ---------------------------------------------------------------- pieces
    def _colored_points(self, v: View) -> tuple[np.ndarray, np.ndarray]:
        """World points [M,3] and colours [M,3] of a view's object pixels with depth."""
        depth, mask = v.depth.numpy(), v.mask.numpy()
        return backproject(depth, self.K, v.c2w.numpy(), mask), v.rgb.numpy()[mask & (depth > 0)]

    def _new_trainer(self, views: list[View]) -> Trainer:
        pc = [self._colored_points(v) for v in views]
        pts, cols = np.concatenate([p for p, _ in pc]), np.concatenate([c for _, c in pc])
        sel = np.random.default_rng(self.cfg.seed).permutation(len(pts))[: self.p.init_points]
        g = from_points(pts[sel], cols[sel], sh_degree=self.p.sh_degree, opacity=0.3)
        tr = Trainer(g, TrainConfig(seed=self.cfg.seed, sh_degree_interval=200), scene_scale=self.radius)
        return tr

    def _grow(self, v: View) -> int:
        """Seed Gaussians from the view's depth where the model has none within grow_dist."""
        p, cols = self._colored_points(v)
        if len(p) == 0:
            return 0
        d, _ = cKDTree(self.trainer.gaussians.means.detach().numpy()).query(p)
        far = np.flatnonzero(d > self.p.grow_dist)
        if len(far) == 0:
            return 0
        far = np.random.default_rng(self.cfg.seed + len(self.trainer.views)).permutation(far)[: self.p.grow_points]
        new = from_points(p[far], cols[far], sh_degree=self.p.sh_degree, opacity=0.3)
        self.trainer.add_gaussians(new)
        return len(far)

    def _render_model(self, c2w: np.ndarray):
        res = self.p.resolution
        with torch.no_grad():
            out = self.trainer.render(torch.as_tensor(c2w), torch.as_tensor(self.K, dtype=torch.float32), res, res, depth=True)
        return out.colors[0].numpy(), out.depths[0, ..., 0].numpy(), out.alphas[0, ..., 0].numpy()

    def _curve_quality(self) -> dict:
        ps = [psnr(self._render_model(self.test_poses[i])[0], self.gt_test[i][0]) for i in self.curve_idx]
        return {"psnr": float(np.mean(ps))}

    def _context(self, step: int) -> PlanContext:
        s = self.p.score_resolution
        K = self.K * (s / self.p.resolution)
        K[2, 2] = 1.0
        return PlanContext(self.candidates, self.available, self.trainer, K, s, s, self.center, self.radius, self.cfg.views - len(self.trainer.views), self.rng, step)

    def _capture(self, c2w: np.ndarray, planned: dict) -> tuple[View | None, dict]:
        obs = self.world.move_camera(c2w)
        rec = {
            "requested": np.asarray(c2w).tolist(), "success": obs.success,
            "failure": obs.failure.value if obs.failure else None, "detail": obs.detail, **planned,
        }
        if not obs.success:
            return None, rec
        rec["achieved"] = obs.c2w.tolist()
        rec["object_moved_m"] = obs.object_moved
        if obs.object_moved:
            self.log(f"  warning: {obs.detail}")
        rec["pose_error_m"], rec["pose_error_rad"] = obs.pose_error
        i = self.writer.add(obs.rgb, obs.depth, obs.mask, obs.c2w, obs.c2w_commanded, extra={"joints": obs.joints.tolist(), "candidate": planned.get("candidate")})
        rec["_robot_mask"] = obs.robot_mask
        self._save_capture_state(i, rec)
        rgb, depth = as_stored(obs.rgb, obs.depth)
        return _view(rgb, depth, obs.mask, obs.c2w, self.K, obs.robot_mask), rec

    def _train_step(self, v: View | None, rec: dict, t_select: float) -> None:
        grown = 0
        t0 = time.perf_counter()
        if v is not None:
            grown = self._grow(v)
            self.trainer.add_views([v])
            self.trainer.train(self.p.iters_per_view)
        t_train = time.perf_counter() - t0
        q = self._curve_quality()
        rec = {k: val for k, val in rec.items() if not k.startswith("_")}
        rec.update(n_views=len(self.trainer.views), select_s=t_select, train_s=t_train, grown=grown, n_gaussians=len(self.trainer.gaussians), **q)
        self.steps.append(rec)
        if v is not None:
            self._save_model(len(self.trainer.views) - 1)
        with open(self.out / "steps.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")

    # ---------------------------------------------------------------- the loop
    def run(self) -> dict:
        from tqdm import tqdm

        cfg = self.cfg
        self._pending, self._pending_records = [], []
        self._on_disk: tuple[list[View], list[dict]] = ([], [])
        done = self._resume()
        if done <= 0:  # fresh start (or died during the initial captures: reuse those frames)
            init_idx = farthest_point_order(self.candidates[:, :3, 3], cfg.n_initial + 8, start=int(np.random.default_rng(cfg.seed).integers(len(self.candidates))))
            views, caps = list(self._on_disk[0]), self._on_disk[1]
            for i in init_idx:
                if len(views) >= cfg.n_initial:
                    break
                if not self.available[i] or any(c["record"].get("candidate") == int(i) for c in caps):
                    continue
                self.available[i] = False
                v, rec = self._capture(self.candidates[i], {"candidate": int(i), "initial": True})
                if v is not None:
                    views.append(v)
            if len(views) < cfg.n_initial:
                raise RuntimeError("could not capture the initial views")
            self.trainer = self._new_trainer(views)
            self.trainer.add_views(views)
            t0 = time.perf_counter()
            self.trainer.train(self.p.init_iters, progress=self.progress)
            q = self._curve_quality()
            self.steps = [{"n_views": cfg.n_initial, "initial": True, "train_s": time.perf_counter() - t0, "select_s": 0.0, "n_gaussians": len(self.trainer.gaussians), **q}]
            self._save_model(cfg.n_initial - 1)
            with open(self.out / "steps.jsonl", "w") as f:
                f.write(json.dumps(self.steps[0]) + "\n")
            self.planner.reset(self._context(0))
        else:
            if len(self.steps) == 1 and not self._pending:  # died before the first planned view
                self.planner.reset(self._context(0))
            for v, rec in zip(self._pending, self._pending_records):
                self._train_step(v, rec, rec.get("select_s", 0.0))
        bar = tqdm(total=cfg.views, initial=len(self.trainer.views), desc=f"{cfg.planner} on {cfg.object}", unit="view", disable=not self.progress)
        attempts = 0
        while len(self.trainer.views) < cfg.views and self.available.any() and attempts < 4 * cfg.views:
            attempts += 1
            step = len(self.steps)
            t0 = time.perf_counter()
            actions = self.planner.select(self._context(step), k=1)
            t_select = time.perf_counter() - t0
            if not actions:
                break
            a = actions[0]
            if not isinstance(a, ViewAction):
                raise NotImplementedError("manipulation actions arrive with the AIR agent")
            if a.candidate is not None:
                self.available[a.candidate] = False
            v, rec = self._capture(a.c2w, {"candidate": a.candidate, "score": a.score, "select_s": t_select})
            if v is None:
                self.log(f"  view failed ({rec['failure']}: {rec['detail']}); the planner picks again")
                with open(self.out / "steps.jsonl", "a") as f:
                    f.write(json.dumps({k: val for k, val in rec.items() if not k.startswith("_")}) + "\n")
                continue
            self._train_step(v, rec, t_select)
            bar.update(1)
            bar.set_postfix(psnr=f"{self.steps[-1]['psnr']:.2f}")
        bar.close()
        return self.finish()

    # ---------------------------------------------------------------- evaluation
    def finish(self) -> dict:
        cfg = self.cfg
        lp = LPIPS()
        renders = [self._render_model(c) for c in self.test_poses]
        ps = [psnr(r[0], g[0]) for r, g in zip(renders, self.gt_test)]
        ss = [ssim(r[0], g[0]) for r, g in zip(renders, self.gt_test)]
        lpips_vals = [lp(r[0], g[0]) for r, g in zip(renders, self.gt_test)] if lp.available else None
        if not lp.available:
            self.log(f"LPIPS: n/a ({lp.reason})")
        depths = [np.where(r[2] > 0.5, r[1], 0.0) for r in renders]
        half = self.radius * 1.2
        tsdf, w, origin = tsdf_fusion(depths, list(self.test_poses), self.K, self.center, half, self.p.tsdf_voxel)
        mesh = tsdf_mesh(tsdf, w, origin, self.p.tsdf_voxel)
        gt_mesh = self.world.object_mesh_world()
        geo = point_metrics(sample_surface(mesh, 50_000, seed=1), sample_surface(gt_mesh, 50_000, seed=2), tau=cfg.fscore_tau)
        curve = [s["psnr"] for s in self.steps if "psnr" in s]
        metrics = {
            "object": cfg.object, "planner": cfg.planner, "seed": cfg.seed, "profile": cfg.profile,
            "psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "lpips": float(np.mean(lpips_vals)) if lpips_vals else None,
            "accuracy": geo.accuracy, "completeness": geo.completeness, "chamfer": geo.chamfer, "fscore": geo.fscore, "fscore_tau": geo.tau,
            "acr": average_contribution_rate(curve), "acr_measure": "psnr on the curve test views",
            "n_views": len(self.trainer.views), "n_gaussians": len(self.trainer.gaussians),
            "wall_s": time.perf_counter() - self.t_start,
            "select_s_mean": float(np.mean([s["select_s"] for s in self.steps[1:]])) if len(self.steps) > 1 else 0.0,
            "curve": [{"n_views": s["n_views"], "psnr": s["psnr"]} for s in self.steps if "psnr" in s],
        }
        save_ply(self.trainer.gaussians, self.out / "gaussians.ply")
        if len(mesh.faces):
            mesh.export(self.out / "mesh.ply")
        _atomic_write(self.out / "metrics.json", json.dumps(metrics, indent=1).encode())
        self._plots(renders, metrics)
        return metrics

    def _plots(self, renders, metrics) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        c = metrics["curve"]
        fig, ax = plt.subplots(figsize=(4, 3), dpi=100)
        ax.plot([e["n_views"] for e in c], [e["psnr"] for e in c], marker="o")
        ax.set_xlabel("views")
        ax.set_ylabel("PSNR (dB), curve test views")
        ax.set_title(f"{metrics['planner']} on {metrics['object']}")
        fig.tight_layout()
        fig.savefig(self.out / "curve.png")
        plt.close(fig)
        k = min(6, len(renders))
        idx = np.linspace(0, len(renders) - 1, k).round().astype(int)
        top = np.concatenate([renders[i][0] for i in idx], 1)
        bottom = np.concatenate([self.gt_test[i][0] for i in idx], 1)
        from PIL import Image

        Image.fromarray((np.clip(np.concatenate([top, bottom], 0), 0, 1) * 255).astype(np.uint8)).save(self.out / "renders.png")


def run_episode(cfg: EpisodeConfig, out: str | Path, progress: bool = True) -> dict:
    ep = Episode(cfg, out, progress=progress)
    try:
        return ep.run()
    finally:
        ep.world.close()

