"""The agent's view measures (``agent.view_value``) in crafted situations, and how the
viewpoint synthesis uses them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from air_embodied.agent.config import GainConfig, MapConfig, ViewConfig
from air_embodied.agent.mapping import MapState, build_map, information_omega
from air_embodied.agent.view_value import CoverageValue, FisherValue
from air_embodied.agent.viewpoints import pick_candidates, synthesize_views
from air_embodied.agent.voxelmap import VoxelMap
from air_embodied.geometry import look_at
from air_embodied.splat.gaussians import from_points

W = H = 32
K = np.array([[40.0, 0, 16.0], [0, 40.0, 16.0], [0, 0, 1]])


def _two_faces():
    """A thin slab's two faces 4 cm apart, each a 5 x 5 cm patch of Gaussians: the +x face
    is textured and sharp (fitted), the -x face a loose cloud (never fitted)."""
    rng = np.random.default_rng(0)
    yz = rng.uniform(-0.025, 0.025, size=(300, 2))
    front = np.c_[np.full(300, 0.02), yz]
    back = np.c_[np.full(300, -0.02) + rng.normal(0, 0.004, 300), yz]
    pts = np.concatenate([front, back])
    cols = np.concatenate([rng.uniform(0, 1, (300, 3)), np.full((300, 3), 0.5)])
    return from_points(pts, cols, sh_degree=0, opacity=0.6)


def test_fisher_ranks_a_view_of_the_unseen_face_above_a_repeat_of_the_seen_one():
    """Trained from +x only, the model's -x face has no information yet: FisherRF's gain of
    a view from -x beats that of the +x view taken again. (A view of the seen face from a
    new angle can score high too: it informs the depth of the Gaussians, which the frontal
    view does not; FisherRF's absolute lambda makes that term large.)"""
    g = _two_faces()
    seen = look_at([0.25, 0.0, 0.0], [0.0, 0.0, 0.0])
    unseen = look_at([-0.25, 0.0, 0.0], [0.0, 0.0, 0.0])
    value = FisherValue(g, [seen], K, W, H)
    v = value(np.stack([seen, unseen]), np.zeros((0, 4, 4)))
    assert v[1] > 100 * v[0] > 0
    # once the unseen view is planned in the batch, taking it again is worth little
    assert value(unseen[None], unseen[None])[0] < v[1] / 100


def test_coverage_of_a_box_against_hand_computed_values():
    """A 6 x 6 x 12 cm box seen from +y. Each y face is 0.2 of the area; the four faces not
    seen weigh 3x (``unseen_weight``), so the -y face is 0.6 / 2.6 of the weighted surface
    and the +y face 0.2 / 2.6. With saturation 2, a first look at a point is worth
    1 - e^-1/2 and a second e^-1/2 (1 - e^-1/2): the -y view adds 0.6/2.6 (1 - e^-1/2),
    the +y view taken again 0.2/2.6 e^-1/2 (1 - e^-1/2), and a second -y view once the
    first is planned e^-1/2 of the first."""
    value = CoverageValue(np.eye(4), np.array([0.06, 0.06, 0.12]), np.array([[0.0, 0.3, 0.0]]), GainConfig())
    cams = np.stack([look_at(p, [0, 0, 0]) for p in ([0.0, 0.3, 0.0], [0.0, -0.3, 0.0])])
    v = value(cams, np.zeros((0, 4, 4)))
    first, second = 1 - np.exp(-0.5), np.exp(-0.5) * (1 - np.exp(-0.5))
    np.testing.assert_allclose(v, [0.2 / 2.6 * second, 0.6 / 2.6 * first], rtol=1e-9)
    np.testing.assert_allclose(value(cams[1:], cams[1:]), [0.6 / 2.6 * second], rtol=1e-9)


def _flat_state():
    c = np.zeros(3)
    vm = VoxelMap.around(c, 0.4, 0.05)
    vm.attrs["omega"] = np.full(vm.shape, 0.5, np.float32)
    return MapState(
        vm, c, 0.05, np.zeros((0, 3)), np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0, bool), [], np.array([0, 0, -1.0])
    )


