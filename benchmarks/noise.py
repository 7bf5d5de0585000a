"""Noise floors of the metrics: how much they move when nothing but the sampling does.

    python benchmarks/noise.py RUN_DIR [RUN_DIR ...] [--samples 50000 200000] [--json FILE]

For each finished episode directory (its config.json and gaussians.ply):

- geometry, ground truth against itself: Chamfer / Completeness / F-score between two
  independent samplings of the ground-truth mesh (the floor of the sampled metrics);
- geometry, sampling of one reconstruction: the TSDF mesh scored twice with independent
  samples on both sides;
- geometry, two TSDF fusions of the same model (from two independent sets of 120 test
  views) scored with the same sample count;
- images: PSNR / SSIM of the same model on two independent sets of test views.

Each at every ``--samples`` count, so that one can pick one whose floor is well below the
differences reported (BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--samples", nargs="+", type=int, default=[50_000, 200_000])
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    from air_embodied.environment import setup_env

    setup_env()
    import torch

    torch.set_num_threads(2)
    from air_embodied.episode import PROFILES, EpisodeConfig
    from air_embodied.episode.evaluation import Evaluation
    from air_embodied.eval.geometry import point_metrics, sample_surface, tsdf_fusion, tsdf_mesh
    from air_embodied.splat import rasterization
    from air_embodied.splat.ply import load_ply
    from air_embodied.world import CameraConfig, SimWorld, WorldConfig

    rows = []
    for run in args.runs:
        run = Path(run)
        c = json.loads((run / "config.json").read_text())
        cfg = EpisodeConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in c.items()})
        p = PROFILES[cfg.profile]
        world = SimWorld(WorldConfig(camera=CameraConfig(p.resolution, p.resolution), pose_error=cfg.pose_error))
        world.reset(cfg.object, seed=cfg.seed)
        K = world.cfg.camera.K
        g = load_ply(run / "gaussians.ply")
        a = g.activated()

        @torch.no_grad()
        def render(c2w):
            vm = torch.linalg.inv(torch.as_tensor(c2w)).float()[None]
            o = rasterization(
                a["means"],
                a["quats"],
                a["scales"],
                a["opacities"],
                a["colors"],
                vm,
                torch.as_tensor(K, dtype=torch.float32)[None],
                p.resolution,
                p.resolution,
                sh_degree=g.sh_degree,
                backgrounds=torch.ones(1, 3),
                render_depth=True,
            )
            return o.colors[0].numpy(), o.depths[0, ..., 0].numpy(), o.alphas[0, ..., 0].numpy()

        evs = [Evaluation(world, cfg, p), Evaluation(world, replace(cfg, seed=cfg.seed + 7919), p)]
        finals = [ev.final(render, K, log=lambda *x: None) for ev in evs]
        meshes = []
        for ev in evs:
            out = [render(t) for t in ev.test_poses]
            tsdf, w, origin = tsdf_fusion(
                [np.where(o[2] > 0.5, o[1], 0.0) for o in out],
                list(ev.test_poses),
                K,
                ev.center,
                ev.radius * 1.2,
                p.tsdf_voxel,
            )
            meshes.append(tsdf_mesh(tsdf, w, origin, p.tsdf_voxel))
        gt = evs[0].gt_mesh
        rec = {
            "run": str(run),
            "object": cfg.object,
            "planner": cfg.planner,
            "seed": cfg.seed,
            "psnr": [f[0]["psnr"] for f in finals],
            "ssim": [f[0]["ssim"] for f in finals],
        }
        for n in args.samples:
            m_gt = point_metrics(sample_surface(gt, n, seed=11), sample_surface(gt, n, seed=12), tau=cfg.fscore_tau)
            m1 = point_metrics(sample_surface(meshes[0], n, seed=1), sample_surface(gt, n, seed=2), tau=cfg.fscore_tau)
            m2 = point_metrics(sample_surface(meshes[0], n, seed=3), sample_surface(gt, n, seed=4), tau=cfg.fscore_tau)
            m3 = point_metrics(sample_surface(meshes[1], n, seed=1), sample_surface(gt, n, seed=2), tau=cfg.fscore_tau)
            rec[str(n)] = {
                "gt_vs_gt_chamfer_mm": m_gt.chamfer * 1000,
                "gt_vs_gt_fscore": m_gt.fscore,
                "resample_chamfer_diff_mm": abs(m1.chamfer - m2.chamfer) * 1000,
                "resample_fscore_diff": abs(m1.fscore - m2.fscore),
                "refusion_chamfer_diff_mm": abs(m1.chamfer - m3.chamfer) * 1000,
                "refusion_fscore_diff": abs(m1.fscore - m3.fscore),
                "chamfer_mm": m1.chamfer * 1000,
            }
        rows.append(rec)
        print(
            f"{run}: PSNR {rec['psnr'][0]:.3f} vs {rec['psnr'][1]:.3f} on another test set; SSIM {rec['ssim'][0]:.4f} "
            f"vs {rec['ssim'][1]:.4f}"
        )
        for n in args.samples:
            r = rec[str(n)]
            print(
                f"  {n} samples: GT vs GT Chamfer {r['gt_vs_gt_chamfer_mm']:.3f} mm (F {r['gt_vs_gt_fscore']:.4f}); "
                f"resampled |dChamfer| {r['resample_chamfer_diff_mm']:.3f} mm; "
                f"refused from other views |dChamfer| {r['refusion_chamfer_diff_mm']:.3f} mm (Chamfer "
                f"{r['chamfer_mm']:.3f} mm)",
                flush=True,
            )
        world.close()
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
