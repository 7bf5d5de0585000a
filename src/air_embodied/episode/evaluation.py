"""Evaluation of an episode against the simulator's ground truth (the only place the
episode reads it).

The object frame is the world frame as it was when the object was first seen, so the
object's initial true pose places the ground truth in it. Test views lie on a full
sphere around the object (also from below) in that frame; ground-truth renders show the
object alone at its initial pose; geometry is scored against the mesh at that pose. A
model that learned faces revealed by a manipulation, with a correct registration, scores
them; a wrong registration shows up as worse metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..eval.geometry import point_metrics, sample_surface, tsdf_fusion, tsdf_mesh
from ..eval.images import LPIPS, psnr, ssim
from ..geometry import angle_between, inverse, pose_error, random_sphere_poses
from .config import EpisodeConfig, Profile

# F-score thresholds reported beside the configured one (m): what the field reports
FSCORE_TAUS = (0.002, 0.005, 0.010)
# view counts at which the curve's quality is reported (``quality_at``)
CURVE_AT = (5, 10, 20)

# a face "points downward" when its unit normal's z is below this (within ~45 deg of straight down)
BOTTOM_NORMAL_Z = -0.7


def label(grid, row_h: int, col_w: int, n_above: int, metrics: dict):
    """``grid`` (PIL image: the model's renders above, the ground truth below, one column a
    test view) with a margin naming the rows and a header naming the columns (test views
    above or below the object's centre) and the planner, object and PSNR."""
    from PIL import Image, ImageDraw

    left, head = 92, 30
    out = Image.new("RGB", (grid.width + left, grid.height + head), "white")
    out.paste(grid, (left, head))
    d = ImageDraw.Draw(out)
    d.text((4, head + row_h // 2 - 6), "model", fill="black")
    d.text((4, head + row_h + row_h // 2 - 6), "ground truth", fill="black")
    n = grid.width // max(col_w, 1)
    for j in range(n):
        d.text((left + j * col_w + 4, head - 14), "above" if j < n_above else "below", fill="black")
    d.text(
        (4, 2),
        f"{metrics.get('planner', '')} on {metrics.get('object', '')}: PSNR {metrics.get('psnr', float('nan')):.2f} dB "
        "over every test view; columns: test views above / below the object's centre",
        fill="black",
    )
    return out


def quality_at(curve: list[dict], budget: int, at=CURVE_AT) -> dict:
    """The curve's quality when ``k`` views had been taken, for each k in ``at``:
    ``psnr_at_K`` and ``ssim_at_K`` (curve test views). curve: [{n_views, psnr, ssim?}] in
    order. The value is the last point with at most k views (an episode that stopped
    short of k keeps its model); None where k exceeds the budget or no point has <= k views."""
    out = {}
    for k in at:
        pts = [c for c in curve if c["n_views"] <= k] if k <= budget else []
        for key in ("psnr", "ssim"):
            out[f"{key}_at_{k}"] = pts[-1].get(key) if pts else None
    return out


@dataclass
class Renders:
    """The model seen from the test views: rgb [N,H,W,3], depth [N,H,W], alpha [N,H,W]."""

    rgb: list
    depth: list
    alpha: list


class Evaluation:
    """Ground truth for one episode, fixed at setup (the object at its initial pose).

    test_poses [N,4,4] (object frame); below [N] bool: test views below the object's
    centre; under [N] bool: test views below its lowest point, the only ones that see the
    face it rests on; gt: object-only renders (rgb, depth, mask) per test view; gt_mesh:
    trimesh in the object frame.
    """

    def __init__(self, world, cfg: EpisodeConfig, profile: Profile) -> None:
        self.world, self.cfg, self.p = world, cfg, profile
        self.T_world_object0 = world.object_pose()  # true pose when first seen
        self.gt_mesh = world.object_mesh_world()  # world at that time = the object frame
        lo, hi = self.gt_mesh.bounds
        self.center = (lo + hi) / 2
        self.radius = float(np.linalg.norm(hi - lo) / 2) * 1.1
        self.test_poses = random_sphere_poses(profile.n_test_views, cfg.test_radius, self.center, seed=1000 + cfg.seed)
        self.below = self.test_poses[:, 2, 3] < self.center[2]
        self.under = self.test_poses[:, 2, 3] < lo[2]
        self.curve_idx = np.linspace(0, len(self.test_poses) - 1, profile.curve_views).round().astype(int)
        self.gt = world.render_object_only(self.test_poses)
        # of the ground-truth renders; the model is composited over it too
        self.background = tuple(world.cfg.background)
        down = self.gt_mesh.face_normals[:, 2] < BOTTOM_NORMAL_Z
        self.bottom_points = self._sample_faces(np.flatnonzero(down), 20_000)

    def _sample_faces(self, faces: np.ndarray, n: int) -> np.ndarray:
        if len(faces) == 0:
            return np.zeros((0, 3))
        sub = self.gt_mesh.submesh([faces], append=True)
        return sample_surface(sub, n, seed=3)

    # ---------------------------------------------------------------- during the run
    def registration_error(self, T_world_object_est: np.ndarray) -> tuple[float, float]:
        """(mm, deg): the estimated object-to-world transform against the true motion of
        the object since it was first seen, measured at the object's centre."""
        T_true = self.world.object_pose() @ inverse(self.T_world_object0)
        e_t, e_r = pose_error(T_world_object_est, T_true, at=self.center)
        return e_t * 1000, float(np.degrees(e_r))

    def camera_error(self, desired_world: np.ndarray, trained_object: np.ndarray) -> dict:
        """Where the camera truly is against where it was sent (``desired_world`` [4,4]),
        and the pose a view is trained with (object frame) against the truth, mm and deg."""
        true = self.world.true_camera_pose()
        T_true_wo = self.world.object_pose() @ inverse(self.T_world_object0)
        e = pose_error(desired_world, true)
        f = pose_error(T_true_wo @ trained_object, true)
        return {
            "camera_error_mm": e[0] * 1000,
            "camera_error_deg": float(np.degrees(e[1])),
            "train_pose_error_mm": f[0] * 1000,
            "train_pose_error_deg": float(np.degrees(f[1])),
        }

    @staticmethod
    def true_motion(result) -> dict:
        """Ground-truth tilt (deg) and displacement (m) of a ``ManipulationResult``, for the log."""
        return {"true_tilt_deg": result.tilt_deg, "true_displacement_m": result.displacement}

    @staticmethod
    def up_error_deg(result, planned_up) -> float:
        """Ground truth, for the log: the angle (deg) between the object's true up axis
        after ``result`` (its mesh z: objects start upright) and ``planned_up`` (world)."""
        return float(np.degrees(angle_between(np.asarray(result.object_after)[:3, 2], planned_up)))

    def curve_quality(self, render) -> dict:
        """Mean PSNR and SSIM over the curve subset of the test views; ``render(c2w) -> (rgb, depth, alpha)``."""
        rgb = [render(self.test_poses[i])[0] for i in self.curve_idx]
        gt = [self.gt[i][0] for i in self.curve_idx]
        return {
            "psnr": float(np.mean([psnr(a, b) for a, b in zip(rgb, gt)])),
            "ssim": float(np.mean([ssim(a, b) for a, b in zip(rgb, gt)])),
        }

    # ---------------------------------------------------------------- at the end
    def final(self, render, K: np.ndarray, log=print) -> tuple[dict, Renders, object]:
        """Image and geometry metrics over all test views: (metrics, renders, TSDF mesh)."""
        lp = LPIPS()
        out = [render(c) for c in self.test_poses]
        r = Renders([o[0] for o in out], [o[1] for o in out], [o[2] for o in out])
        ps = np.array([psnr(a, g[0]) for a, g in zip(r.rgb, self.gt)])
        ss = np.array([ssim(a, g[0]) for a, g in zip(r.rgb, self.gt)])
        lpv = [lp(a, g[0]) for a, g in zip(r.rgb, self.gt)] if lp.available else None
        if not lp.available:
            log(f"LPIPS: n/a ({lp.reason})")
        depths = [np.where(a > 0.5, d, 0.0) for d, a in zip(r.depth, r.alpha)]
        tsdf, w, origin = tsdf_fusion(
            depths, list(self.test_poses), K, self.center, self.radius * 1.2, self.p.tsdf_voxel
        )
        mesh = tsdf_mesh(tsdf, w, origin, self.p.tsdf_voxel)
        rec = sample_surface(mesh, 50_000, seed=1)
        geo = point_metrics(
            rec, sample_surface(self.gt_mesh, 50_000, seed=2), tau=self.cfg.fscore_tau, taus=FSCORE_TAUS
        )
        if len(self.bottom_points) and len(rec):
            comp_bottom = float(cKDTree(rec).query(self.bottom_points)[0].mean())
        else:
            comp_bottom = None if not len(self.bottom_points) else float("inf")
        below, under = self.below, self.under
        m = {
            "psnr": float(ps.mean()),
            "ssim": float(ss.mean()),
            "lpips": float(np.mean(lpv)) if lpv else None,
            "psnr_below": float(ps[below].mean()) if below.any() else None,
            "ssim_below": float(ss[below].mean()) if below.any() else None,
            "n_test_below": int(below.sum()),
            "psnr_bottom": float(ps[under].mean()) if under.any() else None,
            "n_test_bottom": int(under.sum()),
            "accuracy": geo.accuracy,
            "completeness": geo.completeness,
            "chamfer": geo.chamfer,
            "fscore": geo.fscore,
            "fscore_tau": geo.tau,
            **{f"fscore_{round(t * 1000)}mm": f for t, f in geo.fscores.items()},
            "completeness_bottom": comp_bottom,
        }
        return m, r, mesh

    def plots(self, renders: Renders, metrics: dict, out) -> None:
        """curve.png (quality vs views) and renders.png (model above, ground truth below)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from PIL import Image

        c = metrics["curve"]
        fig, ax = plt.subplots(figsize=(4, 3), dpi=100)
        ax.plot([e["n_views"] for e in c], [e["psnr"] for e in c], marker="o")
        for mv in metrics.get("manipulations", []):
            ax.axvline(mv["at_view"], color="0.6", ls="--", lw=1)
        ax.set_xlabel("views (dashed: manipulation)")
        ax.set_ylabel("PSNR (dB), curve test views")
        ax.set_title(f"{metrics['planner']} on {metrics['object']}")
        fig.tight_layout()
        fig.savefig(out / "curve.png")
        plt.close(fig)
        # three views from above the centre and three from below, when there are such
        spread = lambda ix: ix[np.linspace(0, len(ix) - 1, min(3, len(ix))).round().astype(int)] if len(ix) else ix
        idx = np.concatenate([spread(np.flatnonzero(~self.below)), spread(np.flatnonzero(self.below))])
        top = np.concatenate([renders.rgb[i] for i in idx], 1)
        bottom = np.concatenate([self.gt[i][0] for i in idx], 1)
        grid = Image.fromarray((np.clip(np.concatenate([top, bottom], 0), 0, 1) * 255).astype(np.uint8))
        n_above = int((~self.below[idx]).sum())
        label(grid, top.shape[0], top.shape[1] // len(idx), n_above, metrics).save(out / "renders.png")
