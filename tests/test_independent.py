"""Stages of the splat engine against independent references: spherical harmonics against
scipy's, the EWA projection against a per-Gaussian numpy twin, SSIM against known values."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import intrinsics, look_at, random_gaussians

from air_embodied.splat.losses import ssim
from air_embodied.splat.projection import project, quat_to_rotmat
from air_embodied.splat.sh import eval_sh


def _real_sh_3dgs(l: int, m: int, d: np.ndarray) -> np.ndarray:
    """3DGS's real SH basis from scipy's complex harmonics: the real harmonics with the
    Condon-Shortley phase kept, (-1)^m x the textbook real form, ordered m = -l..l."""
    from scipy.special import sph_harm_y

    theta = np.arccos(np.clip(d[:, 2], -1, 1))  # polar
    phi = np.arctan2(d[:, 1], d[:, 0])  # azimuth
    Y = sph_harm_y(l, abs(m), theta, phi)
    if m < 0:
        real = np.sqrt(2) * (-1) ** m * Y.imag
    elif m == 0:
        real = Y.real
    else:
        real = np.sqrt(2) * (-1) ** m * Y.real
    return (-1) ** m * real


@pytest.mark.parametrize("impl", ["torch", "compiled"])
def test_eval_sh_is_the_real_spherical_harmonics_in_3dgs_order(impl):
    from air_embodied.splat import sh_kernel

    fn = eval_sh if impl == "torch" else sh_kernel.eval_sh
    d = np.random.default_rng(0).normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    eye = torch.eye(16, dtype=torch.float64)[None].expand(40, 16, 16)
    ours = fn(3, eye, torch.as_tensor(d)).numpy()  # column k: basis function k
    k = 0
    for l in range(4):
        for m in range(-l, l + 1):
            np.testing.assert_allclose(ours[:, k], _real_sh_3dgs(l, m, d), atol=1e-12, err_msg=f"l={l} m={m}")
            k += 1


def test_compiled_sh_gradients_against_autograd_and_finite_differences_of_scipy():
    """The compiled SH's analytic backward (coefficients and the unnormalised viewing
    direction) against autograd through the torch form, at every degree, a zero
    direction (the normalisation's clamp) included; and the direction gradient at
    degree 3 against central differences of the scipy basis."""
    from air_embodied.splat import sh_kernel

    g = torch.Generator().manual_seed(11)
    c = torch.randn(30, 16, 2, generator=g, dtype=torch.float64)
    d = torch.randn(30, 3, generator=g, dtype=torch.float64) * torch.logspace(-2, 1, 30, dtype=torch.float64)[:, None]
    d[0] = 0.0
    w = torch.randn(30, 2, generator=g, dtype=torch.float64)
    for degree in range(4):
        got = []
        for fn in (eval_sh, sh_kernel.eval_sh):
            cl, dl = c.clone().requires_grad_(), d.clone().requires_grad_()
            out = fn(degree, cl, dl)
            gc, gd = torch.autograd.grad((out * w).sum(), (cl, dl), allow_unused=True)
            got.append((out.detach(), gc, torch.zeros_like(d) if gd is None else gd))
        for a, b in zip(*got):
            torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12, msg=f"degree {degree}")
        if degree == 3:
            g_dirs = got[1][2].numpy()
    basis = lambda v: np.stack(
        [_real_sh_3dgs(l, m, v / np.linalg.norm(v)[None])[0] for l in range(4) for m in range(-l, l + 1)]
    )
    colour = lambda i, v: float(basis(v) @ c[i].numpy() @ w[i].numpy())
    eps = 1e-6
    for i, j in ((3, 0), (7, 1), (12, 2), (25, 0), (29, 2)):
        vp, vm = d[i].numpy().copy(), d[i].numpy().copy()
        vp[j] += eps
        vm[j] -= eps
        assert g_dirs[i, j] == pytest.approx(
            (colour(i, vp[None]) - colour(i, vm[None])) / (2 * eps), rel=1e-5, abs=1e-8
        )
    assert np.abs(g_dirs).max() > 0.1  # the direction matters at degree 3


def _ewa_twin(means, rotmats, scales, viewmat, K, eps2d=0.3):
    """Per-Gaussian numpy EWA splatting (Zwicker et al.), written independently of
    projection.py: Sigma = R S S^T R^T, Sigma_2d = J W Sigma W^T J^T + eps I."""
    out_mean, out_conic, out_depth = [], [], []
    W, t = viewmat[:3, :3], viewmat[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for mu, R, s in zip(means, rotmats, scales):
        x, y, z = W @ mu + t
        cov = R @ np.diag(s**2) @ R.T
        J = np.array([[fx / z, 0.0, -fx * x / z**2], [0.0, fy / z, -fy * y / z**2]])
        c2 = J @ W @ cov @ W.T @ J.T + eps2d * np.eye(2)
        inv = np.linalg.inv(c2)
        out_mean.append([fx * x / z + cx, fy * y / z + cy])
        out_conic.append([inv[0, 0], inv[0, 1], inv[1, 1]])
        out_depth.append(z)
    return np.array(out_mean), np.array(out_conic), np.array(out_depth)


def test_projection_matches_an_independent_ewa_twin():
    means, quats, scales, _, _ = random_gaussians(50, seed=7, spread=0.08, scale=0.02)
    rot = quat_to_rotmat(quats)
    viewmat = torch.linalg.inv(look_at((0.25, -0.3, 0.2)))  # a rotated, translated camera
    K = intrinsics(64, 48, 60.0)
    pr = project(means, rot, scales, torch.ones(50, dtype=torch.bool), viewmat, K, 64, 48, 0.01, 100.0, 0.3)
    m2, conic, depth = _ewa_twin(means.numpy(), rot.numpy(), scales.numpy(), viewmat.numpy(), K.numpy())
    inside = (pr.radii > 0).all(-1).numpy()
    assert inside.sum() > 40
    np.testing.assert_allclose(pr.means2d.detach().numpy()[inside], m2[inside], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(pr.depths.detach().numpy()[inside], depth[inside], rtol=1e-12)
    np.testing.assert_allclose(pr.conics.detach().numpy()[inside], conic[inside], rtol=1e-6)


def _ssim_twin(x: np.ndarray, y: np.ndarray) -> float:
    """SSIM with scipy.ndimage: 11x11 Gaussian window (sigma 1.5, normalised), zero
    padding, C1 = 0.01^2, C2 = 0.03^2, per channel, mean over pixels and channels."""
    from scipy.ndimage import correlate

    r = np.arange(11) - 5
    g = np.exp(-(r**2) / (2 * 1.5**2))
    win = np.outer(g, g) / np.outer(g, g).sum()
    f = lambda a: correlate(a, win, mode="constant", cval=0.0)
    out = []
    for c in range(x.shape[2]):
        a, b = x[..., c], y[..., c]
        ma, mb = f(a), f(b)
        saa, sbb, sab = f(a * a) - ma**2, f(b * b) - mb**2, f(a * b) - ma * mb
        c1, c2 = 0.01**2, 0.03**2
        out.append(((2 * ma * mb + c1) * (2 * sab + c2)) / ((ma**2 + mb**2 + c1) * (saa + sbb + c2)))
    return float(np.mean(out))


@pytest.mark.slow
def test_ssim_known_values():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(40, 32, 3, generator=g, dtype=torch.float64)
    noisy = (x + 0.1 * torch.randn(40, 32, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    assert float(ssim(x, x)) == pytest.approx(1.0, abs=1e-12)
    for y in (noisy, 1 - x, torch.full_like(x, 0.5)):
        assert float(ssim(x, y)) == pytest.approx(_ssim_twin(x.numpy(), y.numpy()), abs=1e-10)
    # a hand-computed value: two constant images, away from the zero-padded border the
    # structure terms cancel and SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    a, b = np.full((60, 60, 1), 0.2), np.full((60, 60, 1), 0.6)
    inner = (2 * 0.2 * 0.6 + 1e-4) / (0.2**2 + 0.6**2 + 1e-4)
    assert inner == pytest.approx(0.6001, abs=1e-4)
    full = float(ssim(torch.as_tensor(a), torch.as_tensor(b)))
    assert full == pytest.approx(_ssim_twin(a, b), abs=1e-10)
    assert abs(full - inner) < 0.1  # the zero-padded border pulls the mean (measured 0.06)
    assert float(ssim(x, 1 - x)) < 0  # anti-correlated structure


@pytest.mark.slow
def test_ssim_gradient_against_finite_differences_of_the_scipy_twin():
    """The analytic SSIM gradient (to the rendered image) against central differences of
    the independent scipy implementation, and against autograd (the path a reference that
    requires grad takes)."""
    g = torch.Generator().manual_seed(2)
    x = torch.rand(20, 18, 3, generator=g, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(20, 18, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    xr = x.clone().requires_grad_()
    analytic = torch.autograd.grad(ssim(xr, y), xr)[0]
    xa, ya = x.clone().requires_grad_(), y.clone().requires_grad_()
    autograd = torch.autograd.grad(ssim(xa, ya), xa)[0]
    torch.testing.assert_close(analytic, autograd, rtol=1e-9, atol=1e-12)
    eps = 1e-6
    idx = torch.randperm(x.numel(), generator=g)[:12].tolist() + [0, x.numel() - 1]  # corners: the zero padding
    for i in idx:
        xp, xm = x.numpy().copy(), x.numpy().copy()
        xp.reshape(-1)[i] += eps
        xm.reshape(-1)[i] -= eps
        fd = (_ssim_twin(xp, y.numpy()) - _ssim_twin(xm, y.numpy())) / (2 * eps)
        assert analytic.reshape(-1)[i].item() == pytest.approx(fd, rel=1e-5, abs=1e-9), i


def _ssim_against_torch_ops(x, y):
    """The compiled SSIM of x against y [B,H,W,C] float32 and its gradient, checked against
    the torch-op form (``_SSIM``, the path CUDA tensors take) on the whole image; returns
    (value, gradient) of the compiled one."""
    from air_embodied.splat.losses import _SSIM, _gauss_1d

    xr = x.clone().requires_grad_()
    value = ssim(xr, y)
    grad = torch.autograd.grad(value, xr)[0]
    xt = x.clone().requires_grad_()
    ref = _SSIM.apply(xt.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2), _gauss_1d(11, 1.5, torch.float32, "cpu"))
    ref_grad = torch.autograd.grad(ref, xt)[0]
    value, ref = float(value.detach()), float(ref.detach())
    assert value == pytest.approx(ref, abs=2e-6)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-3, atol=1e-9)
    return value, grad


def test_compiled_ssim_matches_the_torch_ops_and_the_scipy_twin_in_float32():
    """The compiled SSIM (CPU tensors) against the torch-op form (``_SSIM``, the path CUDA
    tensors take) on a float32 batch: value and gradient, each image of the batch against
    the scipy twin, and the same bits whatever numba's thread count."""
    import numba

    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 33, 47, 3, generator=g)
    y = (x + 0.15 * torch.randn(2, 33, 47, 3, generator=g)).clamp(0, 1)
    value, grad = _ssim_against_torch_ops(x, y)
    twin = np.mean([_ssim_twin(x[b].double().numpy(), y[b].double().numpy()) for b in range(2)])
    assert value == pytest.approx(twin, abs=2e-6)
    with torch.no_grad():  # the value alone (no gradient computed) is the same number
        assert float(ssim(x, y)) == value
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        xr1 = x.clone().requires_grad_()
        v1 = ssim(xr1, y)
        g1 = torch.autograd.grad(v1, xr1)[0]
    finally:
        numba.set_num_threads(before)
    assert float(v1.detach()) == value and torch.equal(g1, grad)


