"""Training Gaussians on posed RGB-D views: Adam, 3DGS losses, PGSR terms, density control.

Training is resumable and incremental: ``add_views`` appends captures to a trained model
and ``train`` continues from where it stopped (the active loop adds views one by one).
``state_dict`` / ``load_state_dict`` capture everything, random state included, so a
resumed run continues bit for bit.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from ..geometry import check_rigid
from .adam import Adam
from .gaussians import PARAM_NAMES, Gaussians
from .losses import depth_normal_loss, flatten_loss, ssim, view_l1
from .rasterize import Backend, rasterization
from .shading import basis_size, gaussian_normals, shade_sh, shading_factor


@dataclass
class View:
    """One posed capture, the trainer's unit of data.

    rgb [H,W,3] float32 in [0,1]; c2w [4,4] camera-to-world (OpenCV); K [3,3];
    depth [H,W] metric planar z (0 = no data) or None; mask [H,W] bool (object pixels) or None;
    ignore [H,W] bool: pixels left out of every loss (e.g. the robot's own gripper in view).
    R_world [3,3]: the object-to-world rotation of the pose the object was in for this view
    (the model's frame is the object's as first seen), for world shading (``shading``);
    None: the first pose (identity).
    """

    rgb: Tensor
    c2w: Tensor
    K: Tensor
    depth: Tensor | None = None
    mask: Tensor | None = None
    ignore: Tensor | None = None
    R_world: Tensor | None = None

    def __post_init__(self) -> None:
        H, W = self.rgb.shape[:2]
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise ValueError(f"View.rgb must be [H,W,3], got {tuple(self.rgb.shape)}")
        if tuple(self.c2w.shape) != (4, 4) or tuple(self.K.shape) != (3, 3):
            raise ValueError(
                f"View.c2w must be [4,4] and K [3,3], got {tuple(self.c2w.shape)} and {tuple(self.K.shape)}"
            )
        for name in ("depth", "mask", "ignore"):
            t = getattr(self, name)
            if t is not None and tuple(t.shape) != (H, W):
                raise ValueError(f"View.{name} must be [H,W]=[{H},{W}] like rgb, got {tuple(t.shape)}")
        if not torch.isfinite(self.c2w).all():
            raise ValueError("View.c2w contains NaN or inf")
        err = check_rigid(self.c2w.detach().cpu().numpy(), "View.c2w")
        if err:
            raise ValueError(f"{err}: a view's pose is a rigid camera-to-world transform (OpenCV)")


@dataclass
class TrainConfig:
    """Hyper-parameters; defaults follow 3DGS, scaled for object-sized scenes.

    Learning rates are per step; ``lr_means`` is multiplied by the scene scale (m) and
    decays exponentially to ``lr_means_final`` over ``lr_decay_steps``.
    """

    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_decay_steps: int = 30_000
    lr_quats: float = 1e-3
    lr_scales: float = 5e-3
    lr_opacities: float = 5e-2
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    lambda_dssim: float = 0.2
    mask_weight: float = 0.1  # L1 between rendered alpha and the object mask
    depth_weight: float = 0.5  # L1 on depth (relative to scene scale), object pixels with data
    flatten_weight: float = 0.1  # PGSR: smallest scale, relative to scene scale
    normal_weight: float = 0.0  # PGSR depth-normal consistency (off by default)
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sh_degree_interval: int = 500  # raise the active SH degree every this many steps
    densify_every: int = 0  # 0: off; see docs/splat.md for when to turn it on
    densify_start: int = 100
    densify_stop: int | None = None  # None: keep densifying (capped by max_gaussians)
    densify_grad: float = 2e-4  # NDC-space mean-gradient threshold, as 3DGS
    densify_max_growth: float = 0.05  # at most this fraction of N grows per round
    densify_scale: float = 0.04  # clone below, split above this fraction of scene scale
    prune_opacity: float = 0.005
    prune_scale: float = 0.5  # prune Gaussians larger than this fraction of scene scale
    opacity_reset_every: int = 0  # 0: never (short incremental schedules)
    max_gaussians: int = 50_000
    seed: int = 0
    backend: Backend = "auto"
    # world shading (splat/shading.py): 0 off (plain SH colours), 1 or 2 the degree of the
    # lighting polynomial in the world-frame normal, fitted jointly at lr_shading
    shading_degree: int = 0
    lr_shading: float = 1e-3


@dataclass
class StepStats:
    step: int
    loss: float
    n_gaussians: int


class Trainer:
    """Optimises a ``Gaussians`` model on a growing list of ``View``s."""

    def __init__(
        self, gaussians: Gaussians, config: TrainConfig | None = None, scene_scale: float | None = None
    ) -> None:
        self.cfg = config or TrainConfig()
        self.views: list[View] = []
        self.step = 0
        means = gaussians.means.detach()
        if scene_scale is None:
            scene_scale = float((means - means.mean(0)).norm(dim=-1).max()) if len(gaussians) > 1 else 1.0
        self.scene_scale = max(scene_scale, 1e-3)
        self.gen = torch.Generator().manual_seed(self.cfg.seed)
        self.density_log: list[dict] = []  # one record per densify_and_prune round (not checkpointed)
        self.g = Gaussians(**{k: v.detach().clone().requires_grad_(True) for k, v in gaussians.params().items()})
        self.light = torch.zeros(basis_size(self.cfg.shading_degree), dtype=means.dtype, requires_grad=True)
        # world shading is applied (and its lights fitted) once a view shows the object in
        # another pose than the first: before that the colours hold the shading exactly
        self.turned = False
        self._make_optimizer()
        self._reset_stats()

    # ---------------------------------------------------------------- setup
    def _lrs(self) -> dict[str, float]:
        c = self.cfg
        return {
            "means": c.lr_means * self.scene_scale,
            "quats": c.lr_quats,
            "scales": c.lr_scales,
            "opacities": c.lr_opacities,
            "sh0": c.lr_sh0,
            "shN": c.lr_shN,
        }

    def _make_optimizer(self) -> None:
        lrs = self._lrs()
        self.opt = Adam([{"params": [getattr(self.g, k)], "lr": lrs[k], "name": k} for k in PARAM_NAMES], eps=1e-15)
        # the lights are no Gaussian parameter: their own optimizer, untouched by density control
        self.light_opt = (
            Adam([{"params": [self.light], "lr": self.cfg.lr_shading, "name": "light"}], eps=1e-15)
            if len(self.light)
            else None
        )

    def _reset_stats(self) -> None:
        n = len(self.g)
        self.grad_accum = torch.zeros(n)
        self.grad_count = torch.zeros(n)

    @property
    def gaussians(self) -> Gaussians:
        return self.g

    def add_views(self, views: list[View]) -> None:
        """Append captures; training continues on all views seen so far."""
        self.views.extend(views)
        eye = torch.eye(3, dtype=torch.float64)
        self.turned = self.turned or any(
            v.R_world is not None and not torch.allclose(v.R_world.to(torch.float64), eye, atol=1e-9) for v in views
        )

    # ---------------------------------------------------------------- training
    def _means_lr(self) -> float:
        c = self.cfg
        t = min(self.step / max(c.lr_decay_steps, 1), 1.0)
        return math.exp(
            (1 - t) * math.log(c.lr_means * self.scene_scale) + t * math.log(c.lr_means_final * self.scene_scale)
        )

    def render(
        self,
        c2w: Tensor,
        K: Tensor,
        width: int,
        height: int,
        *,
        depth: bool = True,
        normals: bool = False,
        features: Tensor | None = None,
        sh_degree: int | None = None,
        R_world: Tensor | None = None,
    ):
        """Render the current model from one camera (returns ``RenderOutput``); c2w [4,4]
        is a rigid camera-to-world pose (OpenCV), as ``View`` checks. ``R_world`` [3,3]:
        the object's rotation for world shading (``View.R_world``; None: the first pose)."""
        a = self.g.activated()
        if len(self.light) and self.turned:
            n = gaussian_normals(a["means"], a["quats"], a["scales"], c2w[:3, 3])
            if R_world is not None:
                n = n @ R_world.to(n.dtype).T
            a["colors"] = shade_sh(a["colors"], shading_factor(n, self.light.to(n.dtype), self.cfg.shading_degree))
        dt = a["means"].dtype
        viewmat = torch.linalg.inv(c2w.to(torch.float64)).to(dt)[None]
        deg = self.active_sh_degree if sh_degree is None else sh_degree
        bg = torch.tensor(self.cfg.background, dtype=dt)[None]
        return rasterization(
            a["means"],
            a["quats"],
            a["scales"],
            a["opacities"],
            a["colors"],
            viewmat,
            K.to(dt)[None],
            width,
            height,
            sh_degree=deg,
            backgrounds=bg,
            render_depth=depth,
            render_normals=normals,
            features=features,
            backend=self.cfg.backend,
        )

    @property
    def active_sh_degree(self) -> int:
        c = self.cfg
        return min(self.g.sh_degree, self.step // max(c.sh_degree_interval, 1))

    def train(self, iterations: int, progress: bool = False) -> list[StepStats]:
        """Run ``iterations`` optimisation steps over the views added so far."""
        if not self.views:
            raise RuntimeError("Trainer.train: no views; call add_views first")
        from tqdm import tqdm

        from ..progress import interactive

        c = self.cfg
        stats = []
        # a bar inside the episode's bar only on a terminal: in a log file its redraws would pile up
        bar = tqdm(range(iterations), desc="train", unit="it", disable=not (progress and interactive()), leave=False)
        for _ in bar:
            vi = int(torch.randint(len(self.views), (1,), generator=self.gen))
            v = self.views[vi]
            H, W = v.rgb.shape[:2]
            for group in self.opt.param_groups:
                if group["name"] == "means":
                    group["lr"] = self._means_lr()
            use_depth = c.depth_weight > 0 and v.depth is not None
            use_normals = c.normal_weight > 0
            out = self.render(v.c2w, v.K, W, H, depth=use_depth or use_normals, normals=use_normals, R_world=v.R_world)
            img = out.colors[0]
            alpha = out.alphas[0, ..., 0]
            bg = torch.tensor(c.background, dtype=img.dtype)
            loss, target = view_l1(
                img,
                alpha,
                out.depths[0, ..., 0] if use_depth else None,
                v.rgb,
                v.mask,
                v.depth if use_depth else None,
                v.ignore,
                bg,
                1 - c.lambda_dssim,
                c.mask_weight,
                c.depth_weight / self.scene_scale,
            )
            if c.lambda_dssim > 0:
                loss = loss + c.lambda_dssim * (1 - ssim(img, target))
            if c.flatten_weight > 0:
                loss = loss + c.flatten_weight * flatten_loss(torch.exp(self.g.scales)) / self.scene_scale
            if use_normals:
                loss = loss + c.normal_weight * depth_normal_loss(
                    out.depths[0, ..., 0], out.normals[0], v.K.to(img.dtype), alpha.detach()
                )
            self.opt.zero_grad(set_to_none=True)
            if self.light_opt is not None:
                self.light_opt.zero_grad(set_to_none=True)
            loss.backward()
            self._accumulate_grad_stats(out, W, H)
            self.opt.step()
            if self.light_opt is not None:
                self.light_opt.step()
            self.step += 1
            self._density_control()
            stats.append(StepStats(self.step, float(loss.detach()), len(self.g)))
            if progress:
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", n=len(self.g))
        return stats

    # ---------------------------------------------------------------- density control
    def _density_over(self, s: int) -> bool:
        """Whether density control is off, or over, at step s."""
        c = self.cfg
        return c.densify_every <= 0 or (c.densify_stop is not None and s > c.densify_stop)

    def _accumulate_grad_stats(self, out, W: int, H: int) -> None:
        """The per-Gaussian mean screen-space gradient that density control reads; only
        while a later step can still densify (with ``densify_every`` 0, the default, these
        statistics stay zero and the ops are skipped)."""
        if self._density_over(self.step + 1):  # the step this iteration completes
            return
        m2d = out.meta["means2d"][0]
        if m2d.grad is None:
            return
        g = m2d.grad.detach() * torch.tensor([W / 2.0, H / 2.0], dtype=m2d.dtype)
        vis = (out.meta["radii"][0] > 0).all(-1)
        self.grad_accum += torch.where(vis, g.norm(dim=-1), torch.zeros(())).to(self.grad_accum.dtype)
        self.grad_count += vis.to(self.grad_count.dtype)

    def _density_control(self) -> None:
        c = self.cfg
        s = self.step
        if self._density_over(s) or s < c.densify_start:
            return
        if s % c.densify_every == 0:
            self.densify_and_prune()
        if c.opacity_reset_every > 0 and s % c.opacity_reset_every == 0:
            with torch.no_grad():
                self.g.opacities.clamp_(max=math.log(0.01 / 0.99))

    @torch.no_grad()
    def densify_and_prune(self) -> dict[str, int]:
        """3DGS adaptive density control: clone small / split large high-gradient Gaussians,
        prune transparent and oversized ones, never exceeding ``max_gaussians``. The
        gradients are those gathered since the last round, only while ``densify_every`` > 0
        (``_accumulate_grad_stats``): called with density control off, it only prunes."""
        c = self.cfg
        g = self.g
        n = len(g)
        avg = self.grad_accum / self.grad_count.clamp_min(1)
        scales = torch.exp(g.scales).max(dim=-1).values
        grow = avg >= c.densify_grad
        above = int(grow.sum())
        room = min(max(c.max_gaussians - n, 0), max(int(c.densify_max_growth * n), 1))
        if int(grow.sum()) > room:  # keep the highest-gradient candidates within the caps
            idx = torch.argsort(avg, descending=True, stable=True)[:room]
            grow = torch.zeros_like(grow)
            grow[idx] = True
        small = scales <= c.densify_scale * self.scene_scale
        clone = grow & small
        split = grow & ~small
        # split: two samples from each Gaussian, scales / 1.6 (the original is removed)
        si = split.nonzero().squeeze(-1)
        from .projection import quat_to_rotmat

        rot = quat_to_rotmat(g.quats[si])
        std = torch.exp(g.scales[si])
        samples = (rot @ (torch.randn(2, len(si), 3, generator=self.gen, dtype=std.dtype) * std)[..., None]).squeeze(-1)
        new = {}
        for k in PARAM_NAMES:
            p = getattr(g, k)
            ci = p[clone]
            sp = p[si].repeat(2, *([1] * (p.ndim - 1)))
            if k == "means":
                sp = (p[si][None] + samples).reshape(-1, 3)
            elif k == "scales":
                sp = sp - math.log(1.6)
            new[k] = torch.cat([ci, sp])
        keep = ~split
        op = torch.sigmoid(g.opacities)
        prune = (op < c.prune_opacity) | (scales > c.prune_scale * self.scene_scale) | ~torch.isfinite(g.means).all(-1)
        keep = keep & ~prune
        if int(keep.sum()) + len(new["means"]) == 0:  # never prune to nothing
            keep = ~split
        self._rebuild(keep, new)
        rec = {
            "step": self.step,
            "n_before": n,
            "above_threshold": above,
            "room": room,
            "cloned": int(clone.sum()),
            "split": int(split.sum()),
            "pruned": int((prune & ~split).sum()),
            "n": len(self.g),
        }
        self.density_log.append(rec)
        return rec

    def _rebuild(self, keep: Tensor, new: dict[str, Tensor]) -> None:
        """Replace parameters by ``old[keep] ++ new`` and carry Adam's moments along."""
        for group in self.opt.param_groups:
            k = group["name"]
            old = group["params"][0]
            p = torch.cat([old.detach()[keep], new[k]]).requires_grad_(True)
            st = self.opt.state.pop(old, None)
            if st:
                n_new = new[k].shape[0]
                for key in ("exp_avg", "exp_avg_sq"):
                    st[key] = torch.cat([st[key][keep], torch.zeros(n_new, *st[key].shape[1:], dtype=st[key].dtype)])
                self.opt.state[p] = st
            group["params"][0] = p
            setattr(self.g, k, p)
        self._reset_stats()

    @torch.no_grad()
    def transform(self, T) -> None:
        """Move the model rigidly by the 4x4 transform ``T`` (e.g. to follow an object the
        robot moved), carrying Adam's moments along (``ops.transform_optimizer``). The
        training views are not moved: give them in the new frame."""
        from .ops import rigid_transform, transform_optimizer

        new = rigid_transform(self.g, T)
        new = Gaussians(**{k: v.requires_grad_(True) for k, v in new.params().items()})
        transform_optimizer(self.opt, self.g, new, T, self.g.sh_degree)
        self.g = new

    @torch.no_grad()
    def add_gaussians(self, new: Gaussians) -> None:
        """Append Gaussians (e.g. seeded from a new view's depth); Adam starts them at zero."""
        if new.shN.shape[1] != self.g.shN.shape[1]:
            raise ValueError(f"new Gaussians have SH degree {new.sh_degree}, the model {self.g.sh_degree}")
        keep = torch.ones(len(self.g), dtype=torch.bool)
        accum, count = self.grad_accum, self.grad_count
        self._rebuild(keep, {k: v.to(getattr(self.g, k).dtype) for k, v in new.params().items()})
        self.grad_accum = torch.cat([accum, torch.zeros(len(new))])
        self.grad_count = torch.cat([count, torch.zeros(len(new))])

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Everything needed to resume exactly (views are not included: save them yourself)."""
        return {
            "params": {k: v.detach().clone() for k, v in self.g.params().items()},
            # deep copy: torch returns the live per-parameter state dicts, which density
            # control later mutates
            "optimizer": copy.deepcopy(self.opt.state_dict()),
            "step": self.step,
            "scene_scale": self.scene_scale,
            "generator": self.gen.get_state(),
            "grad_accum": self.grad_accum.clone(),
            "grad_count": self.grad_count.clone(),
            "config": asdict(self.cfg),
            "light": self.light.detach().clone(),
            "turned": self.turned,
            "light_optimizer": copy.deepcopy(self.light_opt.state_dict()) if self.light_opt is not None else None,
        }

    def load_state_dict(self, state: dict) -> None:
        self.g = Gaussians(**{k: v.clone().requires_grad_(True) for k, v in state["params"].items()})
        if "light" in state:  # (checkpoints from before world shading have none)
            self.light = state["light"].clone().requires_grad_(True)
        # (checkpoints from before ``turned`` shaded whenever they had lights)
        self.turned = bool(state.get("turned", len(self.light) > 0))
        self.step = int(state["step"])
        self.scene_scale = float(state["scene_scale"])
        self._make_optimizer()
        self.opt.load_state_dict(state["optimizer"])
        if self.light_opt is not None and state.get("light_optimizer"):
            self.light_opt.load_state_dict(state["light_optimizer"])
        self.gen.set_state(state["generator"])
        self.grad_accum = state["grad_accum"].clone()
        self.grad_count = state["grad_count"].clone()
