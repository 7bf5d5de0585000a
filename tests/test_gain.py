"""The expected-gain model: surface samples, visibility and coverage against hand-computed
values, the turns against their geometry, the options in crafted situations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from air_embodied.agent.config import GainConfig
from air_embodied.agent.gain import (
    box_surface,
    coverage,
    estimate_gain,
    greedy,
    reperception_cameras,
    turns,
    visibility,
)

UP = np.array([0.0, 0.0, 1.0])


def _box(extents, z0=0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[2, 3] = z0 + extents[2] / 2
    return pose


def test_box_surface_spreads_points_by_area_on_the_faces():
    e = np.array([0.1, 0.2, 0.3])
    s = box_surface(_box(e), e, 600)
    assert s.weights.sum() == pytest.approx(1.0)
    area = 2 * (0.02 + 0.06 + 0.03)
    for ax, fa in ((0, 0.06), (1, 0.03), (2, 0.02)):  # the faces normal to x, y, z
        on = np.abs(s.normals[:, ax]) > 0.5
        assert s.weights[on].sum() == pytest.approx(2 * fa / area)
        # on its face: the coordinate along the normal is at the half-extent
        assert np.allclose(np.abs(s.points[on, ax] - (0.15 if ax == 2 else 0.0)), e[ax] / 2)
    assert len(s.points) == pytest.approx(600, rel=0.15)


def test_a_camera_sees_the_faces_that_face_it():
    e = np.array([0.1, 0.1, 0.1])
    s = box_surface(_box(e, -0.05), e, 600)  # centred on the origin
    vis = visibility(s, np.array([[1.0, 0.0, 0.0]]), 70.0)[0]
    np.testing.assert_array_equal(vis, s.normals[:, 0] > 0.5)
    # from a corner direction, three faces at 54.7 deg: seen at 70 deg grazing, not at 50
    corner = np.array([[1.0, 1.0, 1.0]])
    assert visibility(s, corner, 70.0)[0].sum() == (s.normals.max(1) > 0.5).sum()
    assert not visibility(s, corner, 50.0)[0].any()


def test_coverage_of_a_cube_seen_once_from_one_side_is_hand_computed():
    e = np.array([0.1, 0.1, 0.1])
    s = box_surface(_box(e, -0.05), e, 600)
    counts = visibility(s, np.array([[1.0, 0.0, 0.0]]), 70.0).sum(0)
    assert coverage(s, counts, 2.0) == pytest.approx((1 - math.exp(-0.5)) / 6)
    assert coverage(s, counts * 2, 2.0) == pytest.approx((1 - math.exp(-1.0)) / 6)


def test_greedy_views_go_to_unseen_faces_before_repeating_one():
    e = np.array([0.1, 0.1, 0.1])
    s = box_surface(_box(e, -0.05), e, 600)
    cands = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]])
    counts = visibility(s, cands[:1], 70.0).sum(0)
    after = greedy(s, counts, visibility(s, cands, 70.0), 2, 2.0)
    # the two unseen sides got one view each; the seen one none
    for ax, sign in ((0, -1), (1, 1)):
        assert np.all(after[s.normals[:, ax] * sign > 0.5] == 1)
    assert np.all(after[s.normals[:, 0] > 0.5] == 1)


def test_a_knock_over_tips_the_top_toward_a_footprint_axis():
    pose = _box(np.array([0.05, 0.04, 0.16]))
    tk = turns("knock_over", pose, UP)
    assert len(tk) == 4
    ends = sorted(tuple(np.round(M @ UP, 6)) for _, M in tk)
    assert ends == sorted([(1.0, 0, 0), (-1.0, 0, 0), (0, 1.0, 0), (0, -1.0, 0)])
    flips = [M for name, M in turns("reorient", pose, UP) if name.startswith("flip")]
    assert len(flips) == 2 and all(np.allclose(M @ UP, -UP) for M in flips)
    cams = reperception_cameras(np.zeros(3), UP, 3, GainConfig())
    np.testing.assert_allclose(cams[0], [0, 0, 0.3])  # one from straight above
    assert np.allclose(np.degrees(np.arcsin(cams[1:, 2] / 0.3)), 40.0)


def _ring(n: int, c: np.ndarray, elev: float) -> np.ndarray:
    t = 2 * np.pi * np.arange(n) / n
    e = math.radians(elev)
    return c + 0.3 * np.stack([math.cos(e) * np.cos(t), math.cos(e) * np.sin(t), np.full(n, math.sin(e))], 1)


def test_the_face_on_the_table_is_what_a_manipulation_adds():
    e = np.array([0.09, 0.07, 0.05])  # a squat box on the table
    pose = _box(e)
    c = pose[:3, 3]
    cands = np.concatenate([_ring(8, c, el) for el in (10.0, 35.0, 60.0, 85.0)])
    taken = np.concatenate([_ring(4, c, 30.0), _ring(2, c, 50.0)])
    g = estimate_gain(pose, e, taken, cands, UP, 4, 3, 2, ["reorient"])
    # views alone never see the bottom: their coverage stays below the share of the rest
    s = box_surface(pose, e, GainConfig().n_points)
    bottom = s.normals[:, 2] < -0.5
    w = s.weights * np.where(bottom, GainConfig().unseen_weight, 1.0)
    assert g.views < 1 - w[bottom].sum() / w.sum()
    assert g.act == "reorient" and g.now["reorient"] > g.views + GainConfig().margin
    assert 0 < g.p["reorient"] <= GainConfig().p_success("reorient")
    # a manipulation that never succeeds is never worth it
    never = GainConfig(success=(("knock_over", 0.0), ("reorient", 0.0)))
    g0 = estimate_gain(pose, e, taken, cands, UP, 4, 3, 2, ["reorient"], never)
    assert g0.act is None and g0.now["reorient"] < g0.views


def test_a_failure_is_worth_what_it_leaves_of_the_views():
    e = np.array([0.09, 0.07, 0.05])
    pose = _box(e)
    c = pose[:3, 3]
    cands = np.concatenate([_ring(8, c, el) for el in (10.0, 35.0, 60.0, 85.0)])
    taken = np.concatenate([_ring(4, c, 30.0), _ring(2, c, 50.0)])
    fails = lambda kept: GainConfig(  # noqa: E731
        success=(("knock_over", 0.0), ("reorient", 0.0)), kept=(("knock_over", kept), ("reorient", kept))
    )
    lost, kept, half = (estimate_gain(pose, e, taken, cands, UP, 8, 3, 2, ["reorient"], fails(q)) for q in (0, 1, 0.5))
    # a failure whose views are lost leaves what was seen
    assert lost.now["reorient"] == pytest.approx(lost.seen)
    # one that keeps them leaves the re-perception views (taken where the object stands)
    # and the views left after them: more than nothing, less than every view left chosen
    assert lost.seen < kept.now["reorient"] < kept.views
    # in between, the mixture of the two
    assert half.now["reorient"] == pytest.approx((lost.now["reorient"] + kept.now["reorient"]) / 2)
    assert lost.later["reorient"] > lost.now["reorient"]  # waiting keeps the batch's views