@pytest.mark.parametrize("patch", [(20, 44, 25, 40), (0, 6, 0, 9), (50, 64, 70, 80), (31, 32, 40, 41)])
def test_compiled_ssim_on_images_that_differ_in_a_patch(patch):
    """The compiled SSIM computes only the crop around the pixels where the images differ
    (widened by twice the window's radius): value and gradient against the torch-op form
    on the whole image, for a patch inside, at a corner, at an edge and one pixel; the
    gradient vanishes beyond 2r = 10 px from the patch."""
    i0, i1, j0, j1 = patch
    g = torch.Generator().manual_seed(5)
    y = torch.rand(1, 64, 80, 3, generator=g)
    x = y.clone()
    x[:, i0:i1, j0:j1] = (x[:, i0:i1, j0:j1] + 0.3 * torch.randn(1, i1 - i0, j1 - j0, 3, generator=g)).clamp(0, 1)
    value, grad = _ssim_against_torch_ops(x, y)
    assert value < 1.0
    far = torch.ones(64, 80, dtype=torch.bool)
    far[max(i0 - 10, 0) : i1 + 10, max(j0 - 10, 0) : j1 + 10] = False
    assert torch.all(grad[0][far] == 0)
    assert torch.any(grad[0][~far] != 0)


def test_compiled_ssim_of_equal_images_is_one_with_no_gradient():
    y = torch.rand(2, 20, 30, 3, generator=torch.Generator().manual_seed(6))
    xr = y.clone().requires_grad_()
    value = ssim(xr, y)
    assert float(value.detach()) == 1.0
    assert torch.all(torch.autograd.grad(value, xr)[0] == 0)
