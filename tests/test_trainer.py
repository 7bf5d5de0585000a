"""Trainer: fitting quality, exact resume, incremental views, density control."""

from __future__ import annotations

import pytest
import torch
from helpers import intrinsics, perturbed, render_views, ring_cameras, sphere_scene

from air_embodied.splat.losses import depth_to_normals, psnr, ssim
from air_embodied.splat.trainer import TrainConfig, Trainer, View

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


@pytest.mark.slow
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


def test_gradient_statistics_are_gathered_only_while_density_control_can_use_them(scene):
    gt, train, _ = scene
    on = Trainer(perturbed(gt), TrainConfig(seed=4, densify_every=1000, densify_stop=6))
    off = Trainer(perturbed(gt), TrainConfig(seed=4))
    for tr in (on, off):
        tr.add_views(train)
        tr.train(4)
    # with density control on, every Gaussian seen in the 4 views has a count and a mean
    # screen-space gradient; off, none is gathered
    assert on.grad_count.max() == 4 and (on.grad_accum[on.grad_count > 0] > 0).all()
    assert not off.grad_count.any() and not off.grad_accum.any()
    # past densify_stop nothing more is gathered (steps 7 and 8 could not densify)
    count = on.grad_count.clone()
    on.train(4)
    assert (on.grad_count - count).max() == 2  # steps 5 and 6 gathered, 7 and 8 did not


@pytest.mark.slow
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
        local = (R.transpose(1, 2) @ (tr2.gaussians.means[half] - gt.means)[..., None]).squeeze(-1) / torch.exp(
            gt.scales
        )
        assert local.pow(2).sum(-1).mean().item() == pytest.approx(3.0, rel=0.2)
    assert not torch.equal(tr2.gaussians.means[:n], tr2.gaussians.means[n:])


def test_ssim_and_psnr_hand_values():
    x = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(0))
    assert ssim(x, x).item() == pytest.approx(1.0, abs=1e-6)
    y = (x + 0.1).clamp(0, 1)
    assert ssim(x, y).item() < 1.0
    z = torch.full((4, 4, 3), 0.5)
    assert psnr(z, z + 0.1) == pytest.approx(20.0, abs=1e-4)  # mse 0.01 -> 20 dB


