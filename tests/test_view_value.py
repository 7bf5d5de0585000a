"""The agent's view measures (``agent.view_value``) in crafted situations, and how the
viewpoint synthesis uses them."""

from __future__ import annotations

import numpy as np
import pytest

from air_embodied.agent.config import GainConfig, ViewConfig
from air_embodied.agent.mapping import MapState
from air_embodied.agent.view_value import CoverageValue, FisherValue
from air_embodied.agent.viewpoints import synthesize_views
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

    cfg = ViewConfig(measure="coverage", cone_wide_deg=(), sigma_kappa=1.0, kappa_m=0.0)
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
