"""Small scene builders shared by tests."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import torch


def benchmark_script(name: str, folder: str = "benchmarks"):
    """The module ``<folder>/<name>.py`` of the checkout (``benchmarks`` or ``tools/perf``),
    loaded from its file (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / folder / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), dtype=torch.float64) -> torch.Tensor:
    """OpenCV camera-to-world [4,4] looking from ``eye`` at ``target``."""
    eye = torch.tensor(eye, dtype=dtype)
    target = torch.tensor(target, dtype=dtype)
    up = torch.tensor(up, dtype=dtype)
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if x.norm() < 1e-8:
        x = torch.linalg.cross(z, torch.tensor([0.0, 1.0, 0.0], dtype=dtype))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    c2w = torch.eye(4, dtype=dtype)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


def intrinsics(width: int, height: int, fov_deg: float = 60.0, dtype=torch.float64) -> torch.Tensor:
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)


def random_gaussians(n: int, seed: int = 0, dtype=torch.float64, spread: float = 0.3, scale: float = 0.05):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * 2 * spread
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * scale + scale * 0.2
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.8 + 0.1
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    return means, quats, scales, opac, colors


def sphere_scene(n: int = 300, radius: float = 0.1, seed: int = 0):
    """Ground-truth Gaussians on a sphere with a smooth colour pattern (SH degree 0)."""
    from air_embodied.splat.gaussians import Gaussians
    from air_embodied.splat.sh import rgb_to_sh0

    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    means = d / d.norm(dim=-1, keepdim=True) * radius
    col = 0.5 + 0.5 * torch.sin(means * 40)
    return Gaussians(
        means=means,
        quats=torch.randn(n, 4, generator=g),
        scales=torch.log(torch.rand(n, 3, generator=g) * 0.02 + 0.01),
        opacities=torch.full((n,), 2.0),
        sh0=rgb_to_sh0(col)[:, None],
        shN=torch.zeros(n, 0, 3),
    )


def ring_cameras(m: int, dist: float = 0.4):
    """m OpenCV c2w poses around the origin at elevations between -10 and 30 degrees."""
    out = []
    for i in range(m):
        phi = 2 * math.pi * i / m
        th = math.radians(60 + 40 * ((i * 7) % 5) / 4)
        eye = (dist * math.sin(th) * math.cos(phi), dist * math.sin(th) * math.sin(phi), dist * math.cos(th))
        out.append(look_at(eye))
    return out


def render_views(gaussians, cams, width: int, height: int, fov_deg: float = 50.0):
    """Render ``View``s (rgb over white, depth where alpha > 0.5, no mask) of a model."""
    from air_embodied.splat import rasterization
    from air_embodied.splat.trainer import View

    K = intrinsics(width, height, fov_deg, dtype=torch.float32)
    a = gaussians.activated()
    views = []
    with torch.no_grad():
        for c2w in cams:
            o = rasterization(
                a["means"],
                a["quats"],
                a["scales"],
                a["opacities"],
                a["colors"],
                torch.linalg.inv(c2w).float()[None],
                K[None],
                width,
                height,
                sh_degree=0,
                backgrounds=torch.ones(1, 3),
            )
            alpha = o.alphas[0, ..., 0]
            views.append(View(rgb=o.colors[0], c2w=c2w, K=K, depth=o.depths[0, ..., 0] * (alpha > 0.5)))
    return views


def perturbed(gt, seed: int = 5):
    """``gt`` with noisy positions (4 mm), colours, scales and rotations, opacities reset."""
    g = torch.Generator().manual_seed(seed)
    p = gt.detach()
    n = len(p)
    p.means = p.means + torch.randn(n, 3, generator=g) * 0.004
    p.sh0 = p.sh0 + torch.randn(n, 1, 3, generator=g) * 0.5
    p.scales = p.scales + torch.randn(n, 3, generator=g) * 0.3
    p.opacities = torch.zeros(n)
    p.quats = p.quats + torch.randn(n, 4, generator=g) * 0.3
    return p


def assert_same_run(a: dict, b: dict, dir_a, dir_b) -> None:
    """Two episodes' metrics, final model and captured poses are identical (timings aside)."""
    import json

    import numpy as np

    from air_embodied.splat.ply import load_ply

    for k in (
        "psnr",
        "ssim",
        "psnr_below",
        "psnr_bottom",
        "chamfer",
        "fscore",
        "completeness_bottom",
        "acr",
        "n_views",
        "registration_error_mm",
        "motion_cost",
    ):
        assert a[k] == b[k], k
    assert [c["psnr"] for c in a["curve"]] == [c["psnr"] for c in b["curve"]]
    pa, pb = load_ply(dir_a / "gaussians.ply"), load_ply(dir_b / "gaussians.ply")
    for k, v in pa.params().items():
        assert torch.equal(v, getattr(pb, k)), k
    fa = json.loads((dir_a / "capture/transforms.json").read_text())["frames"]
    fb = json.loads((dir_b / "capture/transforms.json").read_text())["frames"]
    assert len(fa) == len(fb) and all(
        np.array_equal(x["transform_matrix"], y["transform_matrix"]) for x, y in zip(fa, fb)
    )


def mug_points(n: int, seed: int = 0, r: float = 0.04, h: float = 0.07) -> tuple[np.ndarray, np.ndarray]:
    """Points [N,3] of a round mug standing on z=0 with its axis along z and a handle on
    +x (an arc of a 6 mm tube), and their colours [N,3]: one blue everywhere, so that
    only the handle's place tells its roll."""
    rng = np.random.default_rng(seed)
    m = int(0.85 * n)
    a, z = rng.uniform(0, 2 * math.pi, m), rng.uniform(0, h, m)
    body = np.column_stack([r * np.cos(a), r * np.sin(a), z])
    t, s = rng.uniform(-math.pi / 2, math.pi / 2, n - m), rng.uniform(0, 2 * math.pi, n - m)
    ring = 0.022 + 0.006 * np.cos(s)
    handle = np.column_stack([r + ring * np.cos(t), 0.006 * np.sin(s), h / 2 + ring * np.sin(t)])
    pts = np.concatenate([body, handle])
    return pts, np.tile([0.1, 0.2, 0.8], (len(pts), 1))
