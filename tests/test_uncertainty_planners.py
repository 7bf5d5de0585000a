"""Uncertainty and the NBV planners on situations built by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from air_embodied.episode.planners import make_planner
from air_embodied.planners import PlanContext
from air_embodied.splat.gaussians import Gaussians
from air_embodied.splat.trainer import Trainer, View
from air_embodied.uncertainty import UncertaintyConfig, entropy_map
from air_embodied.world.camera import look_at

K = np.array([[60.0, 0, 32], [0, 60, 32], [0, 0, 1]])


def _gaussians(means, log_scales, logit_opacity, color=(0.5, 0.5, 0.5)):
    n = len(means)
    return Gaussians(
        means=torch.as_tensor(means, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        scales=torch.as_tensor(log_scales, dtype=torch.float32).expand(n, 3).clone(),
        opacities=torch.full((n,), float(logit_opacity)),
        sh0=((torch.tensor(color) - 0.5) / 0.28209479177387814).expand(n, 1, 3).clone(),
        shN=torch.zeros(n, 0, 3),
    )


def _fitted_wall(x=0.03, n=1500, seed=0):
    """A thin opaque layer in the plane x = const, facing +x (the observed side)."""
    g = torch.Generator().manual_seed(seed)
    yz = (torch.rand(n, 2, generator=g) - 0.5) * 0.14
    means = torch.cat([torch.full((n, 1), x), yz], 1)
    return _gaussians(means, torch.log(torch.tensor([0.0005, 0.005, 0.005])), 5.0, color=(0.2, 0.3, 0.8))


def _loose_cloud(center_x=-0.01, n=600, seed=1):
    """Semi-transparent Gaussians spread in depth: never observed, never refined."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * 0.08
    means[:, 0] = means[:, 0] * 0.5 + center_x
    return _gaussians(means, torch.log(torch.tensor([0.004])), -2.0, color=(0.9, 0.3, 0.1))


def _cat(a: Gaussians, b: Gaussians) -> Gaussians:
    return Gaussians(**{k: torch.cat([getattr(a, k), getattr(b, k)]) for k in a.params()})


def test_entropy_is_low_on_a_fitted_surface_and_high_where_unobserved():
    seen = look_at([0.4, 0, 0], [0, 0, 0])
    fitted = entropy_map(_fitted_wall(), seen, K, 64, 64, np.zeros(3), 0.06)
    cloud = entropy_map(_loose_cloud(), seen, K, 64, 64, np.zeros(3), 0.06)
    empty = entropy_map(_fitted_wall(x=5.0), seen, K, 64, 64, np.zeros(3), 0.06)  # nothing near the object
    assert fitted.entropy[fitted.alpha > 0.5].mean() < 0.3
    assert cloud.entropy[cloud.roi & (cloud.alpha > 0.1)].mean() > 1.0
    assert fitted.omega < 0.005
    assert cloud.omega > 10 * max(fitted.omega, 1e-3)
    assert empty.omega == pytest.approx(empty.roi.mean())  # uncovered footprint counts fully


def _context(trainer, candidates):
    return PlanContext(
        candidates=np.stack(candidates),
        available=np.ones(len(candidates), bool),
        trainer=trainer,
        K=K,
        width=64,
        height=64,
        center=np.zeros(3),
        radius=0.06,
        budget_left=3,
        rng=np.random.default_rng(0),
        step=1,
    )


@pytest.mark.parametrize("planner", ["uncertainty", "fisherrf"])
def test_planners_prefer_the_unseen_side_over_a_near_duplicate(planner):
    model = _cat(_fitted_wall(), _loose_cloud())
    tr = Trainer(model)
    # the model was trained from three views of the +x side
    for eye in ([0.4, 0.0, 0.0], [0.37, 0.15, 0.05], [0.37, -0.1, -0.12]):
        tr.add_views(
            [
                View(
                    rgb=torch.zeros(64, 64, 3),
                    c2w=torch.as_tensor(look_at(eye, [0, 0, 0])),
                    K=torch.as_tensor(K, dtype=torch.float32),
                )
            ]
        )
    near_duplicate = look_at([0.39, 0.06, 0.03], [0, 0, 0])
    unseen = look_at([-0.4, 0.02, 0.0], [0, 0, 0])
    p = make_planner(planner)
    ctx = _context(tr, [near_duplicate, unseen])
    choice = p.select(ctx, k=1).actions[0]
    assert choice.candidate == 1, choice


def test_greedy_fisherrf_batch_does_not_repeat_a_view():
    model = _cat(_fitted_wall(), _loose_cloud())
    seen = look_at([0.4, 0.0, 0.0], [0, 0, 0])
    tr = Trainer(model)
    tr.add_views(
        [View(rgb=torch.zeros(64, 64, 3), c2w=torch.as_tensor(seen), K=torch.as_tensor(K, dtype=torch.float32))]
    )
    cands = [
        look_at([-0.4, 0.0, 0.0], [0, 0, 0]),
        look_at([-0.4, 0.01, 0.0], [0, 0, 0]),
        look_at([0.0, 0.4, 0.0], [0, 0, 0]),
    ]
    picks = make_planner("fisherrf").select(_context(tr, cands), k=2).actions
    assert len({a.candidate for a in picks}) == 2
    # greedy: once one of the two near-identical unseen views is taken, its twin is worth
    # less than the distinct side view
    assert {a.candidate for a in picks} != {0, 1}