def test_a_measure_chooses_among_the_shortlist_and_sees_the_batch():
    """With a flat map phi ties; a measure that prefers cameras low and far from the views
    planned in the batch picks the lowest voxel of the cone first, and the second pick of
    the batch moves away from the first (the measure is told what was planned)."""
    state = _flat_state()
    u = np.array([1.0, 0.0, 0.3]) / np.linalg.norm([1.0, 0.0, 0.3])
    calls = []

    def value(poses, planned):
        calls.append(len(planned))
        z = poses[:, 2, 3]
        low = np.exp(-10 * z)
        if len(planned):
            d = np.linalg.norm(poses[:, None, :3, 3] - planned[None, :, :3, 3], axis=2).min(1)
            low = low * (d > 0.06)
        return low

    cfg = ViewConfig(options="voxels", measure="coverage", cone_wide_deg=(), sigma_kappa=1.0, kappa_m=0.0)
    vps, notes = synthesize_views(
        state,
        [("t", u), ("t", u)],
        2,
        0.3,
        np.zeros((0, 3)),
        np.eye(4),
        lambda p: np.zeros(len(p)),
        -1.0,
        cfg,
        (0.2, 0.4),
        value=value,
    )
    assert len(vps) == 2 and not notes, notes
    assert calls == [0, 1]
    z0 = vps[0].c2w[2, 3]
    first, _ = synthesize_views(
        state, [("t", u)], 1, 0.3, np.zeros((0, 3)), np.eye(4), lambda p: np.zeros(len(p)), -1.0, cfg, (0.2, 0.4)
    )
    # without the measure the tie goes to the voxel best aligned with u, which is not the lowest
    assert z0 < first[0].c2w[2, 3]
    assert vps[0].terms["measure"] == "coverage" and vps[0].terms["value_rel"] == 1.0
    assert np.linalg.norm(vps[1].c2w[:3, 3] - vps[0].c2w[:3, 3]) > 0.06


def test_an_unknown_measure_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="measure must be one of omega, fisher, coverage"):
        ViewConfig(measure="entropy")


def test_the_fisher_map_reads_the_unseen_face_above_the_seen_one():
    """``MapConfig.measure="fisher"``: trained from +x only, a sample from -x carries
    hundreds of times the information of +x again; values are over the largest observable
    sample's, so a sample the robot cannot take is clipped to 1 rather than flattening the
    rest; ``build_map`` fills the map with exactly these values."""
    g = _two_faces()
    seen, unseen = (look_at([s * 0.3, 0.0, 0.0], [0.0, 0.0, 0.0]) for s in (1.0, -1.0))
    both = np.stack([seen, unseen])
    v = information_omega(g, both, seen[None], np.zeros(3), 0.05, 24, 1e-6, np.array([True, True]))
    assert v[1] == 1.0 and 0 < v[0] < v[1] / 100
    w = information_omega(g, both, seen[None], np.zeros(3), 0.05, 24, 1e-6, np.array([True, False]))
    assert w[0] == 1.0 and w[1] == 1.0  # the -x view is no option: +x is the best the robot has, -x clipped
    cfg = MapConfig(measure="fisher", n_samples=12, resolution=24)
    args = (g, np.zeros(3), 0.05, np.eye(4), None, 0.0, cfg)
    state = build_map(*args, taken=seen[None, :3, 3], taken_poses=seen[None])
    assert (~state.sample_observable).any()  # below the table
    expect = information_omega(g, state.sample_poses, seen[None], np.zeros(3), 0.05, 24, 1e-6, state.sample_observable)
    np.testing.assert_allclose(state.sample_omega, expect)
    assert state.sample_omega[state.sample_observable].max() == 1.0
    with pytest.raises(ValueError, match="needs taken_poses"):
        build_map(*args, taken=seen[None, :3, 3])
    with pytest.raises(ValueError, match="MapConfig.measure must be one of entropy, fisher"):
        MapConfig(measure="omega")


