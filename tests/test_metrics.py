"""Geometry and image metrics on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from air_embodied.eval.geometry import point_metrics, sample_surface, tsdf_fusion, tsdf_mesh
from air_embodied.eval.images import average_contribution_rate
from air_embodied.world.camera import look_at


def test_point_metrics_hand_computed():
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    rec = np.array([[0.0, 0, 0.001], [1, 0, 0.003], [5, 5, 5]])
    m = point_metrics(rec, gt, tau=0.002)
    far = np.linalg.norm([5, 4, 5])  # (5,5,5) to (0,1,0)
    assert m.accuracy == pytest.approx((0.001 + 0.003 + far) / 3)
    assert m.completeness == pytest.approx((0.001 + 0.003 + np.sqrt(1 + 1e-6)) / 3)
    assert m.chamfer == pytest.approx((m.accuracy + m.completeness) / 2)
    assert m.precision == pytest.approx(1 / 3) and m.recall == pytest.approx(1 / 3)
    assert m.fscore == pytest.approx(1 / 3)
    empty = point_metrics(np.zeros((0, 3)), gt)
    assert empty.fscore == 0 and np.isinf(empty.chamfer)
    # further thresholds: at 2 mm only the 1 mm pair counts each way (the 3 mm one does not),
    # at 5 mm both; the same as asking for that tau alone
    m = point_metrics(rec, gt, tau=0.002, taus=(0.0015, 0.005))
    assert m.fscores[0.0015] == pytest.approx(1 / 3) and m.fscores[0.005] == pytest.approx(2 / 3)
    assert m.fscores[0.005] == pytest.approx(point_metrics(rec, gt, tau=0.005).fscore)
    assert point_metrics(np.zeros((0, 3)), gt, taus=(0.005,)).fscores == {0.005: 0.0}


def test_quality_at_reads_the_curve():
    from air_embodied.episode.evaluation import quality_at

    curve = [{"n_views": 4, "psnr": 20.0, "ssim": 0.8}, {"n_views": 5, "psnr": 21.0, "ssim": 0.81}]
    curve += [{"n_views": n, "psnr": 20.0 + n / 5, "ssim": 0.9} for n in (7, 9, 10, 12)]
    q = quality_at(curve, budget=12)
    assert q["psnr_at_5"] == 21.0 and q["ssim_at_5"] == 0.81
    assert q["psnr_at_10"] == pytest.approx(22.0)  # the point at exactly 10 views
    assert q["psnr_at_20"] is None and q["ssim_at_20"] is None  # beyond the budget
    # an episode that stopped at 9 of 20 views keeps its last model for 10 and 20
    q = quality_at(curve[:4], budget=20)
    assert q["psnr_at_10"] == q["psnr_at_20"] == pytest.approx(20.0 + 9 / 5)
    assert quality_at(curve, budget=20, at=(3,)) == {"psnr_at_3": None, "ssim_at_3": None}


def test_identical_surfaces_score_perfectly():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    a, b = sample_surface(mesh, 20000, seed=1), sample_surface(mesh, 20000, seed=2)
    m = point_metrics(a, b, tau=0.002)
    assert m.chamfer < 1e-3 and m.fscore > 0.99


def _sphere_depth(c2w, K, W, H, r):
    v, u = np.mgrid[0:H, 0:W] + 0.5
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # camera rays, z = 1
    o = np.linalg.inv(c2w)[:3, 3]  # sphere centre (origin) in camera frame
    a = (d * d).sum(-1)
    b = -2 * (d @ o)
    c = o @ o - r * r
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.clip(disc, 0, None))) / (2 * a)
    return np.where(disc > 0, t, 0.0)  # t is planar z because d has z = 1


def test_tsdf_fusion_recovers_a_sphere():
    K = np.array([[80.0, 0, 40], [0, 80, 40], [0, 0, 1]])
    poses = [
        look_at(0.3 * np.array(p) / np.linalg.norm(p), [0, 0, 0])
        for p in [
            (1, 0, 0.2),
            (-1, 0, 0.3),
            (0, 1, -0.2),
            (0, -1, 0.1),
            (0.1, 0.2, 1),
            (0.2, -0.1, -1),
            (1, 1, 0),
            (-1, -1, 0.5),
        ]
    ]
    depths = [_sphere_depth(c, K, 80, 80, 0.05) for c in poses]
    tsdf, w, origin = tsdf_fusion(depths, poses, K, np.zeros(3), 0.08, 0.002)
    mesh = tsdf_mesh(tsdf, w, origin, 0.002)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(np.median(r) - 0.05) < 0.002
    gt = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    m = point_metrics(sample_surface(mesh, 20000, 1), sample_surface(gt, 20000, 2), tau=0.005)
    assert m.fscore > 0.95


def test_tsdf_fusion_matches_a_voxel_by_voxel_definition():
    """The compiled fusion against the definition written out per voxel in Python: the
    running average of clip((d - z) / trunc, -1, 1) over the views whose pixel has depth
    and where the voxel is not more than trunc behind the surface."""
    K = np.array([[40.0, 0, 20], [0, 40, 20], [0, 0, 1]])
    poses = [
        look_at(0.3 * np.array(p) / np.linalg.norm(p), [0, 0, 0]) for p in [(1, 0, 0.2), (0, 1, -0.2), (0.1, 0.2, 1)]
    ]
    depths = [_sphere_depth(c, K, 40, 40, 0.05) for c in poses]
    depths[1][:, :10] = 0.0  # a strip without data
    tsdf, w, origin = tsdf_fusion(depths, poses, K, np.zeros(3), 0.07, 0.01)
    n, trunc = tsdf.shape[0], 0.04
    for i in range(n):
        for j in range(n):
            for k in range(n):
                p = origin + (np.array([i, j, k]) + 0.5) * 0.01
                vals = []
                for d, c2w in zip(depths, poses):
                    pc = np.linalg.inv(c2w) @ np.append(p, 1.0)
                    if pc[2] <= 1e-6:
                        continue
                    u, v = int(np.floor(40 * pc[0] / pc[2] + 20)), int(np.floor(40 * pc[1] / pc[2] + 20))
                    if 0 <= u < 40 and 0 <= v < 40 and d[v, u] > 0 and d[v, u] - pc[2] > -trunc:
                        vals.append(np.clip((d[v, u] - pc[2]) / trunc, -1, 1))
                assert w[i, j, k] == len(vals)
                assert tsdf[i, j, k] == pytest.approx(np.mean(vals) if vals else 1.0, abs=1e-5)
    assert 0 < (w > 0).mean() < 1 and (tsdf < 0).any()


def test_acr_on_a_synthetic_curve():
    assert average_contribution_rate([20.0, 22.0, 22.0, 23.1]) == pytest.approx((10.0 + 0.0 + 5.0) / 3)
    assert average_contribution_rate([20.0]) == 0.0
    # not a finite-looking number from a broken curve
    assert math.isnan(average_contribution_rate([20.0, float("inf"), 22.0]))


def test_renders_png_names_its_rows_and_columns():
    from PIL import Image

    from air_embodied.episode.evaluation import label

    grid = Image.new("RGB", (6 * 64, 2 * 64), "gray")
    out = label(grid, 64, 64, 3, {"planner": "air", "object": "cup", "psnr": 25.0})
    assert out.size == (6 * 64 + 92, 2 * 64 + 30)
    a = np.asarray(out)
    assert (a[30:, 92:] == 128).all()  # the renders themselves untouched
    # text in the margin beside each row and above the columns
    for rows in ((30, 94), (94, 158)):
        assert (a[rows[0] : rows[1], :92] < 100).any()
    assert (a[14:30, 92:] < 100).any() and (a[:14] < 100).any()


def test_lpips_is_na_with_the_reason_when_it_cannot_be_had(monkeypatch, tmp_path):
    """No package, a package that does not import (a torchvision built for another torch),
    no VGG16 weights: each gives ``available`` False, a reason that says what to do, and
    None for a pair of images, never a substitute number."""
    import sys
    import types

    import torch

    from air_embodied.eval.images import LPIPS

    img = np.zeros((8, 8, 3), np.float32)
    monkeypatch.setitem(sys.modules, "lpips", None)  # import lpips -> ImportError
    lp = LPIPS()
    assert not lp.available and lp(img, img) is None and 'pip install -e ".[lpips]"' in lp.reason

    monkeypatch.delitem(sys.modules, "lpips")
    (tmp_path / "lpips.py").write_text('raise RuntimeError("operator torchvision::nms does not exist")\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    lp = LPIPS()
    assert not lp.available and "operator torchvision::nms does not exist" in lp.reason
    assert "torchvision built for this torch" in lp.reason

    monkeypatch.setitem(sys.modules, "lpips", types.ModuleType("lpips"))  # imports; the weights are missing
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    lp = LPIPS()
    assert not lp.available and lp(img, img) is None
    assert f"VGG16 ImageNet weights are not in {tmp_path}/checkpoints" in lp.reason