def test_random_and_uniform_respect_availability():
    model = _fitted_wall()
    tr = Trainer(model)
    tr.add_views(
        [
            View(
                rgb=torch.zeros(64, 64, 3),
                c2w=torch.as_tensor(look_at([0.4, 0, 0], [0, 0, 0])),
                K=torch.as_tensor(K, dtype=torch.float32),
            )
        ]
    )
    cands = [
        look_at([0.4 * np.cos(a), 0.4 * np.sin(a), 0.1], [0, 0, 0])
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ]
    ctx = _context(tr, cands)
    ctx.available[[0, 3]] = False
    for name in ("random", "uniform"):
        p = make_planner(name)
        p.reset(ctx)
        picks = p.select(ctx, k=3).actions
        assert all(ctx.available[a.candidate] for a in picks) and len({a.candidate for a in picks}) == 3
    u = make_planner("uniform")
    u.reset(ctx)
    first = u.select(ctx, k=1).actions[0].candidate
    assert first == 4  # opposite the initial view at azimuth 0


def test_entropy_of_two_surfaces_in_one_pixel_is_the_entropy_of_their_weights():
    """Two half-transparent layers in front of each other: weights 0.5 and 0.25 with 0.25
    left for the background. In different depth bins: P = (0.5, 0.25, 0.25); in the same
    bin: P = (0.75, 0.25). Gaussians large enough to be flat over the centre pixel."""
    import math

    from air_embodied.uncertainty import UncertaintyConfig

    cam = look_at([0.4, 0, 0], [0, 0, 0])
    sig = math.log(0.5 / (1 - 0.5))
    big = torch.log(torch.tensor([0.002, 0.2, 0.2]))
    apart = _gaussians([[0.03, 0, 0], [-0.03, 0, 0]], big, sig)  # 6 cm apart: different bins
    close = _gaussians([[0.0045, 0, 0], [0.0025, 0, 0]], big, sig)  # 2 mm apart inside one 7.5 mm bin
    cfg = UncertaintyConfig(n_bins=16)
    e_apart = entropy_map(apart, cam, K, 64, 64, np.zeros(3), 0.06, cfg).entropy[32, 32]
    e_close = entropy_map(close, cam, K, 64, 64, np.zeros(3), 0.06, cfg).entropy[32, 32]
    H = lambda p: -sum(x * math.log(x) for x in p)
    assert e_apart == pytest.approx(H([0.5, 0.25, 0.25]), abs=2e-3)
    assert e_close == pytest.approx(H([0.75, 0.25]), abs=2e-3)


def test_footprint_normalisation_does_not_favour_close_views():
    """The same unobserved object seen from near and far: over all pixels the near view
    has the larger Omega (it fills the image); over the object's own pixels both agree."""
    from air_embodied.uncertainty import UncertaintyConfig

    g = _loose_cloud(center_x=0.0)
    near, far = look_at([0.25, 0, 0], [0, 0, 0]), look_at([0.5, 0, 0], [0, 0, 0])
    a = [entropy_map(g, c, K, 64, 64, np.zeros(3), 0.05).omega for c in (near, far)]
    f = [
        entropy_map(g, c, K, 64, 64, np.zeros(3), 0.05, UncertaintyConfig(normalise="footprint")).omega
        for c in (near, far)
    ]
    assert a[0] > 2 * a[1]
    assert abs(f[0] - f[1]) < 0.25 * max(f)
    with pytest.raises(ValueError, match="normalise"):
        UncertaintyConfig(normalise="pixels")


def test_the_box_region_is_the_projection_of_the_box():
    """A pixel's ray meets the box exactly when its centre lies in the convex hull of the
    projected corners (the box is convex and in front of the camera)."""
    from scipy.spatial import Delaunay

    from air_embodied.geometry import make_pose
    from air_embodied.uncertainty import box_roi

    rng = np.random.default_rng(3)
    for _ in range(4):
        a = rng.uniform(-np.pi, np.pi)
        axes = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        pose = make_pose(axes, rng.uniform(-0.02, 0.02, 3))
        ext = rng.uniform(0.02, 0.12, 3)
        cam = look_at(rng.normal(size=3) * 0.1 + [0.25, -0.1, 0.15], np.zeros(3))
        roi = box_roi(cam, K, 64, 64, pose, ext)
        corners = (
            np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)]) * ext @ axes.T
            + pose[:3, 3]
        )
        w2c = np.linalg.inv(cam)
        q = corners @ w2c[:3, :3].T + w2c[:3, 3]
        uv = (q @ K.T)[:, :2] / q[:, 2:3]
        vv, uu = np.mgrid[0:64, 0:64] + 0.5
        ref = Delaunay(uv).find_simplex(np.stack([uu.ravel(), vv.ravel()], 1)).reshape(64, 64) >= 0
        assert ref.sum() > 20
        assert (roi != ref).sum() <= 2, (roi != ref).sum()  # pixel centres on an edge may go either way
    # a box behind the camera is not seen
    assert not box_roi(
        look_at(np.array([0.3, 0, 0]), np.array([0.6, 0, 0])), K, 64, 64, np.eye(4), np.full(3, 0.05)
    ).any()


def test_missing_coverage_counts_only_inside_the_estimated_box():
    """A thin wall fitted where the object is: with its bounding circle as the region of
    interest the empty rest of the circle reads as uncertainty; with its box it does not."""
    g = _fitted_wall()
    cam = look_at(np.array([0.3, 0.0, 0.0]), np.zeros(3))
    pose = np.eye(4)
    pose[0, 3] = 0.03  # where the wall is
    box = (pose, np.array([0.002, 0.14, 0.14]))
    circle = entropy_map(g, cam, K, 64, 64, np.zeros(3), 0.1, UncertaintyConfig(normalise="footprint")).omega
    boxed = entropy_map(g, cam, K, 64, 64, np.zeros(3), 0.1, UncertaintyConfig(normalise="footprint"), box=box).omega
    assert circle > 0.1 and boxed < 0.02, (circle, boxed)
