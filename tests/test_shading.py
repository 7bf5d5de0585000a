"""World shading (splat/shading.py): the factor multiplies the colour exactly through the SH
coefficients, and a model trained on views of an object seen in two poses under a fixed
light reproduces the first pose's renders better with shading than with plain colours."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import intrinsics, look_at

from air_embodied.geometry import axis_angle
from air_embodied.splat.gaussians import Gaussians, rotmat_to_quat
from air_embodied.splat.rasterize import rasterization
from air_embodied.splat.sh import C0, eval_sh
from air_embodied.splat.shading import gaussian_normals, normal_basis, shade_sh, shading_factor
from air_embodied.splat.trainer import TrainConfig, Trainer, View


def test_scaled_coefficients_scale_the_colour_exactly():
    g = torch.Generator().manual_seed(0)
    coeffs = torch.randn(50, 4, 3, generator=g, dtype=torch.float64) * 0.5
    dirs = torch.randn(50, 3, generator=g, dtype=torch.float64)
    S = torch.rand(50, generator=g, dtype=torch.float64) * 2 + 0.05
    colour = lambda c: torch.clamp_min(eval_sh(1, c, dirs) + 0.5, 0.0)
    assert torch.allclose(colour(shade_sh(coeffs, S)), S[:, None] * colour(coeffs), atol=1e-12)


def test_the_normal_is_the_smallest_axis_facing_the_camera_and_the_basis_is_the_sh_one():
    R = torch.as_tensor(axis_angle((1, 1, 0), 0.7))
    q = rotmat_to_quat(R[None])
    n = gaussian_normals(
        torch.zeros(1, 3, dtype=torch.float64),
        q,
        torch.tensor([[0.02, 0.01, 0.001]], dtype=torch.float64),
        torch.tensor([0.0, 0.0, -5.0]),
    )
    axis = R[:, 2]
    assert torch.allclose(n[0], -axis if axis[2] > 0 else axis, atol=1e-6)  # faces the camera at z = -5
    m = torch.nn.functional.normalize(torch.randn(20, 3, dtype=torch.float64), dim=-1)
    b = normal_basis(m, 2)
    # the quadratic terms are degree-2 SH up to constants: orthogonal to the constant over the sphere
    u = torch.nn.functional.normalize(torch.randn(200_000, 3, dtype=torch.float64), dim=-1)
    assert normal_basis(u, 2).mean(0).abs().max() < 0.01
    assert b.shape == (20, 8) and torch.allclose(
        shading_factor(m, torch.zeros(3, dtype=torch.float64), 1), torch.ones(20, dtype=torch.float64)
    )


def _sphere(n=600, r=0.05, seed=0):
    """Flat Gaussians tiling a sphere (normals radial), with a random albedo."""
    rng = np.random.default_rng(seed)
    i = np.arange(n) + 0.5
    phi, th = np.arccos(1 - 2 * i / n), math.pi * (1 + 5**0.5) * i
    p = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    z = torch.as_tensor(p)
    x = torch.nn.functional.normalize(
        torch.linalg.cross(z, torch.tensor([[0.3, 0.5, 0.8]], dtype=torch.float64).expand_as(z)), dim=-1
    )
    y = torch.linalg.cross(z, x)
    quats = rotmat_to_quat(torch.stack([x, y, z], -1))
    scales = torch.tensor([[0.006, 0.006, 0.0005]], dtype=torch.float64).expand(n, 3)
    albedo = torch.as_tensor(rng.uniform(0.3, 0.9, (n, 3)))
    return r * z, quats, scales, albedo


@pytest.mark.slow
def test_a_lambertian_sphere_seen_in_two_poses_is_rendered_better_in_the_first_with_shading():
    """Ground truth: albedo x (0.55 + 0.45 max(0, n_w . l)) with a fixed world light l;
    half the training views with the object as first seen, half after a quarter turn
    about x. Geometry is fixed (learning rates 0): only colours (and the lights) learn."""
    torch.manual_seed(0)
    means, quats, scales, albedo = _sphere()
    light = torch.nn.functional.normalize(torch.tensor([0.3, -0.4, 0.85], dtype=torch.float64), dim=0)
    K = intrinsics(40, 40, 50.0)
    turned = torch.as_tensor(axis_angle((1, 0, 0), math.pi / 2))
    opac = torch.full((len(means),), 0.95, dtype=torch.float64)

    def truth(c2w, R):
        n = gaussian_normals(means, quats, scales, c2w[:3, 3]) @ R.T
        col = albedo * (0.55 + 0.45 * torch.clamp_min(n @ light, 0.0))[:, None]
        out = rasterization(
            means,
            quats,
            scales,
            opac,
            col,
            torch.linalg.inv(c2w)[None],
            K[None],
            40,
            40,
            backgrounds=torch.ones(1, 3, dtype=torch.float64),
            render_normals=False,
        )
        return out.colors[0].float()

    def eye(k, n, elev):
        a = 2 * math.pi * k / n
        return (0.2 * math.cos(a) * math.cos(elev), 0.2 * math.sin(a) * math.cos(elev), 0.2 * math.sin(elev))

    poses = [look_at(eye(k, 8, e)) for e in (0.5, -0.3) for k in range(8)]
    views = [
        View(rgb=truth(c, R), c2w=c, K=K.float(), R_world=R)
        for c in poses
        for R in (torch.eye(3, dtype=torch.float64), turned)
    ]
    test = [look_at(eye(k + 0.5, 6, 0.2)) for k in range(6)]
    errors = {}
    for degree in (0, 1):
        g = Gaussians(
            means.float().clone(),
            quats.float().clone(),
            scales.log().float().clone(),
            torch.logit(opac).float().clone(),
            ((torch.full_like(albedo, 0.6) - 0.5) / C0)[:, None].float(),
            torch.zeros(len(means), 3, 3),
        )
        cfg = TrainConfig(
            lr_means=1e-30,
            lr_means_final=1e-30,
            lr_quats=0,
            lr_scales=0,
            lr_opacities=0,
            lr_sh0=0.01,
            lr_shN=0.0005,
            lr_shading=0.01,
            lambda_dssim=0.0,
            mask_weight=0.0,
            depth_weight=0.0,
            flatten_weight=0.0,
            sh_degree_interval=10_000,
            shading_degree=degree,
        )
        tr = Trainer(g, cfg, scene_scale=0.05)
        tr.add_views(views)
        tr.train(600)
        with torch.no_grad():
            errors[degree] = float(
                np.mean(
                    [
                        (
                            (
                                tr.render(c.float(), K.float(), 40, 40).colors[0]
                                - truth(c, torch.eye(3, dtype=torch.float64))
                            )
                            ** 2
                        ).mean()
                        for c in test
                    ]
                )
            )
    assert errors[1] < 0.5 * errors[0], errors


def test_shading_waits_for_a_view_of_the_object_turned():
    """Views all in the first pose train the same model, to the bit, with world shading on
    or off (the colours hold the shading); a view in another pose turns it on, and a
    checkpoint keeps that."""
    means, quats, scales, albedo = _sphere(n=200)
    K = intrinsics(24, 24, 30.0)
    poses = [look_at((0.2 * math.cos(a), 0.2 * math.sin(a), 0.05)) for a in np.linspace(0, 2 * math.pi, 5)[:-1]]
    first = [View(rgb=torch.full((24, 24, 3), 0.6), c2w=c, K=K.float(), R_world=torch.eye(3)) for c in poses]

    def trainer(degree):
        g = Gaussians(
            means.float().clone(),
            quats.float().clone(),
            scales.log().float().clone(),
            torch.zeros(len(means)),
            ((albedo - 0.5) / C0)[:, None].float(),
            torch.zeros(len(means), 3, 3),
        )
        return Trainer(g, TrainConfig(shading_degree=degree, lr_shading=0.05, seed=0), scene_scale=0.05)

    plain, shaded = trainer(0), trainer(1)
    for tr in (plain, shaded):
        tr.add_views(first)
        tr.train(20)
    assert not shaded.turned
    for a, b in zip(plain.gaussians.params().values(), shaded.gaussians.params().values()):
        assert torch.equal(a, b)
    assert torch.equal(shaded.light, torch.zeros(3))
    turned = torch.as_tensor(axis_angle((1, 0, 0), math.pi / 2), dtype=torch.float32)
    shaded.add_views([View(rgb=torch.full((24, 24, 3), 0.3), c2w=poses[0], K=K.float(), R_world=turned)])
    shaded.train(20)
    assert shaded.turned and shaded.light.abs().max() > 0  # the lights are fitted now
    again = trainer(1)
    again.load_state_dict(shaded.state_dict())
    assert again.turned
