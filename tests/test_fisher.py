"""The Fisher diagonal against a brute-force diag(J^T J) from autograd on a tiny scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from air_embodied.splat.fisher import fisher_diagonal
from air_embodied.splat.gaussians import PARAM_NAMES, Gaussians
from air_embodied.splat.rasterize import rasterization
from air_embodied.world.camera import look_at

W, H = 14, 12
K = np.array([[16.0, 0, 7.0], [0, 16.0, 6.0], [0, 0, 1]])
BG = (0.9, 0.4, 0.1)


def _scene(seed=0, n=7) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    return Gaussians(
        means=(torch.rand(n, 3, generator=g, dtype=d) - 0.5) * 0.12,
        quats=torch.randn(n, 4, generator=g, dtype=d),
        scales=torch.log(torch.rand(n, 3, generator=g, dtype=d) * 0.02 + 0.01),
        # one nearly opaque Gaussian so that the alpha clamp and the background term matter
        opacities=torch.cat([torch.tensor([6.5], dtype=d), torch.randn(n - 1, generator=g, dtype=d)]),
        sh0=torch.randn(n, 1, 3, generator=g, dtype=d) * 0.5,
        shN=torch.randn(n, 3, 3, generator=g, dtype=d) * 0.2,  # SH degree 1: colour depends on the mean
    )


def _brute_force(g: Gaussians, vm: np.ndarray, activated: bool) -> dict[str, torch.Tensor]:
    """diag(J^T J) with J = d(sum_c I_pc)/d(params) [H*W, P], each column by autograd on the
    pure-torch reference rasterizer."""
    vm_t = torch.tensor(vm)[None]
    K_t = torch.tensor(K)[None]
    names = list(PARAM_NAMES)
    base = {k: getattr(g, k).detach().clone() for k in names}
    if activated:
        base["scales"] = torch.exp(base["scales"])
        base["opacities"] = torch.sigmoid(base["opacities"])

    def image(*xs):
        p = dict(zip(names, xs))
        s = p["scales"] if activated else torch.exp(p["scales"])
        o = p["opacities"] if activated else torch.sigmoid(p["opacities"])
        out = rasterization(
            p["means"],
            p["quats"],
            s,
            o,
            torch.cat([p["sh0"], p["shN"]], 1),
            vm_t,
            K_t,
            W,
            H,
            sh_degree=1,
            backgrounds=torch.tensor([BG], dtype=torch.float64),
            render_depth=False,
            render_normals=False,
            backend="torch",
        )
        return out.colors.sum(-1).reshape(-1)  # [H*W]: channels summed, as FisherRF

    J = torch.autograd.functional.jacobian(image, tuple(base[k] for k in names))
    return {k: (j.reshape(H * W, *base[k].shape) ** 2).sum(0) for k, j in zip(names, J)}


@pytest.fixture(scope="module")
def view():
    return np.linalg.inv(look_at([0.05, -0.12, 0.2], [0.0, 0.0, 0.0]))


@pytest.mark.slow
def test_exact_diagonal_equals_brute_force_jtj(view):
    g = _scene()
    ref = _brute_force(g, view, activated=False)
    got = fisher_diagonal(g, view, K, W, H, params=PARAM_NAMES, background=BG, method="exact")
    for k in PARAM_NAMES:
        assert ref[k].abs().max() > 0, k  # every parameter is seen by the view
        torch.testing.assert_close(got[k], ref[k], rtol=1e-10, atol=1e-12 * float(ref[k].abs().max()), msg=k)


@pytest.mark.slow
def test_fisherrf_activation_multiplies_the_activated_square_once(view):
    g = _scene(seed=1)
    act = _brute_force(g, view, activated=True)
    got = fisher_diagonal(
        g, view, K, W, H, params=("scales", "opacities"), background=BG, method="exact", activation="fisherrf"
    )
    s = torch.exp(g.scales)
    o = torch.sigmoid(g.opacities)
    torch.testing.assert_close(got["scales"], act["scales"] * s, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(got["opacities"], act["opacities"] * o * (1 - o), rtol=1e-10, atol=1e-14)


@pytest.mark.slow
def test_hutchinson_estimates_the_same_diagonal(view):
    g = _scene(seed=2)
    exact = fisher_diagonal(g, view, K, W, H, params=("means", "sh0"), background=BG, method="exact")
    gen = torch.Generator().manual_seed(0)
    est = fisher_diagonal(
        g, view, K, W, H, params=("means", "sh0"), background=BG, method="hutchinson", n_samples=4000, generator=gen
    )
    for k in ("means", "sh0"):
        big = exact[k] > 0.05 * exact[k].max()
        rel = (est[k][big] - exact[k][big]).abs() / exact[k][big]
        # 4000 probes: relative std <= sqrt(2/4000) = 2.2%; 5 sigma over a few dozen entries
        assert float(rel.max()) < 0.12, (k, float(rel.max()))
        assert abs(float(rel.mean())) < 0.05


def test_gaussians_the_view_does_not_render_get_zero(view):
    g = _scene(seed=3)
    g.means[0] = torch.tensor(np.linalg.inv(view)[:3, 3] - 0.05 * np.linalg.inv(view)[:3, 2])  # behind the camera
    got = fisher_diagonal(g, view, K, W, H, params=("means", "opacities"), background=BG)
    assert float(got["means"][0].abs().max()) == 0.0 and float(got["opacities"][0]) == 0.0
    assert float(got["opacities"][1:].max()) > 0


def test_bad_arguments_are_refused(view):
    g = _scene()
    with pytest.raises(ValueError, match="unknown Fisher parameters"):
        fisher_diagonal(g, view, K, W, H, params=("xyz",))
    with pytest.raises(ValueError, match="n_samples"):
        fisher_diagonal(g, view, K, W, H, method="hutchinson", n_samples=0)
