"""Rasterizer: analytic values, kernel vs autograd reference, finite differences, bad input."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import intrinsics, look_at, random_gaussians

from air_embodied.splat import rasterization

W, H = 40, 32


def _cams(n=2, dtype=torch.float64):
    eyes = [(0.0, -1.2, 0.4), (1.0, 0.6, 0.5), (-0.8, 0.7, -0.3)][:n]
    viewmats = torch.stack([torch.linalg.inv(look_at(e, dtype=dtype)) for e in eyes])
    Ks = torch.stack([intrinsics(W, H, 60, dtype=dtype)] * n)
    return viewmats, Ks


def _render(backend, params, viewmats, Ks, features=None, bg=None):
    means, quats, scales, opac, colors = params
    return rasterization(
        means, quats, scales, opac, colors, viewmats, Ks, W, H, backend=backend, features=features, backgrounds=bg
    )


def _loss(out, weights):
    parts = [out.colors, out.alphas, out.depths, out.normals] + ([out.features] if out.features is not None else [])
    return sum((p * w).sum() for p, w in zip(parts, weights))


def test_single_gaussian_matches_analytic_value():
    f, z = 100.0, 2.0
    means = torch.tensor([[0.03, -0.02, z]])
    sx, sy = 0.1, 0.05
    out = rasterization(
        means,
        torch.tensor([[1.0, 0, 0, 0]]),
        torch.tensor([[sx, sy, 0.01]]),
        torch.tensor([0.8]),
        torch.tensor([[1.0, 0.5, 0.2]]),
        torch.eye(4)[None],
        torch.tensor([[[f, 0, 32], [0, f, 32], [0, 0, 1]]]),
        64,
        64,
        backend="cpu",
    )
    mu = (f * 0.03 / z + 32, f * -0.02 / z + 32)
    # Jacobian at the centre also mixes the z axis: var_x = (f/z)^2 sx^2 + (f x/z^2)^2 sz^2.
    var_x = (f / z) ** 2 * sx**2 + (f * 0.03 / z**2) ** 2 * 0.01**2 + 0.3
    var_y = (f / z) ** 2 * sy**2 + (f * 0.02 / z**2) ** 2 * 0.01**2 + 0.3
    cov_xy = (f / z) * 0 + (f * 0.03 / z**2) * (f * -0.02 / z**2) * 0.01**2
    det = var_x * var_y - cov_xy**2
    for u, v in [(36, 30), (40, 28), (33, 33), (20, 25)]:
        dx, dy = u + 0.5 - mu[0], v + 0.5 - mu[1]
        sigma = 0.5 * (var_y * dx * dx + var_x * dy * dy - 2 * cov_xy * dx * dy) / det
        a = 0.8 * math.exp(-sigma)
        a = a if a >= 1 / 255 else 0.0
        assert out.alphas[0, v, u, 0].item() == pytest.approx(a, abs=2e-6)
        assert out.colors[0, v, u].tolist() == pytest.approx([a, 0.5 * a, 0.2 * a], abs=2e-6)
        if a > 0:
            assert out.depths[0, v, u, 0].item() == pytest.approx(z, rel=1e-5)
            # smallest scale is the local z axis -> normal (0,0,-1) toward the camera
            assert out.normals[0, v, u].tolist() == pytest.approx([0, 0, -a], abs=2e-6)


def test_alpha_is_clamped_at_0999_as_gsplat_does():
    """A nearly opaque Gaussian at a pixel centre: alpha = min(0.999, o), on both CPU paths."""
    for backend in ("cpu", "torch"):
        out = rasterization(
            torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64),
            torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
            torch.tensor([[0.2, 0.2, 0.01]], dtype=torch.float64),
            torch.tensor([0.9999], dtype=torch.float64),
            torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64),
            torch.eye(4, dtype=torch.float64)[None],
            torch.tensor([[[50.0, 0, 16.5], [0, 50.0, 16.5], [0, 0, 1]]], dtype=torch.float64),
            32,
            32,
            backend=backend,
            backgrounds=torch.ones(1, 3, dtype=torch.float64),
        )
        a = out.alphas[0, 16, 16, 0].item()  # the Gaussian sits on the centre (16.5, 16.5): sigma = 0
        assert a == pytest.approx(0.999, abs=1e-6), backend
        assert out.colors[0, 16, 16].tolist() == pytest.approx([1.0, 0.001, 0.001], abs=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_matches_reference_outputs_and_gradients(dtype):
    params = [p.requires_grad_() for p in random_gaussians(60, seed=1, dtype=dtype)]
    feats = torch.rand(
        60, 5, generator=torch.Generator().manual_seed(0), dtype=dtype
    ).requires_grad_()  # seeded: unseeded, 1 draw in 12 put a float32 gradient past the tolerance
    viewmats, Ks = _cams(2, dtype)
    bg = torch.tensor([[0.2, 0.3, 0.4], [1.0, 1.0, 1.0]], dtype=dtype)
    g = torch.Generator().manual_seed(3)
    weights = [torch.randn(2, H, W, k, generator=g, dtype=dtype) for k in (3, 1, 1, 3, 5)]
    grads, outs = {}, {}
    for backend in ("cpu", "torch"):
        out = _render(backend, params, viewmats, Ks, features=feats, bg=bg)
        outs[backend] = out
        grads[backend] = torch.autograd.grad(_loss(out, weights), params + [feats])
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-10)
    for name in ("colors", "alphas", "depths", "normals", "features"):
        torch.testing.assert_close(getattr(outs["cpu"], name), getattr(outs["torch"], name), **tol)
    assert outs["cpu"].alphas.max() > 0.5  # the scene is actually visible
    gtol = dict(rtol=2e-3, atol=2e-4) if dtype == torch.float32 else dict(rtol=1e-8, atol=1e-9)
    for a, b in zip(grads["cpu"], grads["torch"]):
        assert a.abs().sum() > 0
        torch.testing.assert_close(a, b, **gtol)


def test_gradients_match_finite_differences_float64():
    n = 12
    means, quats, scales, opac, colors = random_gaussians(n, seed=5, spread=0.2, scale=0.08)
    opac = opac.clamp(max=0.85)  # stay away from the 0.99 clamp, where alpha is not smooth
    feats = torch.rand(n, 2, dtype=torch.float64)
    viewmats, Ks = _cams(2)
    g = torch.Generator().manual_seed(7)
    weights = [torch.randn(2, H, W, k, generator=g, dtype=torch.float64) for k in (3, 1, 1, 3, 2)]
    base = [means, quats, scales, opac, colors, feats]

    def f(*args):
        out = rasterization(*args[:5], viewmats, Ks, W, H, backend="cpu", features=args[5])
        return _loss(out, weights)

    args = [t.clone().requires_grad_() for t in base]
    analytic = torch.autograd.grad(f(*args), args)
    eps = 1e-6
    g = torch.Generator().manual_seed(11)
    for pi, (p, ga) in enumerate(zip(base, analytic)):
        flat = p.reshape(-1)
        idx = torch.randperm(flat.numel(), generator=g)[:8]
        for i in idx.tolist():
            plus = [t.clone() for t in base]
            minus = [t.clone() for t in base]
            plus[pi].view(-1)[i] += eps
            minus[pi].view(-1)[i] -= eps
            with torch.no_grad():
                fd = (f(*plus) - f(*minus)).item() / (2 * eps)
            assert ga.reshape(-1)[i].item() == pytest.approx(fd, rel=1e-4, abs=1e-6), (pi, i)


def test_deterministic_bits():
    params = random_gaussians(400, seed=2, dtype=torch.float32)
    params = [p.requires_grad_() for p in params]
    viewmats, Ks = _cams(1, torch.float32)
    res = []
    for _ in range(2):
        out = _render("cpu", params, viewmats, Ks)
        grads = torch.autograd.grad(out.colors.sum() + out.depths.sum(), params)
        res.append((out.colors.detach(), out.depths.detach()) + tuple(grads))
    for a, b in zip(*res):
        assert torch.equal(a, b)


def test_sh_degree3_matches_reference():
    n = 30
    means, quats, scales, opac, _ = [p for p in random_gaussians(n, seed=4)]
    sh = torch.randn(n, 16, 3, dtype=torch.float64) * 0.3
    params = [t.requires_grad_() for t in (means, quats, scales, opac, sh)]
    viewmats, Ks = _cams(2)
    outs = [rasterization(*params, viewmats, Ks, W, H, sh_degree=3, backend=b) for b in ("cpu", "torch")]
    torch.testing.assert_close(outs[0].colors, outs[1].colors)
    ga = torch.autograd.grad(outs[0].colors.sum(), params[4])[0]
    gb = torch.autograd.grad(outs[1].colors.sum(), params[4])[0]
    torch.testing.assert_close(ga, gb)
    assert ga[:, 9:].abs().sum() > 0  # degree-3 bands receive gradient


def test_bad_gaussians_are_ignored_not_crashing():
    means, quats, scales, opac, colors = random_gaussians(20, seed=6)
    viewmats, Ks = _cams(1)
    clean = rasterization(means, quats, scales, opac, colors, viewmats, Ks, W, H, backend="cpu")
    bad_means = torch.cat([means, torch.tensor([[float("nan"), 0, 0], [0, 0, float("inf")]], dtype=torch.float64)])
    extra = lambda t, fill: torch.cat([t, fill.expand(2, *t.shape[1:]).to(t.dtype)])
    bad = rasterization(
        bad_means,
        extra(quats, torch.tensor([1.0, 0, 0, 0])),
        extra(scales, torch.tensor([0.1, 0.1, 0.1])),
        extra(opac, torch.tensor(0.9)),
        extra(colors, torch.tensor([1.0, 1.0, 1.0])),
        viewmats,
        Ks,
        W,
        H,
        backend="cpu",
    )
    assert torch.equal(clean.colors, bad.colors)
    # Zero quaternion and NaN colour, too
    q0 = quats.clone()
    q0[0] = 0
    c0 = colors.clone()
    c0[1, 0] = float("nan")
    out = rasterization(means, q0, scales, opac, c0, viewmats, Ks, W, H, backend="cpu")
    assert torch.isfinite(out.colors).all()
    # ... and they are dropped: the render is the one without them, exactly
    keep = torch.arange(len(means)) >= 2
    ref = rasterization(
        means[keep], quats[keep], scales[keep], opac[keep], colors[keep], viewmats, Ks, W, H, backend="cpu"
    )
    assert torch.equal(out.colors, ref.colors) and torch.equal(out.alphas, ref.alphas)


def test_behind_camera_and_empty_render_background():
    viewmats, Ks = _cams(1)
    bg = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    # all Gaussians behind the first camera: mirror the eye through the origin target
    c2w = torch.linalg.inv(viewmats[0])
    means = c2w[:3, 3] * 1.5 + torch.randn(10, 3, dtype=torch.float64) * 0.01  # behind the eye, looking away
    out = rasterization(
        means,
        torch.randn(10, 4, dtype=torch.float64),
        torch.full((10, 3), 0.05, dtype=torch.float64),
        torch.full((10,), 0.9, dtype=torch.float64),
        torch.rand(10, 3, dtype=torch.float64),
        viewmats,
        Ks,
        W,
        H,
        backend="cpu",
        backgrounds=bg,
    )
    assert torch.allclose(out.colors, bg.view(1, 1, 1, 3).expand_as(out.colors))
    assert (out.depths == 0).all() and (out.alphas == 0).all()
    empty = torch.zeros(0, 3, dtype=torch.float64)
    out = rasterization(
        empty,
        torch.zeros(0, 4, dtype=torch.float64),
        empty,
        torch.zeros(0, dtype=torch.float64),
        empty,
        viewmats,
        Ks,
        W,
        H,
        backend="cpu",
        backgrounds=bg,
    )
    assert torch.allclose(out.colors, bg.view(1, 1, 1, 3).expand_as(out.colors))


def test_clear_errors_on_bad_shapes_and_sizes():
    means, quats, scales, opac, colors = random_gaussians(5)
    viewmats, Ks = _cams(1)
    with pytest.raises(ValueError, match="image size must be positive"):
        rasterization(means, quats, scales, opac, colors, viewmats, Ks, 0, 10, backend="cpu")
    with pytest.raises(ValueError, match="quats must be"):
        rasterization(means, quats[:3], scales, opac, colors, viewmats, Ks, W, H, backend="cpu")
    with pytest.raises(ValueError, match="Ks must be"):
        rasterization(means, quats, scales, opac, colors, viewmats, Ks[:, :2], W, H, backend="cpu")
    with pytest.raises(ValueError, match="unknown backend"):
        rasterization(means, quats, scales, opac, colors, viewmats, Ks, W, H, backend="vulkan")
    with pytest.raises(ValueError, match="tile_size=0"):
        rasterization(means, quats, scales, opac, colors, viewmats, Ks, W, H, backend="cpu", tile_size=0)
    with pytest.raises(ValueError, match="tile_size=300: the CPU kernels take tiles of at most 256 px"):
        rasterization(means, quats, scales, opac, colors, viewmats, Ks, W, H, backend="cpu", tile_size=300)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_projection_matches_autograd_of_the_torch_projection(dtype):
    """The compiled EWA projection and its analytic backward against autograd through the
    pure-torch projection, on Gaussians in view, beyond the frustum clamp (off to the
    side, in front), behind the camera and flagged non-finite, with random upstream
    gradients on every differentiable output."""
    from air_embodied.splat.projection import project, quat_to_rotmat
    from air_embodied.splat.projection_kernel import project_compiled

    n = 80
    means, quats, scales, _, _ = random_gaussians(n, seed=9, dtype=dtype, spread=0.4, scale=0.05)
    viewmats, Ks = _cams(1, dtype)
    c2w = torch.linalg.inv(viewmats[0])
    # some far off-axis (the Jacobian's clamp), some behind the camera, some culled as non-finite
    side = c2w[:3, 0] * 1.5
    means = means.clone()
    means[:10] += side
    means[10:15] = c2w[:3, 3] - c2w[:3, 2] * 0.3 + means[10:15] * 0.1
    finite = torch.ones(n, dtype=torch.bool)
    finite[15:18] = False
    g = torch.Generator().manual_seed(4)
    w2d, wcon, wdep, wnrm = (torch.randn(*s, generator=g, dtype=dtype) for s in ((n, 2), (n, 3), (n,), (n, 3)))
    res = {}
    for name, fn in (("torch", project), ("compiled", project_compiled)):
        leaves = [t.clone().requires_grad_() for t in (means, quats, scales)]
        p = fn(leaves[0], quat_to_rotmat(leaves[1]), leaves[2], finite, viewmats[0], Ks[0], W, H, 0.01, 1e10, 0.3)
        loss = (
            (p.means2d * w2d).sum()
            + (p.conics * wcon * 1e-3).sum()
            + (p.depths * wdep).sum()
            + (p.normals * wnrm).sum()
        )
        res[name] = (p, torch.autograd.grad(loss, leaves))
    (pt, gt), (pc, gc) = res["torch"], res["compiled"]
    assert (
        (pt.radii[:10] == 0).any()
        and (pt.radii[10:15] == 0).all()
        and (pt.radii[15:18] == 0).all()
        and (pt.radii > 0).sum() > 40
    )
    assert torch.equal(pc.radii, pt.radii)
    tol = dict(rtol=1e-10, atol=1e-12) if dtype == torch.float64 else dict(rtol=2e-5, atol=1e-5)
    for k in ("means2d", "conics", "depths", "normals", "points_cam"):
        torch.testing.assert_close(getattr(pc, k), getattr(pt, k), **tol)
    gtol = dict(rtol=1e-9, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-3, atol=1e-3)
    for a, b in zip(gc, gt):
        assert b.abs().sum() > 0
        torch.testing.assert_close(a, b, **gtol)


def test_compiled_rotations_match_autograd_of_the_torch_rotations():
    """The compiled quaternion -> rotation (forward, analytic backward) against autograd
    through the torch form, on quaternions of every length, one below the normalisation's
    clamp (1e-12) among them, with random upstream gradients."""
    from air_embodied.splat.projection import quat_to_rotmat
    from air_embodied.splat.projection_kernel import quat_to_rotmat as compiled

    g = torch.Generator().manual_seed(7)
    q = torch.randn(64, 4, generator=g, dtype=torch.float64) * torch.logspace(-3, 2, 64, dtype=torch.float64)[:, None]
    q[0] = torch.tensor([1e-13, 2e-13, 0.0, -1e-13], dtype=torch.float64)
    w = torch.randn(64, 3, 3, generator=g, dtype=torch.float64)
    outs = []
    for fn in (quat_to_rotmat, compiled):
        leaf = q.clone().requires_grad_()
        R = fn(leaf)
        outs.append((R, torch.autograd.grad((R * w).sum(), leaf)[0]))
    (Rt, gt), (Rc, gc) = outs
    torch.testing.assert_close(Rc, Rt, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gc[1:], gt[1:], rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(gc[0], gt[0], rtol=1e-9, atol=1.0)  # |g| ~ 1e12 below the clamp
    assert gc[0].abs().max() > 1e10
    ortho = Rc[1:] @ Rc[1:].transpose(1, 2)
    torch.testing.assert_close(ortho, torch.eye(3, dtype=torch.float64).expand(63, 3, 3), rtol=0, atol=1e-12)


def _brute_force_composite(means2d, conics, opacities, feats, ids, offsets, width, height, tile):
    """Every tile's whole Gaussian list at every pixel, in list order (the kernel's
    definition without its per-block culling): features, alpha and n_used [H,W]."""
    import numpy as np

    from air_embodied.splat.kernel import ALPHA_MAX, ALPHA_MIN, T_MIN

    tiles_x = (width + tile - 1) // tile
    out = np.zeros((height, width, feats.shape[1]))
    alpha_out = np.zeros((height, width))
    used = np.zeros((height, width), int)
    for py in range(height):
        for px in range(width):
            t = (py // tile) * tiles_x + px // tile
            T = 1.0
            for k, g in enumerate(ids[offsets[t] : offsets[t + 1]]):
                dx, dy = means2d[g, 0] - (px + 0.5), means2d[g, 1] - (py + 0.5)
                a, b, c = conics[g]
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                if sigma < 0 or opacities[g] <= 0:
                    continue
                alpha = min(ALPHA_MAX, opacities[g] * np.exp(-sigma))
                if alpha < ALPHA_MIN:
                    continue
                if T * (1 - alpha) < T_MIN:
                    break
                out[py, px] += alpha * T * feats[g]
                T *= 1 - alpha
                used[py, px] = k + 1
            alpha_out[py, px] = 1 - T
    return out, alpha_out, used


def test_the_kernel_s_exp_is_within_an_ulp_of_the_correctly_rounded_float32():
    import numba
    import numpy as np

    from air_embodied.splat.kernel import EXP_S_MAX, _exp_neg

    @numba.njit
    def many(s):
        out = np.empty(s.shape[0], np.float32)
        for i in range(s.shape[0]):
            out[i] = _exp_neg(s[i])
        return out

    # every sigma a hit can have: 0 <= sigma <= log(255) + 1e-3 (opacity <= 1)
    s = np.linspace(0.0, 5.6, 400001).astype(np.float32)
    got = many(s)
    ref = np.exp(-s.astype(np.float64)).astype(np.float32)
    ulps = np.abs(got.view(np.int32).astype(np.int64) - ref.view(np.int32).astype(np.int64))
    assert ulps.max() <= 1 and (ulps == 0).mean() > 0.99
    assert (np.diff(got) <= 0).all()  # monotone, as exp is
    far = many(np.array([EXP_S_MAX, 50.0, 1e30], np.float32))  # beyond its range: exp(-EXP_S_MAX), never growing
    # 2 ulps at s = 8
    assert far[0] == far[1] == far[2] and abs(far[0] - math.exp(-EXP_S_MAX)) <= 4 * np.spacing(far[0])


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_footprint_culling_keeps_every_contribution(dtype):
    """The kernel visits only each Gaussian's footprint (its cutoff ellipse's bounding box,
    and per row the span the ellipse crosses): crafted Gaussians that stress it (needles
    across tile borders, a huge one, a non-positive-definite conic, zero opacity, partial
    tiles) composite as a walk of the tile's whole list at every pixel does, and the
    gradients with respect to the features sum what that walk's weights say. In float32
    too, where the span must hold every pixel that the rounded test lets through: the
    reference walks in float64 on the same float32 inputs."""
    import numpy as np

    from air_embodied.splat.binning import bin_gaussians
    from air_embodied.splat.kernel import composite_backward, composite_forward

    rng = np.random.default_rng(0)
    width, height = 37, 29  # partial tiles and blocks at both edges
    n = 100
    means = rng.uniform([-4, -4], [width + 4, height + 4], (n, 2))
    ang = rng.uniform(0, np.pi, n)
    s1, s2 = rng.uniform(0.3, 3.0, n), rng.uniform(0.3, 3.0, n)
    s1[:40] = 25.0  # needles: long along one axis,
    s2[:40] = 0.35  # thinner than a pixel across
    s1[40:43] = 60.0  # larger than the image
    s2[40:43] = 40.0
    R = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    cov = R @ (np.eye(2)[None] * np.stack([s1**2, s2**2], -1)[:, None, :]) @ R.transpose(0, 2, 1)
    inv = np.linalg.inv(cov)
    conics = np.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    conics[43] = [0.5, 1.0, 0.5]  # not positive definite
    opac = rng.uniform(0.05, 0.9, n)
    opac[40:43] = 0.02
    opac[44] = 0.0
    feats = rng.uniform(0, 1, (n, 5))
    radii = np.full((n, 2), 64)  # every Gaussian in every tile: the footprints do all the culling
    bins = bin_gaussians(means, rng.uniform(1, 2, n), radii, width, height)
    means, conics, opac, feats = (x.astype(dtype).astype(np.float64) for x in (means, conics, opac, feats))
    args = [x.astype(dtype) for x in (means, conics, opac, feats)] + [
        bins.offsets,
        bins.gaussian_ids,
        width,
        height,
        bins.tiles_x,
        bins.tile_size,
    ]
    f, a, used = composite_forward(*args)
    f_ref, a_ref, used_ref = _brute_force_composite(
        means, conics, opac, feats, bins.gaussian_ids, bins.offsets, width, height, bins.tile_size
    )
    assert (a_ref > 0.5).mean() > 0.2 and (a_ref < 0.2).mean() > 0.1  # a scene with both full and nearly empty pixels
    tol = dict(rtol=1e-10, atol=1e-12) if dtype == "float64" else dict(rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(f, f_ref, **tol)
    np.testing.assert_allclose(a, a_ref, **tol)
    np.testing.assert_array_equal(used, used_ref)
    g_feat = rng.normal(size=(height, width, 5)).astype(dtype)
    _, _, _, g_f = composite_backward(*args, a, used, g_feat, np.zeros((height, width), dtype))
    # d(sum g . pixel)/d f_g = sum over pixels of weight_g(pixel) g(pixel): one-hot features read the weights
    eye = np.eye(n)
    w_ref = _brute_force_composite(
        means, conics, opac, eye, bins.gaussian_ids, bins.offsets, width, height, bins.tile_size
    )[0]
    tol = dict(rtol=1e-9, atol=1e-11) if dtype == "float64" else dict(rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(g_f, np.einsum("hwn,hwk->nk", w_ref, g_feat.astype(np.float64)), **tol)
    # the forward's record of its pairs: each list entry's pixels are those where the walk
    # gave its Gaussian a weight, and the backward that takes them gives the same bits
    f_r, a_r, used_r, rec = composite_forward(*args, record=True)
    assert np.array_equal(f_r, f) and np.array_equal(a_r, a) and np.array_equal(used_r, used)
    tile = bins.tile_size
    for t in range(len(bins.offsets) - 1):
        x0, y0 = (t % bins.tiles_x) * tile, (t // bins.tiles_x) * tile
        for e in range(bins.offsets[t], bins.offsets[t + 1]):
            got = sorted(int(p) for p in rec.rec_p[rec.ent_lo[e] : rec.ent_hi[e]])
            w_tile = w_ref[y0 : y0 + tile, x0 : x0 + tile, bins.gaussian_ids[e]]
            want = sorted(int(j * tile + i) for j, i in zip(*np.nonzero(w_tile > 0)))
            assert got == want, (t, e)
    for g_rec, g_again in zip(
        composite_backward(*args, a, used, g_feat, np.ones((height, width), dtype), rec),
        composite_backward(*args, a, used, g_feat, np.ones((height, width), dtype)),
    ):
        assert np.array_equal(g_rec, g_again)


def test_the_depth_sort_is_numpy_s_stable_argsort():
    """``binning.stable_argsort`` (a radix sort) gives numpy's stable argsort permutation:
    ties in index order, 0.0 and -0.0 equal, infinities at the ends, NaNs last; on float32
    depths widened to float64 (the binning's input, low bytes all zero), huge and tiny
    magnitudes, and empty or single inputs."""
    import numpy as np

    from air_embodied.splat.binning import stable_argsort

    rng = np.random.default_rng(1)
    cases = [
        np.zeros(0),
        np.array([3.0]),
        np.array([-0.0, 0.0, -0.0, 0.0]),
        np.array([np.nan, 1.0, np.nan, -np.inf, np.inf, -1.0]),
    ]
    for trial in range(60):
        n = int(rng.integers(2, 2000))
        x = rng.normal(size=n) * 10.0 ** rng.uniform(-30, 30)
        x[rng.integers(0, n, n // 3)] = x[rng.integers(0, n, n // 3)]  # ties
        x[rng.integers(0, n, 3)] = (0.0, -0.0, np.inf)
        if trial % 3 == 0:
            x[rng.integers(0, n, 4)] = np.nan
        if trial % 4 == 0:
            x = x.astype(np.float32).astype(np.float64)
        if trial % 5 == 0:
            x = np.round(x / np.abs(x[0]), 1)  # many equal keys
        cases.append(x)
    for x in cases:
        np.testing.assert_array_equal(stable_argsort(x), np.argsort(x, kind="stable"))


def test_small_work_runs_on_the_calling_thread_with_the_same_result(two_numba_threads):
    """``serial_below``: one numba thread inside the block for small work, the caller's
    count again afterwards (also after an exception), and a per-Gaussian kernel gives the
    same bits either way."""
    import numba
    import numpy as np

    from air_embodied.splat import sh_kernel
    from air_embodied.splat.threads import serial_below

    before = numba.get_num_threads()
    assert before == 2  # conftest
    with serial_below(10, 100):
        assert numba.get_num_threads() == 1
    with serial_below(100, 100):
        assert numba.get_num_threads() == 2
    with pytest.raises(RuntimeError), serial_below(1, 100):
        raise RuntimeError("inside")
    assert numba.get_num_threads() == before
    g = torch.Generator().manual_seed(1)
    c, d = torch.randn(20_000, 16, 3, generator=g), torch.randn(20_000, 3, generator=g)
    nb = 16
    parallel = sh_kernel.sh_forward(nb, c.numpy(), d.numpy())
    with serial_below(0, 1):
        serial = sh_kernel.sh_forward(nb, c.numpy(), d.numpy())
    assert np.array_equal(parallel, serial)


@pytest.mark.slow
def test_parallel_kernels_run_no_parallel_regions_but_their_prange_loops():
    """numba turns each np.zeros and array expression inside a ``parallel=True`` function
    into a parallel region of its own, and with passive OpenMP waiting every region wakes
    the sleeping thread (the forward had eight; two threads were slower than one on an
    episode's model, BENCHMARKS.md). Each parallel kernel of training, compiled afresh for
    the signature it ran with, has as many top-level parfors as its source has prange
    loops."""
    import inspect

    import numba
    import numpy as np
    from numba.parfors.parfor import Parfor

    from air_embodied.splat import kernel, projection_kernel, sh_kernel, ssim_kernel
    from air_embodied.splat.binning import bin_gaussians

    # a call from Python records a kernel's signature (one from compiled code does not)
    params = [p.float().requires_grad_(True) for p in random_gaussians(300, seed=3)]
    viewmats, Ks = _cams(1, torch.float32)
    _loss(_render("cpu", params, viewmats, Ks), [1.0, 1.0, 1.0, 1.0]).backward()  # the projection, the backward
    rng = np.random.default_rng(0)
    m2d = rng.uniform(0, 32, (50, 2)).astype(np.float32)
    con = np.tile(np.array([[0.2, 0.0, 0.2]], np.float32), (50, 1))
    b = bin_gaussians(m2d.astype(np.float64), rng.random(50), np.full((50, 2), 6), 32, 32)
    op = np.full(50, 0.5, np.float32)
    kernel._forward.py_func(
        m2d,
        con,
        op,
        rng.random((50, 4), dtype=np.float32),
        b.offsets,
        b.gaussian_ids,
        32,
        32,
        b.tiles_x,
        b.tile_size,
        2,
        True,
        *kernel.footprint_boxes(m2d, con, op, 32, 32),
    )
    x, y = rng.random((1, 24, 24, 3), np.float32), rng.random((1, 24, 24, 3), np.float32)
    coeffs, dirs = rng.random((40, 4, 3), np.float32), rng.random((40, 3), np.float32)
    sh_kernel.sh_backward(4, coeffs, dirs, sh_kernel.sh_forward(4, coeffs, dirs))
    window = np.full(5, 0.2, np.float32)
    ssim_kernel.ssim_value_grad(x, y, window, True)
    ssim_kernel._blur(np.ascontiguousarray(x[0].transpose(2, 0, 1)), window)
    checked = {}
    for mod in (kernel, projection_kernel, sh_kernel, ssim_kernel):
        for name, disp in vars(mod).items():
            if not isinstance(disp, numba.core.registry.CPUDispatcher) or not disp.targetoptions.get("parallel"):
                continue
            assert disp.signatures, f"{mod.__name__}.{name} did not run"
            opts = {k: v for k, v in disp.targetoptions.items() if k not in ("cache", "nopython")}
            fresh = numba.njit(**opts)(disp.py_func)
            fresh.compile(disp.signatures[0])
            diag = fresh.overloads[disp.signatures[0]].metadata["parfor_diagnostics"]
            # nested ones run serially
            top = sum(isinstance(st, Parfor) for blk in diag.func_ir.blocks.values() for st in blk.body)
            checked[f"{mod.__name__}.{name}"] = (top, inspect.getsource(disp.py_func).count("prange("))
    assert {
        "air_embodied.splat.kernel._forward_tiles",
        "air_embodied.splat.kernel._backward_tiles",
        "air_embodied.splat.projection_kernel.project_backward",
        "air_embodied.splat.ssim_kernel._ssim_sum",
    } <= checked.keys()
    extra = {k: v for k, v in checked.items() if v[0] != v[1]}
    assert not extra, f"parallel regions (parfors, prange loops): {extra}"


def test_the_forward_writes_every_pixel_and_entry_of_its_uninitialised_outputs():
    """The forward's outputs and the entries' ranges are np.empty, each tile writing all of
    its own on its thread (BENCHMARKS.md): tiles without Gaussians, partial tiles and the
    entries a walk skips must still come out zero. A dense render just before leaves its
    freed blocks to the allocator, so that garbage would show."""
    import numpy as np

    from air_embodied.splat.binning import bin_gaussians
    from air_embodied.splat.kernel import composite_forward

    rng = np.random.default_rng(5)
    w, h, k = 72, 40, 5  # 5 x 3 tiles of 16 px, the last column and row partial

    def scene(m2d, radius):
        n = m2d.shape[0]
        b = bin_gaussians(m2d.astype(np.float64), rng.random(n), np.full((n, 2), radius), w, h)
        con = np.tile(np.array([[0.5, 0.0, 0.5]], np.float32), (n, 1))  # alpha >= 1/255 within 4.7 px
        return (
            m2d,
            con,
            np.full(n, 0.9, np.float32),
            rng.random((n, k), dtype=np.float32),
            b.offsets,
            b.gaussian_ids,
            w,
            h,
            b.tiles_x,
            b.tile_size,
        )

    # A in tile 0; B binned 8 px wide, so it is listed in tile 2 (x >= 32), which its
    # footprint (x <= 30.7) never reaches: that entry is skipped
    sparse = scene(np.array([[4.0, 4.0], [26.0, 8.0]], np.float32), 8)
    offsets = sparse[4]
    assert offsets[3] - offsets[2] == 1
    for _ in range(3):
        dense = composite_forward(*scene(rng.uniform(0, [w, h], (400, 2)).astype(np.float32), 8), record=True)
        assert (dense[1] > 0).mean() > 0.9
        del dense
        out_f, out_a, used, c = composite_forward(*sparse, record=True)
        assert np.isfinite(out_f).all() and np.isfinite(out_a).all()
        for a in (out_f, out_a, used):
            assert (a[16:] == 0).all() and (a[:, 32:] == 0).all() and (a[:, 9:21] == 0).all()
        assert out_a[4, 4] > 0.5 and used[4, 4] > 0 and out_a[8, 26] > 0.5 and used[8, 26] > 0
        lens = c.ent_hi - c.ent_lo
        assert (lens >= 0).all() and c.ent_lo.min() >= 0 and c.ent_hi.max() <= c.rec_p.shape[0]
        assert lens.sum() == (out_a > 0).sum()  # A and B do not overlap: a pair per lit pixel
        assert lens[offsets[2]] == 0


def test_bins_cut_to_the_footprint_boxes_drop_only_entries_no_pixel_of_their_tile_takes():
    """``bin_gaussians`` with the kernel's ``footprint_boxes``: each tile's list is the
    radii-only list without the Gaussians whose alpha stays below 1/255 at every pixel
    centre of the tile (checked in float64 at each pixel, not by the boxes), in the same
    order; low opacities cut their 3.33-sigma radii short, so there are many. Renders,
    recorded pairs and gradients are the same bits with either list, and the reference
    composites the same to float32 rounding."""
    import numpy as np

    from air_embodied.splat.binning import bin_gaussians
    from air_embodied.splat.kernel import ALPHA_MIN, composite_backward, composite_forward, footprint_boxes
    from air_embodied.splat.reference import composite_reference

    rng = np.random.default_rng(11)
    w, h, n, k = 70, 45, 300, 5  # partial tiles at both edges
    m2d = rng.uniform([-10, -10], [w + 10, h + 10], (n, 2)).astype(np.float32)
    ang = rng.uniform(0, np.pi, n)
    sd = rng.uniform(0.5, 6.0, (n, 2))
    R = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    cov = R @ (np.eye(2)[None] * (sd**2)[:, None, :]) @ R.transpose(0, 2, 1)
    inv = np.linalg.inv(cov)
    con = np.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1).astype(np.float32)
    op = rng.uniform(0.005, 0.95, n).astype(np.float32)
    op[:5] = 0.0
    # 3.33 sigma, as the projection's
    radii = np.ceil(3.33 * np.sqrt(np.linalg.eigvalsh(cov)[:, 1]))[:, None].repeat(2, 1).astype(np.int64)
    feats = rng.random((n, k), dtype=np.float32)
    depth = rng.uniform(1, 2, n)
    loose = bin_gaussians(m2d.astype(np.float64), depth, radii, w, h)
    fp = footprint_boxes(m2d, con, op, w, h)
    tight = bin_gaussians(m2d.astype(np.float64), depth, radii, w, h, footprints=fp)
    assert tight.footprints is fp and loose.footprints is None
    with pytest.raises(ValueError, match="footprints"):
        bin_gaussians(m2d.astype(np.float64), depth, radii, w, h, footprints=(fp[0][:-1], fp[1][:-1]))
    tile = loose.tile_size
    dropped = 0
    for t in range(len(loose.offsets) - 1):
        full = list(loose.gaussian_ids[loose.offsets[t] : loose.offsets[t + 1]])
        cut = list(tight.gaussian_ids[tight.offsets[t] : tight.offsets[t + 1]])
        rest = iter(full)
        assert all(g in rest for g in cut), t  # a subsequence: the same order
        x0, y0 = (t % loose.tiles_x) * tile, (t // loose.tiles_x) * tile
        px, py = np.meshgrid(np.arange(x0, min(x0 + tile, w)) + 0.5, np.arange(y0, min(y0 + tile, h)) + 0.5)
        for g in set(full) - set(cut):
            m, c = m2d[g].astype(np.float64), con[g].astype(np.float64)
            dx, dy = m[0] - px, m[1] - py
            sigma = 0.5 * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy
            assert (op[g] * np.exp(-sigma) < ALPHA_MIN).all(), (t, g)
            dropped += 1
    assert dropped > 0.15 * len(loose.gaussian_ids)

    def args(b):
        return m2d, con, op, feats, b.offsets, b.gaussian_ids, w, h, b.tiles_x, b.tile_size

    f0, a0, u0, c0 = composite_forward(*args(loose), record=True)
    f1, a1, u1, c1 = composite_forward(*args(tight), record=True, footprints=fp)
    with pytest.raises(ValueError, match="footprints"):  # another model's boxes would index past the arrays
        composite_forward(*args(tight), footprints=(fp[0][:-1], fp[1][:-1]))
    assert (a0 > 0.5).mean() > 0.2 and np.array_equal(f0, f1) and np.array_equal(a0, a1)
    pairs = [
        [
            (c.rec_p[c.ent_lo[e] : c.ent_hi[e]].tolist(), c.rec_g[c.ent_lo[e] : c.ent_hi[e]].tolist())
            for e in range(len(b.gaussian_ids))
            if c.ent_hi[e] > c.ent_lo[e]
        ]
        for b, c in ((loose, c0), (tight, c1))
    ]
    assert pairs[0] == pairs[1]
    g_feat, g_alpha = rng.normal(size=(h, w, k)).astype(np.float32), rng.normal(size=(h, w)).astype(np.float32)
    for x, y in zip(
        composite_backward(*args(loose), a0, u0, g_feat, g_alpha, c0),
        composite_backward(*args(tight), a1, u1, g_feat, g_alpha, c1),
    ):
        assert np.array_equal(x, y)
    ref = [composite_reference(*(torch.from_numpy(a) for a in (m2d, con, op, feats)), b, w, h) for b in (loose, tight)]
    for x, y in zip(*ref):  # its vectorised walk rounds with the list's length
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)


_FRESH_BACKWARD = """
import numpy as np
from air_embodied.splat.binning import bin_gaussians
from air_embodied.splat.kernel import _backward_tiles, composite_backward, composite_forward
rng = np.random.default_rng(0)
n = 50
m2d = rng.uniform(0, 32, (n, 2)).astype(np.float32)
con = np.tile(np.array([[0.2, 0.0, 0.2]], np.float32), (n, 1))
op = np.full(n, 0.5, np.float32)
f = rng.random((n, 4), dtype=np.float32)
b = bin_gaussians(m2d.astype(np.float64), rng.random(n), np.full((n, 2), 6), 32, 32)
_, a, used = composite_forward(m2d, con, op, f, b.offsets, b.gaussian_ids, 32, 32, b.tiles_x, b.tile_size)
g_rgba, g_depth = np.ones((32, 32, 4), np.float32), np.ones((32, 32), np.float32)
composite_backward(m2d, con, op, f, b.offsets, b.gaussian_ids, 32, 32, b.tiles_x, b.tile_size, a, used, g_rgba, g_depth)
print(sum(_backward_tiles.stats.cache_misses.values()))
"""


@pytest.mark.slow
def test_a_fresh_process_loads_the_backward_kernel_from_numba_s_cache():
    """The backward kernel compiles once per machine, not once per process: it used to take
    the gradient sink as a function argument, which numba keys by the function's address,
    so every new process (every bench worker, every episode) compiled it again (~4 s) and
    could fail to save it."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_NUM_THREADS="2")
    for _ in range(2):  # the first may fill a cold cache; the second must find it
        out = subprocess.run(
            [sys.executable, "-c", _FRESH_BACKWARD], env=env, capture_output=True, text=True, check=True
        )
    assert out.stdout.strip() == "0", out.stdout + out.stderr
