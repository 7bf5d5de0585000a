"""The gsplat (CUDA) backend agrees with our CPU backend. Skipped without CUDA + gsplat."""

from __future__ import annotations

import pytest
import torch
from helpers import intrinsics, look_at, random_gaussians

from air_embodied.splat import gsplat_available, rasterization

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not gsplat_available(), reason="needs an NVIDIA GPU and gsplat")]

W, H = 64, 48


@pytest.mark.parametrize("case", ["plain", "saturated", "sh3"])
def test_gsplat_matches_cpu_backend_outputs_and_gradients(case):
    params = list(random_gaussians(500, seed=0, dtype=torch.float32))
    sh_degree = None
    if case == "saturated":  # opacities near 1: both backends clamp alpha at 0.999
        params[3] = torch.full_like(params[3], 0.9995)
    if case == "sh3":
        params[4] = torch.randn(500, 16, 3, generator=torch.Generator().manual_seed(1)) * 0.3
        sh_degree = 3
    feats = torch.rand(500, 4)
    vm = torch.stack([torch.linalg.inv(look_at(e, dtype=torch.float32)) for e in [(0, -1.2, 0.4), (1.0, 0.5, 0.3)]])
    Ks = torch.stack([intrinsics(W, H, 60, dtype=torch.float32)] * 2)
    bg = torch.tensor([[0.2, 0.3, 0.4], [1.0, 1.0, 1.0]])
    res = {}
    for backend, dev in (("cpu", "cpu"), ("gsplat", "cuda")):
        leaves = [p.clone().to(dev).requires_grad_() for p in params] + [feats.clone().to(dev).requires_grad_()]
        out = rasterization(
            *leaves[:5],
            vm.to(dev),
            Ks.to(dev),
            W,
            H,
            sh_degree=sh_degree,
            features=leaves[5],
            backgrounds=bg.to(dev),
            backend=backend,
        )
        loss = out.colors.square().sum() + out.depths.sum() + out.normals.sum() + out.features.sum() + out.alphas.sum()
        grads = torch.autograd.grad(loss, leaves)
        res[backend] = (
            [t.detach().cpu() for t in (out.colors, out.alphas, out.depths, out.normals, out.features)],
            [g.cpu() for g in grads],
        )
    for a, b in zip(res["cpu"][0], res["gsplat"][0]):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=2e-3)
    for a, b in zip(res["cpu"][1], res["gsplat"][1]):
        torch.testing.assert_close(a, b, rtol=1e-2, atol=1e-3)


def test_hutchinson_on_gsplat_estimates_the_cpu_exact_fisher_diagonal():
    from air_embodied.splat.fisher import fisher_diagonal
    from air_embodied.splat.gaussians import Gaussians
    from air_embodied.splat.sh import rgb_to_sh0

    means, quats, scales, opac, colors = random_gaussians(300, seed=2, dtype=torch.float32)
    g = Gaussians(
        means=means,
        quats=quats,
        scales=torch.log(scales),
        opacities=torch.logit(opac.clamp(1e-3, 1 - 1e-3)),
        sh0=rgb_to_sh0(colors)[:, None, :],
        shN=torch.zeros(300, 0, 3),
    )
    vm = torch.linalg.inv(look_at((0, -1.2, 0.4), dtype=torch.float32))
    K = intrinsics(W, H, 60, dtype=torch.float32)
    exact = fisher_diagonal(g, vm, K, W, H, params=("means", "sh0"), method="exact")
    est = fisher_diagonal(g.to("cuda"), vm, K, W, H, params=("means", "sh0"), method="hutchinson", n_samples=2000)
    for k in ("means", "sh0"):
        e, h = exact[k], est[k].cpu()
        big = e > 0.05 * e.max()
        rel = ((h[big] - e[big]) / e[big]).abs()
        assert float(rel.median()) < 0.05, (k, float(rel.median()))  # sqrt(2/2000) = 3% at most per entry