@pytest.mark.slow
def test_view_l1_hand_values_and_the_compiled_form_against_torch_ops():
    """The trainer's L1 terms: a 1x2 view by hand, then the compiled form (CPU tensors)
    against the torch-op form (the CUDA path) with and without mask, depth and ignored
    pixels, exact zero errors (torch's |e|' = 0 there) and no valid depth pixel: values,
    gradients and the colour target SSIM gets."""
    from air_embodied.splat.losses import _view_l1_torch, view_l1

    bg = torch.tensor([1.0, 1.0, 1.0])
    img = torch.tensor([[[0.5, 0.5, 0.5], [0.2, 0.4, 0.6]]], requires_grad=True)
    alpha = torch.tensor([[0.9, 0.3]], requires_grad=True)
    depth = torch.tensor([[1.0, 2.0]], requires_grad=True)
    rgb = torch.tensor([[[0.4, 0.5, 0.7], [0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, False]])  # pixel 1 is background: target (1, 1, 1)
    ref = torch.tensor([[1.25, 3.0]])  # pixel 1 is off the mask: not valid
    value, target = view_l1(img, alpha, depth, rgb, mask, ref, None, bg, 0.8, 0.1, 0.5)
    torch.testing.assert_close(target, torch.tensor([[[0.4, 0.5, 0.7], [1.0, 1.0, 1.0]]]))
    # colours: |0.1| + 0 + |-0.2| + |-0.8| + |-0.6| + |-0.4| = 2.1 over 6; alpha |-0.1| + |0.3|
    # over 2; depth |-0.25| over 1 valid pixel
    expect = 0.8 * 2.1 / 6 + 0.1 * 0.4 / 2 + 0.5 * 0.25
    assert float(value.detach()) == pytest.approx(expect, rel=1e-6)
    gi, ga, gd = torch.autograd.grad(value, (img, alpha, depth))
    torch.testing.assert_close(gi, 0.8 / 6 * torch.tensor([[[1.0, 0.0, -1.0], [-1.0, -1.0, -1.0]]]))
    torch.testing.assert_close(ga, 0.1 / 2 * torch.tensor([[-1.0, 1.0]]))
    torch.testing.assert_close(gd, 0.5 * torch.tensor([[-1.0, 0.0]]))

    gen = torch.Generator().manual_seed(4)
    for dtype in (torch.float32, torch.float64):
        H_, W_ = 13, 17
        rgb = torch.rand(H_, W_, 3, generator=gen, dtype=dtype)
        img = rgb.clone()
        img[::2] += 0.1 * torch.randn(7, W_, 3, generator=gen, dtype=dtype)  # odd rows: zero error
        alpha = torch.rand(H_, W_, generator=gen, dtype=dtype)
        alpha[0, :4] = 1.0
        mask = torch.rand(H_, W_, generator=gen) > 0.4
        mask[0, :4] = True  # alpha = mask there: zero error
        ref = torch.rand(H_, W_, generator=gen, dtype=dtype) * (torch.rand(H_, W_, generator=gen) > 0.3)
        depth = ref + 0.05 * torch.randn(H_, W_, generator=gen, dtype=dtype)
        ignore = torch.rand(H_, W_, generator=gen) > 0.8
        cases = [
            (mask, ref, ignore),
            (mask, ref, None),
            (None, ref, None),
            (mask, None, ignore),
            (None, None, None),
            (mask, torch.zeros_like(ref), None),  # no valid depth pixel: no depth term
        ]
        for m, r, ig in cases:
            got, want = [], []
            for fn, out in ((view_l1, got), (_view_l1_torch, want)):
                x, a, d = (t.clone().requires_grad_() for t in (img, alpha, depth))
                v, target = fn(x, a, d if r is not None else None, rgb, m, r, ig, bg.to(dtype), 0.8, 0.1, 0.5 / 0.3)
                out.append(float(v.detach()))
                out.append(target)
                out.extend(
                    g if g is not None else torch.zeros_like(t)
                    for g, t in zip(torch.autograd.grad(v, (x, a, d), allow_unused=True), (x, a, d))
                )
            assert got[0] == pytest.approx(want[0], rel=1e-6), (m is None, r is None, ig is None)
            for g_got, g_want in zip(got[1:], want[1:]):
                torch.testing.assert_close(g_got, g_want, rtol=1e-6, atol=0)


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
    with pytest.raises(ValueError, match="View.c2w rotation is not a proper rotation"):
        View(rgb=torch.zeros(4, 4, 3), c2w=torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0])), K=torch.eye(3))
    skewed = torch.eye(4)
    skewed[3, 0] = 0.5
    with pytest.raises(ValueError, match="View.c2w last row"):
        View(rgb=torch.zeros(4, 4, 3), c2w=skewed, K=torch.eye(3))
    tr = Trainer(sphere_scene(10))
    with pytest.raises(RuntimeError, match="no views"):
        tr.train(1)


def test_camera_centre_against_the_general_inverse():
    from air_embodied.splat.projection import camera_centre

    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(5, 4, generator=g, dtype=torch.float64), dim=-1)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).view(5, 3, 3)
    c2w = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    c2w[:, :3, :3] = R
    c2w[:, :3, 3] = torch.randn(5, 3, generator=g, dtype=torch.float64)
    viewmats = torch.linalg.inv(c2w)
    # a viewmat's centre is its c2w's translation
    assert torch.allclose(camera_centre(viewmats), c2w[:, :3, 3], atol=1e-12)
    assert torch.allclose(camera_centre(viewmats[0]), c2w[0, :3, 3], atol=1e-12)  # unbatched
    viewmats.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: camera_centre(v).square().sum(), (viewmats,))
