"""Rigid motions of the model: renders, SH bands of every degree, Adam state."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import intrinsics, look_at, random_gaussians, render_views, sphere_scene

from air_embodied.geometry import axis_angle, make_pose
from air_embodied.splat import rasterization
from air_embodied.splat.gaussians import Gaussians
from air_embodied.splat.ops import rigid_transform, sh_rotation, transform_moments
from air_embodied.splat.sh import eval_sh, num_sh_bases
from air_embodied.splat.trainer import TrainConfig, Trainer

T_MOVE = make_pose(axis_angle((0.3, -0.5, 0.8), 1.1), (0.12, -0.05, 0.3))


def _model(degree: int, n: int = 150, seed: int = 0) -> Gaussians:
    means, quats, scales, opac, _ = random_gaussians(n, seed=seed, dtype=torch.float64, spread=0.1, scale=0.02)
    g = torch.Generator().manual_seed(seed + 1)
    K = num_sh_bases(degree)
    return Gaussians(
        means=means,
        quats=quats,
        scales=torch.log(scales),
        opacities=torch.logit(opac),
        sh0=torch.randn(n, 1, 3, generator=g, dtype=torch.float64) * 0.5,
        shN=torch.randn(n, K - 1, 3, generator=g, dtype=torch.float64) * 0.3,
    )


def _render(g: Gaussians, c2w: torch.Tensor, degree: int, W: int = 48):
    a = g.activated()
    K = intrinsics(W, W, 55.0)
    return rasterization(
        a["means"],
        a["quats"],
        a["scales"],
        a["opacities"],
        a["colors"],
        torch.linalg.inv(c2w)[None],
        K[None],
        W,
        W,
        sh_degree=degree,
        backgrounds=torch.ones(1, 3, dtype=torch.float64),
        render_depth=True,
    ).colors[0]


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_moved_model_from_moved_camera_renders_the_same(degree):
    g = _model(degree)
    moved = rigid_transform(g, T_MOVE)
    T = torch.as_tensor(T_MOVE)
    for eye in [(0.35, 0.1, 0.2), (-0.2, 0.3, -0.25)]:
        c2w = look_at(eye)
        a, b = _render(g, c2w, degree), _render(moved, T @ c2w, degree)
        assert (a - 1).abs().max() > 0.1  # the model is in view
        assert torch.allclose(a, b, atol=1e-6), float((a - b).abs().max())
    if degree:  # the view-dependent part really was rotated: leaving shN alone is wrong
        naive = moved.detach()
        naive.shN = g.shN.clone()
        c2w = look_at((0.35, 0.1, 0.2))
        assert (_render(g, c2w, degree) - _render(naive, T @ c2w, degree)).abs().max() > 1e-3


def test_sh_rotation_matches_rotated_directions_and_is_orthogonal():
    R = T_MOVE[:3, :3]
    D = sh_rotation(R, 3)
    assert np.allclose(D @ D.T, np.eye(16), atol=1e-9)
    c = torch.randn(16, 3, dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    f = eval_sh(3, c.expand(50, 16, 3), d @ torch.as_tensor(R))  # f(R^T d)
    f2 = eval_sh(3, (torch.as_tensor(D) @ c).expand(50, 16, 3), d)
    assert torch.allclose(f, f2, atol=1e-10)


def test_gradients_move_as_the_moments_do():
    """The map applied to Adam's first moments is the one gradients really undergo."""
    g = _model(2, n=60)
    moved = rigid_transform(g, T_MOVE)
    T = torch.as_tensor(T_MOVE)
    c2w = look_at((0.3, 0.15, 0.2))
    target = torch.rand(48, 48, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)

    def grads(model, cam):
        p = Gaussians(**{k: v.detach().clone().requires_grad_(True) for k, v in model.params().items()})
        ((_render(p, cam, 2) - target) ** 2).sum().backward()
        return {k: v.grad for k, v in p.params().items()}

    g0, g1 = grads(g, c2w), grads(moved, T @ c2w)
    for k in ("means", "quats", "shN", "scales", "opacities", "sh0"):
        mapped, _ = transform_moments(k, T_MOVE, 2, g0[k])
        assert torch.allclose(mapped, g1[k], atol=1e-7 * (1 + g1[k].abs().max())), k


def test_trainer_transform_keeps_adam_state_and_trains_on():
    gt = sphere_scene(200)
    cams = [
        look_at((0.4 * math.cos(a), 0.4 * math.sin(a), 0.15)) for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)
    ]
    views = render_views(gt, cams, 40, 40)
    init = gt.detach()
    init.means = init.means + 0.01
    tr = Trainer(init, TrainConfig(densify_every=0, seed=1))
    tr.add_views(views)
    tr.train(30)
    before = {k: {kk: vv.clone() for kk, vv in tr.opt.state[getattr(tr.g, k)].items()} for k in ("means", "quats")}
    # a half turn about z: the moment maps are signed permutations, exact for both moments
    T = make_pose(axis_angle((0, 0, 1), math.pi), (0.1, 0.0, 0.05))
    tr.transform(T)
    st = tr.opt.state[tr.g.means]
    assert torch.allclose(st["exp_avg"], before["means"]["exp_avg"] @ torch.as_tensor(T[:3, :3], dtype=torch.float32).T)
    assert torch.allclose(st["exp_avg_sq"], before["means"]["exp_avg_sq"])  # (x,y) -> (-x,-y): squares unchanged
    assert int(st["step"]) == int(before["means"]["step"])
    # the views in the new frame: training continues and the fit stays as good
    Tt = torch.as_tensor(T)
    for v in views:
        v.c2w = Tt @ v.c2w
    l0 = np.mean([s.loss for s in tr.train(1)])
    stats = tr.train(40)
    assert np.mean([s.loss for s in stats[-10:]]) < l0
