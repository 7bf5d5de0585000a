"""A registration is checked against the model before the new views are merged: the model
rendered at each fit into the captures ranks the fits (texture tells apart the poses a
near-symmetric shape confuses), and a fit it does not trust is refused, leaving the model
as it was."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import mug_points
from test_episode import QUIET

from air_embodied.episode import Episode, EpisodeConfig
from air_embodied.geometry import axis_angle, inverse, look_at, make_pose, pose_error, rotation_about
from air_embodied.perception import (
    RGBD,
    AcceptPolicy,
    RenderAgreement,
    check_registration,
    observed_points,
    register,
    render_agreement,
)
from air_embodied.perception.render_check import judge, local_ncc
from air_embodied.world.objects import PLAIN_TEXTURES, procedural_object


@pytest.fixture(scope="module")
def two_tone(tmp_path_factory):
    """A model of ``two_tone_box`` (red front, blue back, grey elsewhere: the same shape
    after a half-turn about the vertical) from the episode's 4 initial views, and 3 new
    captures of the unmoved box from around it (world frame = object frame)."""
    ep = Episode(
        EpisodeConfig(object="two_tone_box", planner="uniform", views=6, profile="smoke"),
        tmp_path_factory.mktemp("tt"),
        **QUIET,
    )
    ep.initial_views()
    c = ep.estimate.center
    frames = []
    for az in (20.0, 140.0, 260.0):
        a = math.radians(az)
        c2w = look_at(c + 0.25 * np.array([math.cos(a) * 0.8, math.sin(a) * 0.8, 0.6]), c)
        rgb, depth, mask = ep.world.render_from(c2w)
        frames.append(RGBD(rgb, depth, mask, ep.K, c2w))
    yield ep, frames
    ep.world.close()


@pytest.mark.slow
def test_the_render_check_ranks_a_half_turned_two_tone_box_below_the_right_pose(two_tone):
    ep, frames = two_tone
    right = render_agreement(frames, np.eye(4), ep.model.render)
    turned = render_agreement(frames, rotation_about((0, 0, 1), math.pi, ep.estimate.center), ep.model.render)
    # the shape fits both ways: depth agrees as well at the half-turn...
    assert turned.depth_share > 0.8 * right.depth_share, (right, turned)
    # ... but red lands on blue: the colour does not
    assert right.colour_share > turned.colour_share + 0.2, (right, turned)
    assert right.score > turned.score + 0.15, (right, turned)
    # 5 cm off: the silhouettes part
    far = render_agreement(frames, make_pose(np.eye(3), [0.05, 0.0, 0.0]), ep.model.render)
    assert far.silhouette_iou < 0.6 * right.silhouette_iou and far.score < 0.5 * right.score, (right, far)


def test_a_registration_started_half_a_turn_off_is_corrected_by_the_render_check(two_tone):
    ep, frames = two_tone
    src, src_col = observed_points(frames)
    tgt, tgt_col = observed_points([RGBD.of(v) for v in ep.views])
    # ICP started only from the wrong half-turn; its symmetry partners bring the right pose
    # in. The box did not move, so its up axis is known to point up: the half-turn about a
    # horizontal axis that leaves red in front (the top and bottom are both grey) is ruled
    # out by that prior, not by appearance
    start = axis_angle((0, 0, 1), math.pi)[None]
    reg = register(src, src_col, tgt, tgt_col, hypotheses=start, expected_up=np.array([0.0, 0.0, 1.0]))
    errs = [math.degrees(pose_error(inverse(a.T), np.eye(4), at=ep.estimate.center)[1]) for a in reg.alternatives]
    assert min(errs) < 3.0, errs  # the right pose is among the alternatives
    chosen, verdict = check_registration(
        reg, frames, ep.model.render, AcceptPolicy(min_score=ep.p.registration_min_score)
    )
    e_mm, e_rad = pose_error(inverse(chosen.T), np.eye(4), at=ep.estimate.center)
    assert e_mm < 0.005 and math.degrees(e_rad) < 3.0, (e_mm, math.degrees(e_rad), verdict.reason)
    assert verdict.accepted, verdict.reason
    assert chosen.alternatives[0].T is chosen.T and len(chosen.alternatives) == len(reg.alternatives)
    # the render check, not ICP's fitness, decides: with the wrong half-turn ranked first by
    # ICP (a higher fitness), the right pose is still chosen
    right = min(range(len(reg.alternatives)), key=lambda i: errs[i])
    wrong = max(range(len(reg.alternatives)), key=lambda i: errs[i] if reg.alternatives[i].plausible else -1)
    assert errs[wrong] > 170
    fits = [replace(reg.alternatives[wrong], fitness=0.95), replace(reg.alternatives[right], fitness=0.5)]
    rigged = replace(reg, T=fits[0].T, fitness=0.95, alternatives=fits)
    chosen, verdict = check_registration(
        rigged, frames, ep.model.render, AcceptPolicy(min_score=ep.p.registration_min_score)
    )
    assert np.allclose(chosen.T, fits[1].T, atol=1e-9) and verdict.accepted, verdict.reason
    assert verdict.agreements[0].score > verdict.agreements[1].score + 0.15


def _agreement(score):
    return RenderAgreement(score, score, score, 1.0, None, 1000)


def test_the_verdict_refuses_a_low_fitness_a_low_score_and_a_near_tie():
    p = AcceptPolicy(min_score=0.3, min_margin=0.05, min_fitness=0.3)
    assert judge([True, True], [0.8, 0.3], [_agreement(0.5), _agreement(0.2)], p).accepted
    v = judge([True], [0.1], [_agreement(0.5)], p)
    assert not v.accepted and "ICP fitness 0.10" in v.reason
    v = judge([True, True], [0.8, 0.3], [_agreement(0.2), _agreement(0.1)], p)
    assert not v.accepted and "explains 20%" in v.reason
    v = judge([True, True], [0.8, 0.7], [_agreement(0.5), _agreement(0.48)], p)
    assert not v.accepted and "nearly as much" in v.reason
    # a pose the motion's prior rules out is no rival, and never chosen over one it allows
    v = judge([True, False], [0.8, 0.9], [_agreement(0.5), _agreement(0.55)], p)
    assert v.accepted and v.chosen == 0, v.reason


def test_local_cross_correlation_ignores_a_brightness_gain_and_sees_a_pattern_swap():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (32, 32))
    w = np.ones_like(a, bool)
    ncc, sa, sb = local_ncc(a, 0.6 * a + 0.1, w, 5)  # shading: a gain and an offset
    assert ncc[4:-4, 4:-4].min() > 0.99 and sa.mean() > 0.1
    ncc, _, _ = local_ncc(a, a[::-1, ::-1], w, 5)  # the pattern turned over
    assert abs(ncc[4:-4, 4:-4].mean()) < 0.2


def test_the_hard_objects_look_alike_in_shape_and_differ_in_appearance():
    tt = procedural_object("two_tone_box")
    front, back = PLAIN_TEXTURES["two_tone_box"][2:4]
    assert np.abs(np.subtract(front, back)).max() > 0.4
    assert tt.texture.std(axis=(0, 1)).max() > 0.1  # the faces differ
    assert np.allclose(tt.extents, (0.05, 0.035, 0.16))
    fb = procedural_object("flat_bottle")
    assert fb.extents[1] < 0.5 * fb.extents[0] and fb.extents[2] > 2 * fb.extents[0]
    y = fb.vertices[:, 1]  # centred on its box
    assert np.abs(np.sort(y) - np.sort(-y)).max() < 1e-9  # front and back mirror each other in shape
    tube = procedural_object("thin_tube")
    assert tube.extents[2] > 6 * tube.extents[0]
    plain = procedural_object("plain_can")
    assert plain.texture[:256, :170].reshape(-1, 3).std(0).max() < 0.03 * 255  # one tile of the atlas: a flat colour


@pytest.mark.slow
def test_a_registration_with_fitness_0_1_is_refused_and_the_model_stays_as_before(tmp_path, monkeypatch):
    """The failure seen on a held-out tube (130 mm / 39 deg at fitness 0.09): forced here by
    an ICP that returns such a fit. The check refuses it and every retry with the views
    after it, no view after the knock-over is merged, and the final model is the
    checkpoint from before the knock-over."""
    import air_embodied.episode.manipulation as chain

    real = chain.register

    def bad(src, src_col, tgt, tgt_col, **kw):
        reg = real(src, src_col, tgt, tgt_col, **kw)
        off = make_pose(axis_angle((1, 0, 0), math.radians(39)), [0.13, 0.0, 0.0]) @ reg.T
        alt = type(reg.alternatives[0])(off, 0.09, 0.2, 0.004, 0.2, 0, True)
        return type(reg)(**{**reg.__dict__, "T": off, "fitness": 0.09, "alternatives": [alt]})

    monkeypatch.setattr(chain, "register", bad)
    lines = []
    cfg = EpisodeConfig(object="tall_box", planner="uniform-knock", views=12, profile="smoke", seed=0)
    ep = Episode(cfg, tmp_path, progress=False, log=lines.append)
    try:
        m = ep.run()
    finally:
        ep.world.close()
    [mv] = m["manipulations"]
    assert mv["registration_refused"] and "ICP fitness 0.09" in mv["refusal_reason"], mv
    assert mv["registration_error_mm"] > 100  # it was wrong (ground truth, logged only)
    # every view after it waited for a registration it could trust, and none came
    assert m["n_views"] == mv["at_view"] and m["stop_reason"] is None
    assert m["unmerged_views"] == cfg.views - mv["at_view"]
    assert any("registration refused" in line for line in lines), lines
    assert any("never trusted" in line for line in lines), lines
    # the model at the end is the one from before the knock-over, bit for bit
    before = torch.load(tmp_path / "checkpoints" / f"model_{mv['at_view'] - cfg.n_initial:03d}.pt", weights_only=False)
    assert not (tmp_path / "checkpoints" / f"model_{mv['at_view'] - cfg.n_initial + 1:03d}.pt").exists()
    g = ep.model.current(ep.radius).gaussians
    assert torch.equal(g.means, before["params"]["means"]) and torch.equal(g.sh0, before["params"]["sh0"])
    steps = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    manip = [s for s in steps if s["kind"] == "manipulation"][0]
    assert manip["registration_refused"] and manip["unmerged_views"] >= cfg.reperception_views
    assert "reperception" not in [s["kind"] for s in steps]
    # the planner sees the refusal as an observation
    assert ep._context().last_manipulation["registration_refused"] is True


def _rigged_check(monkeypatch, refused: int, kill_at: int | None = None) -> list[int]:
    """The render check with its first ``refused`` verdicts made untrusted (and, with
    ``kill_at``, the process 'killed' before that call, once); returns the frame counts of
    its calls."""
    from test_episode import _Killed

    import air_embodied.episode.manipulation as chain

    real, calls = chain.check_registration, []

    def doubtful(reg, frames, render, policy, **kw):
        if kill_at is not None and len(calls) == kill_at - 1 and not getattr(doubtful, "fired", False):
            doubtful.fired = True
            raise _Killed("check_registration")
        reg, v = real(reg, frames, render, policy, **kw)
        calls.append(len(frames))
        if len(calls) <= refused:
            v = replace(v, accepted=False, reason="rigged: not trusted yet")
        return reg, v

    monkeypatch.setattr(chain, "check_registration", doubtful)
    return calls


@pytest.mark.slow
def test_a_refused_registration_is_tried_again_with_each_view_and_merged_once_trusted(tmp_path, monkeypatch):
    """The first registrations after a knock-over are made untrusted; the episode goes on,
    each view tries again with every capture since, and once one is trusted they are all
    trained on at the registered pose: no view is lost."""
    calls = _rigged_check(monkeypatch, refused=3)  # the first, again with more views, the first retry
    cfg = EpisodeConfig(object="tall_box", planner="uniform-knock", views=16, profile="smoke", seed=0)
    ep = Episode(cfg, tmp_path, progress=False, log=lambda *a: None)
    try:
        m = ep.run()
    finally:
        ep.world.close()
    [mv] = m["manipulations"]
    assert len(calls) == 4 and calls[2:] == [calls[1] + 1, calls[1] + 2], calls
    assert not mv["registration_refused"] and mv["outcome"] == "toppled", mv
    assert mv["registered_after_views"] == calls[-1] and "rigged" in mv["first_refusal"]
    assert mv["registration_error_mm"] < 5 and mv["registration_error_deg"] < 3  # ground truth
    assert m["n_views"] == cfg.views and m["unmerged_views"] == 0 and m["stop_reason"] is None
    steps = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    waited = [s for s in steps if s.get("unregistered")]
    assert len(waited) == 2 and [s["registration_again"]["accepted"] for s in waited] == [False, True]
    assert "psnr" not in waited[0]  # not trained while the pose was unknown
    assert sum(1 for s in steps if s.get("registered_late")) == 2
    assert [s["kind"] for s in steps].count("registration") == 1
    assert ep._context().last_manipulation["registered_after_views"] == calls[-1]


@pytest.mark.slow
def test_a_run_killed_while_views_wait_for_a_registration_resumes_to_the_same_final_state(tmp_path, monkeypatch):
    from test_episode import QUIET, _Killed, assert_same_run

    from air_embodied.episode import run_episode

    cfg = EpisodeConfig(object="tall_box", planner="uniform-knock", views=16, profile="smoke", seed=0)
    _rigged_check(monkeypatch, refused=3)
    ref = run_episode(cfg, tmp_path / "ref", **QUIET)
    _rigged_check(monkeypatch, refused=3, kill_at=4)  # killed before the retry that is trusted
    with pytest.raises(_Killed):
        run_episode(cfg, tmp_path / "run", **QUIET)
    again = run_episode(cfg, tmp_path / "run", **QUIET)
    assert again["manipulations"][0]["registered_after_views"] == ref["manipulations"][0]["registered_after_views"]
    assert_same_run(ref, again, tmp_path / "ref", tmp_path / "run")


def _point_renderer(points, colours, K, res):
    """A z-buffered point renderer of the model ``points`` (model frame): c2w (OpenCV) ->
    (rgb, depth, alpha), independent of the splat engine."""

    def render(c2w, R_world=None):
        w2c = inverse(c2w)
        p = points @ w2c[:3, :3].T + w2c[:3, 3]
        uv = p @ K.T
        u, v = (uv[:, 0] / uv[:, 2]).astype(int), (uv[:, 1] / uv[:, 2]).astype(int)
        ok = (p[:, 2] > 0) & (u >= 0) & (u < res) & (v >= 0) & (v < res)
        depth = np.full((res, res), np.inf)
        rgb = np.zeros((res, res, 3))
        order = np.argsort(-p[ok, 2])  # far first: the near ones overwrite
        uu, vv, zz, cc = u[ok][order], v[ok][order], p[ok, 2][order], colours[ok][order]
        depth[vv, uu], rgb[vv, uu] = zz, cc
        alpha = np.isfinite(depth).astype(float)
        return rgb, np.where(np.isfinite(depth), depth, 0.0), alpha

    return render


def _mug_scene(res=64):
    pts, col = mug_points(40000)
    K = np.array([[res * 0.9, 0, res / 2], [0, res * 0.9, res / 2], [0, 0, 1.0]])
    render = _point_renderer(pts, col, K, res)
    centre = np.array([0.0, 0.0, 0.035])
    frames = []
    for az in (0.0, 120.0, 240.0):  # the handle in view in two of them
        a = math.radians(az)
        c2w = look_at(centre + 0.25 * np.array([math.cos(a) * 0.85, math.sin(a) * 0.85, 0.5]), centre)
        rgb, depth, alpha = render(c2w)
        frames.append(RGBD(rgb, depth, alpha > 0, K, c2w))
    roll = lambda deg: rotation_about((0, 0, 1), math.radians(deg), (0.0, 0.0, 0.0))  # noqa: E731
    return frames, render, roll


def test_where_two_rolls_of_a_mug_differ_only_the_right_one_explains_the_captures():
    from air_embodied.perception.render_check import contrast, pose_maps

    frames, render, roll = _mug_scene()
    (right, at_right), (turned, at_turned), (far, at_far) = (pose_maps(frames, roll(d), render) for d in (0, 40, 90))
    # the round body, seen alike at every roll, is most of the pixels: the scores are close
    assert right.score - turned.score < 0.2 and right.score - far.score < 0.2, (right, turned, far)
    c = contrast(at_right, at_turned, frames)
    assert 0 < c.share < 0.3 and c.explained > 0.9 and c.lead > 0.8, c
    assert contrast(at_turned, at_right, frames).lead == pytest.approx(-c.lead)
    assert contrast(at_right, at_far, frames).lead > 0.8


def test_a_near_tie_is_settled_where_the_poses_differ_whatever_the_order_of_the_fits():
    from air_embodied.perception.render_check import contrast, pose_maps

    frames, render, roll = _mug_scene()
    policy = AcceptPolicy(min_score=0.5, min_margin=0.3, min_fitness=0.3)  # every roll within the margin
    for offered in ([40, 0, 90], [90, 40, 0], [0, 90, 40]):
        scored = [pose_maps(frames, roll(d), render) for d in offered]
        ags, maps = [s[0] for s in scored], [s[1] for s in scored]
        plausible, fitness = [True] * len(offered), [0.9] * len(offered)
        by_score = judge(plausible, fitness, ags, policy)
        assert not by_score.accepted and by_score.tie and "nearly as much" in by_score.reason
        v = judge(plausible, fitness, ags, policy, lambda i, j: contrast(maps[i], maps[j], frames))
        right = offered.index(0)
        assert v.accepted and v.chosen == right and not v.tie, v.reason
        assert {c["rival"] for c in v.contrasts} == set(range(3)) - {right}
        assert min(c["lead"] for c in v.contrasts) > 0.8 and "told apart" in v.reason
    # a contrast that tells nothing apart leaves the tie
    flat = judge(plausible, fitness, ags, policy, lambda i, j: type(contrast(maps[0], maps[1], frames))(0.1, 0.5, 0.0))
    assert not flat.accepted and flat.tie and "where they differ it leads by +0.00 < 0.20" in flat.reason


def test_the_axis_of_a_tie_is_the_turn_between_the_chosen_fit_and_its_closest_rival():
    from air_embodied.perception import Fit, RegistrationResult, tie_axis
    from air_embodied.perception.render_check import Verdict

    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    chosen = make_pose(axis_angle((1, 0, 0), 0.4), [0.1, 0.0, 0.0])  # world -> model
    fits = [
        chosen,
        rotation_about(axis, math.radians(150), [0.01, 0.02, 0.03]) @ chosen,  # close in score
        rotation_about((0, 0, 1), math.radians(90), [0.0, 0.0, 0.0]) @ chosen,  # far below
        rotation_about((1, 0, 0), math.radians(60), [0.0, 0.0, 0.0]) @ chosen,  # ruled out by the prior
    ]
    alts = [Fit(T, 0.8, 0.8, 0.001, 0.05, 0, k != 3) for k, T in enumerate(fits)]
    reg = RegistrationResult(
        **{k: getattr(alts[0], k) for k in Fit.__dataclass_fields__},
        n_hypotheses=1,
        inlier_dist=0.002,
        time_s=0.0,
        runner_up_fitness=0.8,
        alternatives=alts,
    )
    scores = [0.72, 0.70, 0.5, 0.71]
    v = Verdict(False, "", 0, 0.72, 0.02, 0.8, [_agreement(s) for s in scores], tie=True)
    found = tie_axis(reg, v, AcceptPolicy(min_margin=0.1))
    assert found is not None and abs(found @ axis) > 0.999, found
    v.agreements[1] = _agreement(0.55)  # no fit within the margin: no tie, no axis
    assert tie_axis(reg, v, AcceptPolicy(min_margin=0.1)) is None


@pytest.mark.slow
def test_a_near_tie_takes_a_second_look_that_is_journalled_and_resumes_to_the_same_state(tmp_path, monkeypatch):
    """The first check's verdict is rigged into a near-tie: the chain registers again from
    its fits with the turns of the second look and judges them by contrast; a run killed
    between the two replays the first from its journal and ends where the whole run ends."""
    from test_episode import QUIET, _Killed, assert_same_run

    import air_embodied.episode.manipulation as chain
    from air_embodied.episode import run_episode

    real_check, real_register = chain.check_registration, chain.register

    def rig(kill: bool) -> list:
        seen = []

        def check(reg, frames, render, policy, by_contrast=False, **kw):
            if by_contrast and kill and not getattr(check, "fired", False):
                check.fired = True
                raise _Killed("second look")
            reg, v = real_check(reg, frames, render, policy, by_contrast=by_contrast, **kw)
            seen.append(("check", by_contrast))
            if not by_contrast and [k for k, *_ in seen].count("check") == 1:
                v = replace(v, accepted=False, tie=True, reason="rigged: a near-tie")
            return reg, v

        def register(*a, start=None, cfg=None, **kw):
            seen.append(("register", start is not None, None if cfg is None else cfg.partner_turns_deg))
            return real_register(*a, start=start, cfg=cfg, **kw)

        monkeypatch.setattr(chain, "check_registration", check)
        monkeypatch.setattr(chain, "register", register)
        return seen

    cfg = EpisodeConfig(object="tall_box", planner="uniform-knock", views=12, profile="smoke", seed=0)
    seen = rig(kill=False)
    ref = run_episode(cfg, tmp_path / "ref", **QUIET)
    assert seen[:4] == [
        ("register", False, None),
        ("check", False),
        ("register", True, chain.SECOND_LOOK_TURNS_DEG),
        ("check", True),
    ], seen
    [mv] = ref["manipulations"]
    assert not mv["registration_refused"] and mv["outcome"] == "toppled", mv
    assert mv["registration_error_mm"] < 5 and mv["registration_error_deg"] < 3  # ground truth
    kinds = sorted(p.name.split("_", 1)[1] for p in (tmp_path / "ref" / "journal").glob("*_registration*.pkl"))
    assert kinds == [
        "registration.pkl",
        "registration_check.pkl",
        "registration_turns.pkl",
        "registration_turns_check.pkl",
    ], kinds
    rig(kill=True)
    with pytest.raises(_Killed):
        run_episode(cfg, tmp_path / "run", **QUIET)
    seen = rig(kill=False)
    again = run_episode(cfg, tmp_path / "run", **QUIET)
    assert ("register", False, None) not in seen  # the first look came from the journal
    assert_same_run(ref, again, tmp_path / "ref", tmp_path / "run")
