"""The model side of an episode: the training views, the trainer and its checkpoints.

One integration unit is the initial views, then each added view; the trainer's state is
checkpointed after every unit (``checkpoints/model_NNN.pt``), so a resumed episode that
replays units loads the last checkpoint instead of training again. Object frame
throughout.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..fileio import atomic_write
from ..perception import RGBD, observed_points
from ..splat.gaussians import Gaussians, from_points
from ..splat.trainer import TrainConfig, Trainer, View
from .config import Profile


class Reconstruction:
    """views: every training view so far; trainer: the model (None before the first unit,
    or stale after replayed units until ``current`` loads the last checkpoint)."""

    def __init__(
        self, profile: Profile, seed: int, K: np.ndarray, folder: Path, n_initial: int, shading_degree: int = 0
    ) -> None:
        self.p, self.seed, self.K, self.folder, self.n_initial = profile, seed, K, Path(folder), n_initial
        self.shading_degree = shading_degree  # world shading (splat/shading.py), 0: off
        self.folder.mkdir(parents=True, exist_ok=True)
        self.views: list[View] = []
        self.trainer: Trainer | None = None
        self.units = 0  # integration units done (= checkpoints)
        self._stale = False

    def checkpoint(self, unit: int) -> Path:
        return self.folder / f"model_{unit:03d}.pt"

    def _new_trainer(self, views: list[View], radius: float) -> Trainer:
        """Gaussians seeded from the back-projected depth of ``views`` (a seeded subset);
        ``radius``: the object's bounding radius, the trainer's scene scale."""
        pts, cols = observed_points([RGBD.of(v) for v in views])
        sel = np.random.default_rng(self.seed).permutation(len(pts))[: self.p.init_points]
        g = from_points(pts[sel], cols[sel], sh_degree=self.p.sh_degree, opacity=0.3)
        return Trainer(
            g,
            TrainConfig(seed=self.seed, sh_degree_interval=200, shading_degree=self.shading_degree),
            scene_scale=radius,
        )

    def current(self, radius: float) -> Trainer:
        """The trainer as of the last unit (loaded from its checkpoint after replayed units)."""
        if self.trainer is None or self._stale:
            tr = self._new_trainer(self.views[: self.n_initial], radius)
            tr.load_state_dict(torch.load(self.checkpoint(self.units - 1), weights_only=False))
            tr.views = list(self.views)
            self.trainer, self._stale = tr, False
        return self.trainer

    def _grow(self, v: View) -> int:
        """Seed Gaussians from the view's depth where the model has none within grow_dist."""
        p, cols = observed_points([RGBD.of(v)])
        if len(p) == 0:
            return 0
        d, _ = cKDTree(self.trainer.gaussians.means.detach().numpy()).query(p)
        far = np.flatnonzero(d > self.p.grow_dist)
        if len(far) == 0:
            return 0
        far = np.random.default_rng(self.seed + len(self.trainer.views)).permutation(far)[: self.p.grow_points]
        self.trainer.add_gaussians(from_points(p[far], cols[far], sh_degree=self.p.sh_degree, opacity=0.3))
        return len(far)

    def train(self, new: list[View], radius: float, progress: bool = False) -> dict:
        """Train one unit on ``new`` and checkpoint it; returns train_s, grown, n_gaussians."""
        if self.units:
            self.current(radius)
        t0 = time.perf_counter()
        grown = 0
        if self.units == 0:
            self.trainer = self._new_trainer(new, radius)
            self.trainer.add_views(new)
            self.trainer.train(self.p.init_iters, progress=progress)
        else:
            for v in new:
                grown += self._grow(v)
            self.trainer.add_views(new)
            self.trainer.train(self.p.iters_per_view * len(new))
        self.views.extend(new)
        train_s = time.perf_counter() - t0
        atomic_write(self.checkpoint(self.units), lambda f: torch.save(self.trainer.state_dict(), f))
        self.units += 1
        return {"train_s": train_s, "grown": grown, "n_gaussians": len(self.trainer.gaussians)}

    def replayed(self, new: list[View]) -> None:
        """A unit trained before a kill: its views count, its checkpoint is on disk."""
        self.views.extend(new)
        self.units += 1
        self._stale = True

    def render(
        self,
        c2w: np.ndarray,
        R_world: np.ndarray | None = None,
        background: tuple[float, float, float] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb [H,W,3], depth [H,W], alpha [H,W]) of the current model at the capture
        resolution, shaded for the object at rotation ``R_world`` (``render_model``); rgb
        over ``background`` (None: the training background)."""
        return render_model(self.trainer, c2w, self.K, self.p.resolution, background, R_world)


def render_model(
    trainer: Trainer,
    c2w: np.ndarray,
    K: np.ndarray,
    res: int,
    background: tuple[float, float, float] | None = None,
    R_world: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb [res,res,3], depth [res,res] m, alpha [res,res]) of ``trainer``'s model from the
    camera-to-object pose ``c2w`` [4,4] (OpenCV axes) with intrinsics ``K`` [3,3]; rgb over
    ``background`` (None: the training background). ``R_world`` [3,3]: the object-to-world
    rotation to shade the model for, when it has world shading (None: the first pose, as
    the evaluation renders it)."""
    R = None if R_world is None else torch.as_tensor(np.asarray(R_world, np.float64))
    with torch.no_grad():
        out = trainer.render(
            torch.as_tensor(c2w), torch.as_tensor(K, dtype=torch.float32), res, res, depth=True, R_world=R
        )
    rgb, alpha = out.colors[0].numpy(), out.alphas[0].numpy()
    if background is not None:
        rgb = rgb + (1.0 - alpha) * (
            np.asarray(background, np.float32) - np.asarray(trainer.cfg.background, np.float32)
        )
    return rgb, out.depths[0, ..., 0].numpy(), alpha[..., 0]


def load_checkpoint(path: Path) -> Trainer:
    """The trainer saved in a checkpoint (``Trainer.state_dict``), without its views: enough
    to render the model as it was."""
    state = torch.load(path, weights_only=False)
    tr = Trainer(Gaussians(**state["params"]), TrainConfig(**state["config"]), scene_scale=state["scene_scale"])
    tr.load_state_dict(state)
    return tr