def test_pick_candidates_values_every_available_candidate_and_sees_the_batch():
    """``ViewConfig.options="candidates"``: of 12 candidates on a ring, the measure's best
    that is available and reachable comes first (an unavailable better one and an
    unreachable one are passed over), and the second pick moves away from the first
    because the measure is told what was planned. Without a measure, the map's Omega at
    the candidates decides, and W_varkappa passes over one where a view was taken."""
    ang = np.radians(np.arange(12) * 30.0)
    poses = np.stack([look_at([0.3 * np.cos(a), 0.3 * np.sin(a), 0.1], [0.0, 0.0, 0.0]) for a in ang])
    available = np.ones(12, bool)
    available[0] = False  # the best by the measure, already used
    pref = np.array([9.0, 1, 2, 3, 8, 5, 6, 7, 4, 3, 2, 1])

    def value(p, planned):
        v = pref[[int(np.argmin(np.linalg.norm(poses[:, :3, 3] - q[:3, 3], axis=1))) for q in p]].astype(float)
        if len(planned):  # near a planned view: worth little
            d = np.linalg.norm(p[:, None, :3, 3] - planned[None, :, :3, 3], axis=2).min(1)
            v = np.where(d < 0.2, 0.1, v)
        return v

    def zeta(world):  # candidate 4 has no motion
        return np.array([np.inf if np.allclose(w[:3, 3], poses[4, :3, 3]) else 0.5 for w in world])

    cfg = ViewConfig(options="candidates", measure="fisher")
    picks = pick_candidates(poses, available, 2, np.zeros((0, 3)), np.eye(4), zeta, cfg, value)
    # 4 (8) has no motion: 7; then 6 and 8 are beside it, 4 still has no motion: 5
    assert [k for k, _ in picks] == [7, 5]
    assert picks[0][1].terms["value_rel"] == 7 / 8 and picks[0][1].terms["zeta_rad"] == 0.5
    assert picks[0][1].terms["score"] == pytest.approx(7 / 8 - cfg.candidate_lambda * 0.5)

    # one candidate a chunk: the best (4) has no motion, so the next chunk is asked
    assert (
        pick_candidates(poses, available, 1, np.zeros((0, 3)), np.eye(4), zeta, replace(cfg, shortlist=1), value)[0][0]
        == 7
    )

    # the arm's path (eq. 1): with 7 2 rad away and 6 (6/8 of the best) 0.1 rad, 6 at 0.1 / rad, 7 if motion is free
    def far(world):  # 4 still has no motion, 7 is 2 rad away, the rest 0.1 rad
        at = lambda k: np.array([np.allclose(w[:3, 3], poses[k, :3, 3]) for w in world])  # noqa: E731
        return np.where(at(4), np.inf, np.where(at(7), 2.0, 0.1))

    dear = replace(cfg, candidate_lambda=0.1)
    assert pick_candidates(poses, available, 1, np.zeros((0, 3)), np.eye(4), far, dear, value)[0][0] == 6
    free = replace(cfg, candidate_lambda=0.0)
    assert pick_candidates(poses, available, 1, np.zeros((0, 3)), np.eye(4), far, free, value)[0][0] == 7
    # the robot's motion time instead (path_cost "time"): 7 needs a detour (5 s from the arm),
    # 6 is 1 s away; the second pick is timed from the first
    starts = []

    def motion_time(world, start):
        starts.append(None if start is None else int(np.argmin(np.linalg.norm(poses[:, :3, 3] - start[:3, 3], axis=1))))
        at = lambda k: np.array([np.allclose(w[:3, 3], poses[k, :3, 3]) for w in world])  # noqa: E731
        return np.where(at(4), np.inf, np.where(at(7), 5.0, 1.0))

    none = np.zeros((0, 3))
    timed = replace(cfg, path_cost="time", time_lambda=0.05)
    picks = pick_candidates(poses, available, 2, none, np.eye(4), far, timed, value, motion_time=motion_time)
    assert picks[0][0] == 6 and picks[0][1].terms["motion_s"] == 1.0 and "zeta_rad" not in picks[0][1].terms
    assert picks[0][1].terms["score"] == pytest.approx(6 / 8 - 0.05 * 1.0)
    assert starts[0] is None and set(starts[1:]) == {6}  # the batch's next view is timed from the first
    cheap = replace(timed, time_lambda=0.01)  # 7 leads by 1/8: worth a 4 s detour at 0.01 / s
    picks = pick_candidates(poses, available, 1, none, np.eye(4), far, cheap, value, motion_time=motion_time)
    assert picks[0][0] == 7
    # the map's Omega instead of a measure: 2 and 3 lead, and a view was taken at 3
    omega = np.full(12, 0.1)
    omega[[2, 3, 9]] = [0.9, 0.85, 0.5]
    picks = pick_candidates(poses, available, 2, poses[3:4, :3, 3], np.eye(4), None, cfg, phi_omega=omega)
    assert [k for k, _ in picks] == [2, 9]
    # nothing available: nothing picked
    assert pick_candidates(poses, np.zeros(12, bool), 2, np.zeros((0, 3)), np.eye(4), None, cfg, phi_omega=omega) == []
