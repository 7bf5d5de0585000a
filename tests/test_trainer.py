"""Trainer: fitting quality, exact resume, incremental views, density control."""

from __future__ import annotations

import pytest
import torch

from air_embodied.splat.losses import depth_to_normals, psnr, ssim
from air_embodied.splat.trainer import TrainConfig, Trainer, View
from helpers import intrinsics, perturbed, render_views, ring_cameras, sphere_scene

W = H = 64


def _mean_psnr(tr, views):
    with torch.no_grad():
        return sum(psnr(tr.render(v.c2w, v.K, W, H).colors[0], v.rgb) for v in views) / len(views)


@pytest.fixture(scope="module")
def scene():
    gt = sphere_scene()
    views = render_views(gt, ring_cameras(20), W, H)
    test = [views[i] for i in (1, 5, 11, 17)]
    train = [v for i, v in enumerate(views) if i not in (1, 5, 11, 17)]
    return gt, train, test


def test_fit_from_perturbed_init_reaches_30db_on_held_out_views(scene):
    gt, train, test = scene
    tr = Trainer(perturbed(gt), TrainConfig(seed=0))
    tr.add_views(train)
    start = _mean_psnr(tr, test)
    tr.train(600)
    end = _mean_psnr(tr, test)
    assert start < 22, start  # the perturbation really is visible
    assert end >= 30.0, end


def test_resume_continues_bit_exact(scene):
    gt, train, _ = scene
    cfg = TrainConfig(seed=3, densify_every=10, densify_start=10, densify_grad=1e-3)
    a = Trainer(perturbed(gt), cfg)
    a.add_views(train)
    a.train(25)
    state = a.state_dict()
    a.train(25)
    b = Trainer(perturbed(gt, seed=99), cfg)  # different start, replaced by the checkpoint
    b.add_views(train)
    b.load_state_dict(state)
    b.train(25)
    assert a.step == b.step == 50
    for k, v in a.gaussians.params().items():
        assert torch.equal(v, getattr(b.gaussians, k)), k


def test_views_can_be_added_to_a_trained_model(scene):
    gt, train, test = scene
    tr = Trainer(perturbed(gt), TrainConfig(seed=1))
    tr.add_views(train[:4])
    tr.train(150)
    before = _mean_psnr(tr, test)
    tr.add_views(train[4:])
    tr.train(300)
    assert tr.step == 450 and len(tr.views) == len(train)
    assert _mean_psnr(tr, test) > before + 1.0


def test_density_control_respects_caps_and_splits_sample_the_parent(scene):
    gt, train, test = scene
    tr = Trainer(gt.detach(), TrainConfig(densify_scale=100.0, densify_max_growth=0.1, max_gaussians=320))
    tr.add_views(train)
    n = len(tr.gaussians)
    tr.grad_accum = torch.arange(n, dtype=torch.float32)  # every Gaussian is a candidate
    tr.grad_count = torch.ones(n)
    with torch.no_grad():
        tr.gaussians.opacities[:7] = -10.0  # transparent: pruned
    res = tr.densify_and_prune()
    assert res["cloned"] == 20  # the cap: max_gaussians - n
    assert res["pruned"] == 7
    assert res["above_threshold"] == n - 1 and res["room"] == 20 and res["n_before"] == n  # gradient 0 is below 2e-4
    assert tr.density_log == [res]
    assert len(tr.gaussians) == n + 20 - 7
    # a clone duplicates its parent exactly; the optimiser state follows the new tensors
    assert torch.equal(tr.gaussians.means[-20:], gt.means[n - 20 :])
    for group in tr.opt.param_groups:
        p = group["params"][0]
        assert p is getattr(tr.gaussians, group["name"])
    tr.train(1)  # Adam steps on the rebuilt tensors without shape errors
    # split: large Gaussians become two smaller ones near the parent
    tr2 = Trainer(gt.detach(), TrainConfig(densify_scale=0.0, densify_max_growth=1.0))
    tr2.grad_accum = torch.ones(n)
    tr2.grad_count = torch.ones(n)
    res = tr2.densify_and_prune()
    assert res["split"] == n and len(tr2.gaussians) == 2 * n
    child = torch.exp(tr2.gaussians.scales)
    assert torch.allclose(child[:n], torch.exp(gt.scales) / 1.6, rtol=1e-5)
    # children are samples of the parent: local offsets / parent scale ~ N(0, I)
    from air_embodied.splat.projection import quat_to_rotmat

    R = quat_to_rotmat(gt.quats)
    for half in (slice(0, n), slice(n, 2 * n)):
        local = (R.transpose(1, 2) @ (tr2.gaussians.means[half] - gt.means)[..., None]).squeeze(-1) / torch.exp(gt.scales)
        assert local.pow(2).sum(-1).mean().item() == pytest.approx(3.0, rel=0.2)
    assert not torch.equal(tr2.gaussians.means[:n], tr2.gaussians.means[n:])



def test_ssim_and_psnr_hand_values():
    x = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(0))
    assert ssim(x, x).item() == pytest.approx(1.0, abs=1e-6)
    y = (x + 0.1).clamp(0, 1)
    assert ssim(x, y).item() < 1.0
    z = torch.full((4, 4, 3), 0.5)
    assert psnr(z, z + 0.1) == pytest.approx(20.0, abs=1e-4)  # mse 0.01 -> 20 dB


def test_depth_to_normals_of_a_tilted_plane():
    K = intrinsics(32, 32, 60, dtype=torch.float64)
    # plane z = 1 + 0.5 x in camera frame -> normal ~ (0.5, 0, -1) normalised (toward camera)
    v, u = torch.meshgrid(torch.arange(32.0) + 0.5, torch.arange(32.0) + 0.5, indexing="ij")
    xn = (u - K[0, 2]) / K[0, 0]
    depth = (1.0 / (1 - 0.5 * xn)).double()
    n = depth_to_normals(depth, K)
    expect = torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64)
    expect = expect / expect.norm()
    assert torch.allclose(n[5:-5, 5:-5], expect.expand(22, 22, 3), atol=1e-6)


def test_view_validation_messages():
    with pytest.raises(ValueError, match="rgb must be"):
        View(rgb=torch.zeros(4, 4), c2w=torch.eye(4), K=torch.eye(3))
    with pytest.raises(ValueError, match="depth must be"):
        View(rgb=torch.zeros(4, 4, 3), c2w=torch.eye(4), K=torch.eye(3), depth=torch.zeros(3, 3))
    tr = Trainer(sphere_scene(10))
    with pytest.raises(RuntimeError, match="no views"):
        tr.train(1)
