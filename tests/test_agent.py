"""The AIR agent, stage by stage: the voxel map, the weights of eqs. 9-10, the rule
reasoner in crafted situations, viewpoint synthesis, the closed loop against a real
camera error, the schema against bad replies, and a smoke episode."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from helpers import benchmark_script
from pydantic import ValidationError

from air_embodied.agent.closed_loop import ModelSurface, check_view, constrained_motion
from air_embodied.agent.config import LoopConfig, MapConfig, ViewConfig, kappa_r
from air_embodied.agent.gain import estimate_gain
from air_embodied.agent.mapping import build_map
from air_embodied.agent.planner import AirNoLoopPlanner
from air_embodied.agent.reasoner import RuleReasoner, Situation
from air_embodied.agent.schema import Understanding
from air_embodied.agent.viewpoints import option_points, option_set, synthesize_views, w_density, w_kappa
from air_embodied.agent.voxelmap import VoxelMap
from air_embodied.geometry import axis_angle, look_at, make_pose, pose_error
from air_embodied.grasps import top_grasps
from air_embodied.perception import RGBD, estimate_from_points
from air_embodied.planners.knock import can_topple

QUIET = dict(progress=False, log=lambda *a: None)
FREE = ViewConfig(options="voxels", measure="omega")  # the paper's free-space synthesis (Stage II)


# ------------------------------------------------------------------ the map
def test_nearest_fill_gives_every_voxel_its_nearest_sample():
    vm = VoxelMap.around(np.zeros(3), 0.2, 0.05)
    rng = np.random.default_rng(0)
    pts, vals = rng.uniform(-0.2, 0.2, (7, 3)), rng.uniform(size=7)
    vm.fill_nearest("omega", pts, vals)
    c = vm.centers()
    nearest = np.argmin(np.linalg.norm(c[:, None] - pts[None], axis=2), axis=1)  # brute force
    np.testing.assert_allclose(vm.read("omega", c), vals[nearest].astype(np.float32))
    assert vm.read("omega", np.array([[5.0, 0, 0]]), default=-1.0)[0] == -1.0  # outside


def test_the_map_moves_rigidly_with_the_object(tmp_path):
    vm = VoxelMap.around(np.array([0.1, 0.0, 0.05]), 0.3, 0.05)
    c = vm.centers()
    vm.attrs["omega"] = np.arange(vm.size, dtype=np.float32).reshape(vm.shape)
    T = make_pose(axis_angle([1.0, 2.0, 0.5], 1.1), [0.3, -0.2, 0.1])
    moved = vm.transformed(T)
    Tc = c @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_array_equal(moved.read("omega", Tc), vm.read("omega", c))  # what was at p is at T p
    moved.write("target", Tc[:5], 3.0)
    assert (moved.read("target", Tc[:5]) == 3.0).all() and moved.read("target", Tc[5:6])[0] == 0.0
    moved.save(tmp_path / "m.npz")
    back = VoxelMap.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.read("omega", Tc), moved.read("omega", Tc))


# ------------------------------------------------------------------ the weights
def test_w_kappa_and_w_varkappa_match_their_formulas():
    lam = 200.0
    assert w_kappa(0.35, 0.30, lam) == pytest.approx(math.exp(-200 * 0.05**2))
    assert w_kappa(0.30, 0.30, lam) == 1.0
    # the density weight penalises closeness to a taken view and saturates at kappa_m
    assert w_density(0.05, 0.10, lam) == pytest.approx(math.exp(-200 * 0.05**2))
    assert w_density(0.0, 0.10, lam) == pytest.approx(math.exp(-200 * 0.10**2))
    assert w_density(0.25, 0.10, lam) == 1.0 and w_density(np.inf, 0.10, lam) == 1.0
    # kappa_r: the sphere's silhouette spans the stated share of the image width
    R, fov, fill = 0.08, math.radians(58), 0.6
    k = kappa_r(R, fov, fill, 0.0, 10.0)
    assert math.tan(math.asin(R / k)) == pytest.approx(fill * math.tan(fov / 2))
    assert kappa_r(R, fov, fill, 0.2, 0.25) == 0.25 or k <= 0.25


# ------------------------------------------------------------------ the rule reasoner
def _estimate(name: str):
    from air_embodied.world.objects import get_object

    mesh = get_object(name).trimesh()
    pts = np.asarray(mesh.vertices)
    pts = pts - [0, 0, pts[:, 2].min()]
    return estimate_from_points(pts, np.full_like(pts, 0.5), support_z=0.0)


def _ring(n: int, c: np.ndarray, elev_deg: float | None = None, r: float = 0.3) -> np.ndarray:
    """[n,3] camera positions around ``c``: the first four at 30 deg elevation, the rest at
    50 deg (turned a little), or all at ``elev_deg``."""
    out = []
    for i in range(n):
        e = math.radians(elev_deg if elev_deg is not None else (30.0 if i < 4 else 50.0))
        t = 2 * math.pi * i / n + (0.3 if i >= 4 else 0.0)
        out.append(c + r * np.array([math.cos(e) * math.cos(t), math.cos(e) * math.sin(t), math.sin(e)]))
    return np.array(out).reshape(-1, 3)


def _gain(est, views_taken: int, views_total: int, kinds: list[str], taken=None) -> dict:
    """The gain estimate of a standing object (world = object frame) seen from ``taken``
    (default: ``_ring(views_taken)``), the robot's candidates on rings above the table."""
    c = est.obb_pose[:3, 3]
    cands = np.concatenate([_ring(8, c, e) for e in (10.0, 35.0, 60.0, 85.0)])
    taken = _ring(views_taken, c) if taken is None else taken
    g = estimate_gain(
        est.obb_pose, est.obb_extents, taken, cands, np.array([0, 0, 1.0]), views_total - views_taken, 3, 2, kinds
    )
    return g.summary()


def _situation(
    est, omega: dict[str, float], observable=lambda d: d[2] > -0.5, seen: dict[str, float] | None = None, **kw
) -> Situation:
    """A standing object: every region 20 deg from a view taken, the contact face 100 deg
    (views are above the table), unless ``seen`` says otherwise; the gain estimate of its
    box seen from ``_ring(views_taken)`` where a manipulation is possible."""
    from air_embodied.agent.mapping import region_directions

    seen = {"contact": 100.0, **(seen or {})}
    names, dirs = region_directions()
    regions = [
        {
            "name": n,
            "direction": d.tolist(),
            "omega": omega.get(n, 0.05),
            "observable": bool(observable(d)),
            "n_samples": 2,
            "seen_deg": seen.get(n, 20.0),
            "contact": False,
        }
        for n, d in zip(names, dirs)
    ]
    regions.append(
        {
            "name": "contact",
            "direction": [0.0, 0.0, -1.0],
            "omega": omega.get("contact", 0.05),
            "observable": False,
            "n_samples": 2,
            "seen_deg": seen["contact"],
            "contact": True,
        }
    )
    ok, why = can_topple(est)
    grasps_, no_grasp = top_grasps(est.points, 0.0)
    base = dict(
        can_reorient=bool(grasps_),
        reorient_why=no_grasp,
        regions=regions,
        height=est.height,
        footprint=est.footprint,
        can_topple=ok,
        topple_why=why,
        views_taken=10,
        views_total=20,
        manipulations_left=2,
        manipulation_allowed=True,
        reperception_views=3,
        kappa_r=0.3,
        kappa_m=0.1,
    )
    s = Situation(**{**base, **kw})
    kinds = [k for k, fits in (("knock_over", s.can_topple), ("reorient", s.can_reorient)) if fits]
    if "gain" not in kw and kinds and s.manipulation_allowed and s.manipulation_usable:
        s.gain = _gain(est, s.views_taken, s.views_total, kinds)
    return s


def test_a_hidden_bottom_on_tall_box_is_knocked_over_once_it_pays():
    est = _estimate("tall_box")
    # with 6 of 20 views left, a knock-over now beats views and beats waiting
    s = _situation(est, {"contact": 0.8, "+x": 0.2}, views_taken=14)
    assert s.gain["act"] == "knock_over" and s.gain["now"]["knock_over"] > s.gain["views"]
    assert "Coverage expected by the end" in s.text()
    u = RuleReasoner().decide(s)
    assert u.decision == "manipulation" and u.manipulation.kind == "knock_over"
    assert u.targets[0].cause == "contact face" and not u.targets[0].observable
    assert "now pays" in u.reason
    # at half the budget the sides that stay in view are worth two more views first
    s = _situation(est, {"contact": 0.8, "+x": 0.2}, views_taken=10)
    assert s.gain["act"] is None and s.gain["later"]["knock_over"] > s.gain["now"]["knock_over"]
    u = RuleReasoner().decide(s)
    assert u.decision == "views" and "pays, after 2 more view(s)" in u.reason


def test_a_squat_object_with_half_its_budget_left_is_reoriented_and_says_why():
    s = _situation(_estimate("block"), {"contact": 0.8, "+x": 0.2}, views_taken=5, views_total=10)
    assert s.can_reorient and not s.can_topple and "a grasp from above fits it" in s.text()
    assert s.gain["act"] == "reorient" and s.gain["later"]["reorient"] < 0  # no later: too few views then
    u = RuleReasoner().decide(s)
    assert u.decision == "manipulation" and u.manipulation.kind == "reorient"
    assert "squat" in u.reason and u.targets[0].cause == "contact face"


def test_a_tall_object_with_three_views_left_takes_views_and_says_why():
    s = _situation(_estimate("tall_box"), {"contact": 0.8, "+x": 0.3}, views_taken=17)
    assert s.gain is None  # the re-perception alone would take every view left
    u = RuleReasoner().decide(s)
    assert u.decision == "views" and "only 3 views left, 4 needed" in u.reason


def test_an_object_seen_from_every_side_is_not_manipulated():
    est = _estimate("block")
    c = est.obb_pose[:3, 3]
    every_side = np.concatenate([_ring(8, c), c + 0.3 * np.array([[0, 0, -1.0], [0.3, 0, -0.95], [-0.3, 0, -0.95]])])
    g = _gain(est, len(every_side), 20, ["reorient"], taken=every_side)
    assert g["act"] is None and "views pay more" in g["why"]
    # the contact face was seen (after an earlier manipulation): views, no manipulation
    s = _situation(est, {"contact": 0.05, "+x": 0.3}, seen={"contact": 10.0}, views_taken=11, gain=g)
    u = RuleReasoner().decide(s)
    assert u.decision == "views" and u.manipulation is None


def test_a_squat_object_no_grasp_fits_is_not_manipulated_and_says_why():
    s = _situation(_estimate("block"), {"contact": 0.8, "+x": 0.2}, can_reorient=False, reorient_why="too wide")
    u = RuleReasoner().decide(s)
    assert u.decision == "views" and u.manipulation is None
    assert "squat" in u.reason and "too wide" in u.reason


def test_a_failed_grasp_is_tried_once_more():
    failed = {"kind": "reorient", "outcome": "grasp_failed", "tilt_deg": 0.0, "displacement_m": 0.004}
    s = _situation(_estimate("block"), {"contact": 0.8}, last_manipulation=failed, replan_left=True, views_taken=12)
    u = RuleReasoner().decide(s)
    assert u.decision == "manipulation" and u.manipulation.kind == "reorient" and "grasp failed" in u.reason
    again = RuleReasoner().decide(replace(s, replan_left=False))
    assert not again.reason.startswith("re-plan")


def test_the_face_a_knock_over_exposed_gets_the_supplement_view_first():
    """Rule 2: after a topple, the region it exposed is the target while supplement views
    are left, before any other region or manipulation; then the rules go on as before."""
    exposed = {"name": "exposed", "direction": [1.0, 0.0, 0.0], "omega": 0.6, "observable": True, "n_samples": 3}
    toppled = {"kind": "knock_over", "outcome": "toppled", "tilt_deg": 88.0, "displacement_m": 0.1}
    est = _estimate("tall_box")
    kw = dict(last_manipulation=toppled, exposed=exposed, views_taken=14, manipulations_left=1)
    u = RuleReasoner().decide(_situation(est, {"+y": 0.9, "contact": 0.8}, supplement_left=1, **kw))
    assert u.decision == "views" and [t.region for t in u.targets] == ["exposed"]
    assert u.constraints.n_views == 1 and "exposed" in u.reason and u.targets[0].cause == "contact face"
    u = RuleReasoner().decide(_situation(est, {"+y": 0.9}, seen={"contact": 10.0}, supplement_left=0, **kw))
    assert u.decision == "views" and "exposed" not in u.reason and u.targets[0].region == "+y"


def test_an_unseen_side_gets_views_toward_it():
    u = RuleReasoner().decide(_situation(_estimate("tall_box"), {"+y": 0.9, "-x+y": 0.3}, views_taken=6))
    assert u.decision == "views" and u.targets[0].region == "+y" and u.targets[0].cause == "unseen"
    np.testing.assert_allclose(u.targets[0].direction, [0, 1, 0], atol=1e-9)


def test_a_flat_map_sends_views_to_the_regions_farthest_from_the_views_taken():
    est = _estimate("block")
    flat = {n: 0.04 for n in ("+x", "-x", "+y", "-y", "+x+y", "-x-y")}
    u = RuleReasoner().decide(
        _situation(
            est, flat, seen={"+x": 5.0, "-x": 80.0, "+y": 10.0, "-y": 60.0, "+x+y": 3.0, "-x-y": 2.0}, views_taken=6
        )
    )
    assert u.decision == "views" and [t.region for t in u.targets] == ["-x", "-y"]
    # a clearly more uncertain region still wins over a slightly less viewed one
    u = RuleReasoner().decide(
        _situation(est, {**flat, "+y": 0.5}, seen={"+x": 5.0, "-x": 80.0, "+y": 40.0, "-y": 60.0}, views_taken=6)
    )
    assert u.targets[0].region == "+y"


def test_low_uncertainty_everywhere_stops_early_and_early_knock_waits():
    est = _estimate("tall_box")
    # the bottom was seen (after a knock-over)
    low = _situation(est, {}, observable=lambda d: True, seen={"contact": 20.0})
    for r in low.regions:
        r["omega"] = 0.01
    u = RuleReasoner().decide(low)
    assert u.decision == "stop" and "below" in u.reason
    # a contact face no view has come near counts as hidden even where the map reads it low
    for r in low.regions:
        if r["contact"]:
            r["seen_deg"] = 100.0
    low.views_taken = 14
    low.gain = _gain(est, 14, 20, ["knock_over", "reorient"])
    u = RuleReasoner().decide(low)
    assert u.decision == "manipulation" and "never seen" in u.reason
    # early on the standing object is viewed first: views gain more than a knock-over now
    u = RuleReasoner().decide(_situation(est, {"contact": 0.8, "+x": 0.4}, views_taken=5))
    assert u.decision == "views" and "hidden contact face left hidden: views pay more" in u.reason


def test_a_knock_over_that_slid_is_replanned_once_higher():
    lm = {
        "kind": "knock_over",
        "outcome": "slid",
        "tilt_deg": 3.0,
        "displacement_m": 0.05,
        "contact_height": 0.6,
        "direction": [1.0, 0.0, 0.0],
    }
    u = RuleReasoner().decide(
        _situation(
            _estimate("tall_box"), {"contact": 0.8}, last_manipulation=lm, replan_left=True, manipulations_left=1
        )
    )
    assert u.decision == "manipulation" and u.manipulation.contact_height == pytest.approx(0.75)
    u2 = RuleReasoner().decide(
        _situation(
            _estimate("tall_box"),
            {"contact": 0.8, "+x": 0.3},
            last_manipulation=lm,
            replan_left=False,
            manipulations_left=1,
        )
    )
    assert "re-plan" not in u2.reason


# ------------------------------------------------------------------ the schema
def test_the_schema_rejects_bad_replies():
    ok = {
        "targets": [
            {"region": "+x", "direction": [2.0, 0.0, 0.0], "cause": "unseen", "omega": 0.5, "observable": True}
        ],
        "decision": "views",
        "reason": "r",
        "constraints": {"n_views": 2, "distance_m": 0.3, "min_spacing_m": 0.1},
    }
    assert Understanding.model_validate(ok).targets[0].direction == [1.0, 0.0, 0.0]  # normalised
    bad = [
        {**ok, "decision": "fly"},
        {**ok, "constraints": {"n_views": 40, "distance_m": 0.3, "min_spacing_m": 0.1}},  # too many views
        {**ok, "constraints": {"n_views": 2, "distance_m": 3.0, "min_spacing_m": 0.1}},  # too far
        {**ok, "targets": [{**ok["targets"][0], "direction": [0.0, 0.0, 0.0]}]},
        {**ok, "targets": [{**ok["targets"][0], "direction": [float("nan"), 0.0, 1.0]}]},
        {**ok, "targets": []},  # views without a target
        {**ok, "exec": "import os"},  # no extra fields
        {"decision": "manipulation", "reason": "r", "manipulation": {"kind": "knock_over", "contact_height": 1.5}},
        {
            "decision": "manipulation",
            "reason": "r",
            "manipulation": {"kind": "knock_over", "direction": [0.0, 0.0, 1.0], "contact_height": 0.6},
        },  # no horizontal part
        {"decision": "manipulation", "reason": "r"},
    ]
    for b in bad:
        with pytest.raises(ValidationError):
            Understanding.model_validate(b)


# ------------------------------------------------------------------ viewpoints and the closed loop
@pytest.fixture(scope="module")
def world():
    from air_embodied.world import SimWorld, WorldConfig

    w = SimWorld(WorldConfig(pose_error="exact"))
    w.reset("tall_box")
    yield w
    w.close()


def _object_views(w, n=6):
    c = w.object_pose()[:3, 3] + [0, 0, 0.06]
    out = []
    for az in np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.3:
        p = c + 0.3 * np.array([np.cos(az) * np.cos(0.7), np.sin(az) * np.cos(0.7), np.sin(0.7)])
        o = w.move_camera(look_at(p, c))
        if o.success:
            out.append(o)
    return c, out


@pytest.mark.slow
def test_a_viewpoint_toward_a_named_direction_lands_within_15_degrees(world):
    from air_embodied.splat.gaussians import from_points

    c = world.object_pose()[:3, 3] + [0, 0, 0.06]
    pts = np.random.default_rng(0).normal(size=(2000, 3)) * 0.03 + c
    g = from_points(pts, np.full_like(pts, 0.5), sh_degree=0, opacity=0.3)
    state = build_map(g, c, 0.1, np.eye(4), world.reachable, 0.0, MapConfig())
    for d in ([0.0, -0.6, 0.8], [-0.7, 0.0, 0.7], [0.5, 0.7, 0.5]):
        u = np.asarray(d) / np.linalg.norm(d)
        vps, notes = synthesize_views(
            state, [("t", u)], 1, 0.3, np.zeros((0, 3)), np.eye(4), world.joint_distance, 0.0, FREE, (0.2, 0.4)
        )
        assert vps, notes
        p = vps[0].c2w[:3, 3] - c
        assert np.degrees(np.arccos(p @ u / np.linalg.norm(p))) < 15.0
        assert np.isfinite(vps[0].terms["zeta_rad"]) and world.reachable(vps[0].c2w[None])[0]
        # the camera looks at the object
        np.testing.assert_allclose(vps[0].c2w[:3, 2], -p / np.linalg.norm(p), atol=1e-6)


def _map_state(c: np.ndarray, omega: Callable[[np.ndarray], np.ndarray]):
    """A MapState about ``c`` (0.4 m half-size, 5 cm voxels, no samples, no views taken,
    down -z) whose Omega is ``omega(voxel centres [N,3]) -> [N]``."""
    from air_embodied.agent.mapping import MapState

    vm = VoxelMap.around(c, 0.4, 0.05)
    vm.attrs["omega"] = omega(vm.centers()).reshape(vm.shape).astype(np.float32)
    return MapState(
        vm,
        c,
        0.05,
        np.zeros((0, 3)),
        np.zeros((0, 4, 4)),
        np.zeros(0),
        np.zeros(0, bool),
        [],
        np.array([0.0, 0.0, -1.0]),
    )


def test_a_reachable_view_is_found_below_a_shortlist_of_unreachable_ones():
    """The map's most uncertain voxels toward a target lie low beside the table, out of
    the arm's reach (as after a knock-over): the IK check goes on down the ranking, a chunk
    at a time, each voxel checked once, until a reachable view turns up."""
    c = np.zeros(3)
    state = _map_state(c, lambda p: np.exp(-5.0 * p[:, 2]))  # highest low down
    checked = []

    def joint_distance(poses):
        checked.extend(map(tuple, np.round(poses[:, :3, 3], 6)))
        return np.where(poses[:, 2, 3] >= 0.0, 1.0, np.inf)  # reachable only above the centre

    u = np.array([1.0, 0.0, 0.0])
    vps, notes = synthesize_views(
        state,
        [("low", u), ("low", u)],
        2,
        0.3,
        np.zeros((0, 3)),
        np.eye(4),
        joint_distance,
        -1.0,
        replace(FREE, shortlist=4),
        (0.2, 0.4),
    )
    assert len(vps) == 2 and not notes
    for v in vps:
        p = v.c2w[:3, 3]
        assert p[2] >= 0.0 and np.degrees(np.arccos(p @ u / np.linalg.norm(p))) <= 15.0 + 1e-6
    assert len(checked) == len(set(checked)) > 4  # past the first chunk, no voxel twice
    # a search cut off before the reachable voxels finds none, and says so
    vps, notes = synthesize_views(
        state,
        [("low", u)],
        1,
        0.3,
        np.zeros((0, 3)),
        np.eye(4),
        joint_distance,
        -1.0,
        replace(FREE, shortlist=4, max_ik_checks=4),
        (0.2, 0.4),
    )
    assert not vps and "no reachable viewpoint toward low" in notes[0]


def test_views_the_motion_planner_turned_down_from_here_are_not_picked_again():
    """IK can find a free configuration for a view whose every path collides; asked again
    from the same joints it fails again. A blocked position is not an option; the next
    best is picked, and with every option blocked none is."""
    c = np.zeros(3)
    state = _map_state(c, lambda p: np.exp(3.0 * p[:, 0]))
    u = np.array([1.0, 0.0, 0.0])
    cfg = replace(FREE, cone_wide_deg=())

    def pick(blocked):
        return synthesize_views(
            state,
            [("t", u)],
            1,
            0.3,
            np.zeros((0, 3)),
            np.eye(4),
            lambda p: np.ones(len(p)),
            -1.0,
            cfg,
            (0.2, 0.4),
            blocked,
        )

    first, _ = pick(None)
    p0 = first[0].c2w[:3, 3]
    again, _ = pick(p0[None] + 1e-4)  # within 1 mm of it: the same view
    assert np.linalg.norm(again[0].c2w[:3, 3] - p0) > 0.01
    centers = state.map.centers()
    opts = centers[option_set(centers, c, u, cfg.cone_deg, 0.2, 0.4) & (centers[:, 2] > -1.0 + cfg.min_camera_z)]
    none, notes = pick(opts)
    assert not none and "no reachable viewpoint" in notes[0]


def test_a_view_already_taken_is_no_option_and_the_cone_widens_instead():
    """The loop Table I's agent fell into: the narrow cone holds one reachable voxel, a
    view was taken there (1 cm off the plan, as the arm reaches it), and W_varkappa alone
    picks it again. Within repeat_m of a taken view a voxel is no option, so the cone
    widens to the next reachable one; with every option taken and no wider cone, none is
    picked and the note says why."""
    c = np.zeros(3)
    state = _map_state(c, lambda p: np.exp(3.0 * p[:, 0]))
    centers = state.map.centers()
    u = np.array([1.0, 0.0, 0.0])
    cfg = replace(FREE, max_ik_checks=len(centers))  # every option is asked, however it ranks
    above = centers[:, 2] > -1.0 + cfg.min_camera_z
    narrow = option_set(centers, c, u, cfg.cone_deg, 0.2, 0.4) & above
    wide = option_set(centers, c, u, cfg.cone_wide_deg[0], 0.2, 0.4) & above & ~narrow
    p0 = centers[np.flatnonzero(narrow)[0]]
    q = centers[np.flatnonzero(wide)[0]]

    def reach(poses):  # world = object frame here; only p0 and q can be reached
        at = poses[:, :3, 3]
        near = lambda p: np.linalg.norm(at - p, axis=1) < 1e-6  # noqa: E731
        return np.where(near(p0) | near(q), 1.0, np.inf)

    def pick(taken, cfg):
        return synthesize_views(state, [("t", u)], 1, 0.3, taken, np.eye(4), reach, -1.0, cfg, (0.2, 0.4))

    first, _ = pick(np.zeros((0, 3)), cfg)
    assert np.allclose(first[0].c2w[:3, 3], p0)
    taken = p0[None] + np.array([[0.0, 0.01, 0.0]])
    again, _ = pick(taken, replace(cfg, repeat_m=0.0))
    assert np.allclose(again[0].c2w[:3, 3], p0)  # the repeat the density term lets through
    exact, _ = pick(p0[None], replace(cfg, repeat_m=0.0))
    assert np.allclose(exact[0].c2w[:3, 3], p0)  # 0: the condition is off, even on the spot itself
    moved, _ = pick(taken, cfg)
    assert np.allclose(moved[0].c2w[:3, 3], q) and moved[0].terms["cone_deg"] == cfg.cone_wide_deg[0]
    assert np.linalg.norm(moved[0].c2w[:3, 3] - taken[0]) >= cfg.repeat_m

    none, notes = pick(centers[narrow], replace(cfg, cone_wide_deg=()))
    assert not none and "not a view taken" in notes[0]
    with pytest.raises(ValueError, match="repeat_m"):
        ViewConfig(repeat_m=-0.01)


def test_sphere_options_lie_at_the_framing_distance_the_stated_angle_apart():
    """options="sphere": directions sphere_deg apart (nearest neighbours of a Fibonacci
    lattice stand 1.0-1.2 x that apart), at the distance plus each offset, clipped to the
    shell; "voxels": the map's centres unchanged."""
    c = np.array([0.1, -0.2, 0.05])
    vox = VoxelMap.around(c, 0.4, 0.05).centers()
    cfg = ViewConfig(options="sphere")
    pts = option_points(vox, c, 0.27, (0.2, 0.4), cfg)
    r = np.linalg.norm(pts - c, axis=1)
    assert np.allclose(np.unique(r.round(9)), [0.27, 0.32, 0.37])
    u = (pts[np.isclose(r, 0.27)] - c) / 0.27
    nn = np.degrees(np.arccos(np.clip(np.sort(u @ u.T, axis=1)[:, -2], -1, 1)))
    assert 4.0 < np.median(nn) < 6.5 and nn.max() < 9.0
    assert np.abs(u.mean(0)).max() < 0.01  # spread over the whole sphere
    far = option_points(vox, c, 0.35, (0.2, 0.4), cfg)
    assert np.allclose(np.unique(np.linalg.norm(far - c, axis=1).round(9)), [0.35, 0.40])  # 0.45 clipped onto 0.40
    assert option_points(vox, c, 0.27, (0.2, 0.4), FREE) is vox
    for bad, field in (
        (dict(options="grid"), "options"),
        (dict(sphere_deg=0.0), "sphere_deg"),
        (dict(sphere_radii=()), "sphere_radii"),
    ):
        with pytest.raises(ValueError, match=field):
            ViewConfig(**bad)


def test_on_sphere_options_a_view_goes_where_it_is_asked_not_to_the_nearest_voxel():
    """The voxel centres put a view toward a direction between the map's voxels off it, and
    at whatever distance the voxel has; on the sphere options, with a flat map, the view
    stands within the lattice's spacing of the target direction at the framing distance.
    (The distance of a voxel pick is whatever the grid gives: 2 mm off here, 15 mm on
    `cup`, whose views stood at 0.215 m for a 0.20 m framing distance.)"""
    c = np.zeros(3)
    state = _map_state(c, lambda p: np.ones(len(p)))
    e, a = math.radians(65.0), math.radians(20.0)
    u = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])

    def pick(cfg):
        vps, _ = synthesize_views(
            state, [("t", u)], 1, 0.27, np.zeros((0, 3)), np.eye(4), lambda p: np.ones(len(p)), -1.0, cfg, (0.2, 0.4)
        )
        p = vps[0].c2w[:3, 3] - c
        return math.degrees(math.acos(float(p @ u) / np.linalg.norm(p))), float(np.linalg.norm(p))

    ang_s, r_s = pick(ViewConfig(options="sphere"))
    ang_v, _ = pick(FREE)
    assert ang_s < 4.0 and abs(r_s - 0.27) < 1e-9
    assert ang_v > 2 * ang_s  # 9.5 deg off on the 5 cm voxels


def test_icp_is_trusted_only_along_the_motions_the_seen_surface_constrains():
    """A can seen from one side does not fix a turn about its axis nor a slide along it:
    of a motion made of both and a 3 mm shift toward the camera, only the shift stays.
    Three faces of a box fix every motion: a small one is kept as it is."""
    rng = np.random.default_rng(0)
    th, z = rng.uniform(-1.2, 1.2, 2000), rng.uniform(-0.05, 0.05, 2000)
    can = np.stack([0.03 * np.cos(th), 0.03 * np.sin(th), z], 1)  # axis z through 0, facing +x
    normals = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1)
    drift = make_pose(axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(10.0)), [0.0, 0.0, 0.01])
    T = make_pose(t=[0.003, 0.0, 0.0]) @ drift
    kept, dropped = constrained_motion(T, can, normals, 0.01)
    assert dropped == 2
    assert np.allclose(kept[:3, 3], [0.003, 0.0, 0.0], atol=5e-4)
    assert math.degrees(pose_error(kept, np.eye(4))[1]) < 0.2
    assert constrained_motion(T, can, normals, 0.0) == (T, 0)  # 0: every direction trusted

    u, v = rng.uniform(0, 0.04, (2, 600))
    faces = [np.stack([np.zeros(600), u, v], 1), np.stack([u, np.zeros(600), v], 1), np.stack([u, v, np.zeros(600)], 1)]
    box = np.concatenate(faces)
    box_n = np.repeat(np.eye(3), 600, axis=0)
    small = make_pose(axis_angle(np.array([1.0, 2.0, 3.0]), math.radians(1.0)), [0.002, -0.001, 0.001])
    same, none = constrained_motion(small, box, box_n, 0.01)
    assert none == 0 and np.allclose(same, small)


@pytest.mark.slow
def test_the_closed_loop_cuts_a_2cm_3deg_camera_error_within_two_moves(world):
    from air_embodied.world import SimWorld, WorldConfig

    c, obs = _object_views(world, 6)
    surface = ModelSurface.from_views([RGBD.of(o) for o in obs])
    bad = SimWorld(WorldConfig(pose_error="exact", hand_eye_error=(0.02, 3.0), hand_eye_seed=1))
    bad.reset("tall_box")
    cfg = LoopConfig()
    try:
        D = look_at(c + 0.3 * np.array([0.5, -0.6, 0.62]) / np.linalg.norm([0.5, -0.6, 0.62]), c)
        o = bad.move_camera(D)
        e0 = pose_error(D, bad.true_camera_pose())
        assert e0[0] > 0.015 or np.degrees(e0[1]) > 2.5  # the error is real: the robot believes it is at D
        assert pose_error(D, o.c2w)[0] < 1e-3
        alpha = lambda P: world.render_from(P)[2].astype(float)
        commanded, moves = D, 0
        while True:
            chk = check_view(D, commanded, RGBD.of(o), surface, alpha, moves, cfg)
            if chk.move is None:
                break
            o, commanded, moves = bad.move_camera(chk.move), chk.move, moves + 1
            assert o.success
        t, r = pose_error(D, bad.true_camera_pose())
        assert moves <= 2 and t < cfg.tol_m and np.degrees(r) < cfg.tol_deg, (moves, t, np.degrees(r), chk.record)
        # the aligned pose is the true one, to well within the tolerance
        tt, rr = pose_error(chk.aligned, bad.true_camera_pose())
        assert tt < cfg.tol_m and np.degrees(rr) < cfg.tol_deg
    finally:
        bad.close()
    # air-no-loop does not check, so its camera stays where the error put it
    assert AirNoLoopPlanner().verify_view(None, None, None, None, 0) is None


def test_a_persistent_hand_eye_offset_is_estimated_and_noise_is_not():
    from air_embodied.agent.closed_loop import offset_estimate, training_offset
    from air_embodied.geometry import so3_log

    rng = np.random.default_rng(3)
    cfg = LoopConfig()
    # ICP noise per view
    noise = lambda n: np.concatenate([rng.normal(0, 0.001, (n, 3)), rng.normal(0, np.radians(0.2), (n, 3))], 1)
    assert offset_estimate(list(noise(12)), cfg) is None  # no offset: the reported poses are kept
    true = np.array([0.004, -0.003, 0.001, *(np.radians(1.0) * np.array([0.6, 0.8, 0.0]))])
    assert offset_estimate(list(true + noise(2)), cfg) is None  # too few views to tell
    E = offset_estimate(list(true + noise(10)), cfg)
    assert E is not None
    assert (
        np.linalg.norm(E[:3, 3] - true[:3]) < 0.001 and np.degrees(np.linalg.norm(so3_log(E[:3, :3]) - true[3:])) < 0.2
    )
    # the views are trained with it only when asked to; the estimate is there either way
    corrections = list(true + noise(10))
    used, est = training_offset(corrections, cfg)
    assert used is None and np.allclose(est, offset_estimate(corrections, cfg))
    used, est = training_offset(corrections, replace(cfg, train_offset=True))
    assert used is not None and np.allclose(used, est)


def test_the_hand_eye_error_is_hidden_from_the_robot(world):
    from air_embodied.world import SimWorld, WorldConfig

    bad = SimWorld(WorldConfig(pose_error="exact", hand_eye_error=(0.005, 1.0)))
    bad.reset("tall_box")
    try:
        D = look_at([0.45, 0.25, 0.3], [0.45, 0.0, 0.06])
        a, b = world.move_camera(D), bad.move_camera(D)
        assert pose_error(D, a.c2w)[0] < 1e-3 and pose_error(D, b.c2w)[0] < 1e-3  # both believe they are at D
        t, r = pose_error(D, bad.true_camera_pose())
        assert 0.003 < t < 0.012 and 0.5 < np.degrees(r) < 1.5
        assert pose_error(D, world.true_camera_pose())[0] < 1e-3
        assert not np.array_equal(a.depth, b.depth)
    finally:
        bad.close()


# ------------------------------------------------------------------ episodes
@pytest.mark.slow
def test_air_episode_knocks_tall_box_over_and_sees_its_bottom(tmp_path):
    """Table I's `tall_box` episode (seed 0, 20 views, the default profile). At the smoke
    profile (64 px, a 4 mm TSDF) the face it stood on is at the resolution of the metrics:
    over seeds 0-4 at 16 views, the agent's bottom Completeness ranged from 1.3 mm better
    than Uniform's to 0.3 mm worse, and its PSNR from under the object was behind on two
    of the five, under either path cost."""
    from air_embodied.episode import EpisodeConfig, run_episode

    cfg = dict(object="tall_box", views=20, profile="default", seed=0)
    m = run_episode(EpisodeConfig(planner="air", **cfg), tmp_path / "air", **QUIET)
    u = run_episode(EpisodeConfig(planner="uniform", **cfg), tmp_path / "uniform", **QUIET)
    assert [mv["outcome"] for mv in m["manipulations"]] == ["toppled"]
    assert m["registration_error_mm"] < 3 and m["n_views"] == 20
    # the face it stood on, seen after the knock-over (Table I, seeds 0-2: 0.7-1.0 mm against 4.5-4.9)
    assert m["completeness_bottom"] < 0.5 * u["completeness_bottom"], (
        m["completeness_bottom"],
        u["completeness_bottom"],
    )
    # from under it, the only views that see that face, and over all the views below the
    # object's centre, the agent is ahead (Table I, seeds 0-2: +2.5 to +3.1 dB and +1.9 to
    # +2.1 dB)
    assert m["psnr_bottom"] > u["psnr_bottom"] + 1.0, (m["psnr_bottom"], u["psnr_bottom"])
    assert m["psnr_below"] > u["psnr_below"], (m["psnr_below"], u["psnr_below"])
    log = [json.loads(line) for line in (tmp_path / "air/agent/log.jsonl").read_text().splitlines()]
    decisions = [r for r in log if r["event"] == "decision"]
    assert any(r["understanding"]["decision"] == "manipulation" for r in decisions)
    assert all(r["decision_s"] > 0 and r["map_s"] > 0 for r in decisions)  # timed, not asserted: a target for the bench
    assert any(r["event"] == "view_check" for r in log)
    assert (tmp_path / "air/agent/map_000.npz").exists()
    # its views are candidates: the log says the reasoner's distance did not place them
    views = [json.loads(line) for line in (tmp_path / "air/steps.jsonl").read_text().splitlines()]
    notes = [s["note"] for s in views if s["kind"] == "view" and s.get("note")]
    assert notes and all("reachable candidates" in n and "keep their own" in n for n in notes), notes[:2]
    # the first decision after the knock-over, if the re-perception left views for one, is
    # the supplement view of the exposed face (the rule itself: the crafted test above)
    at = next((i for i, r in enumerate(log) if r["event"] == "outcome"), len(log))  # taken in at the next pick
    after = [r for r in log[at:] if r["event"] == "decision"]
    assert not after or "exposed" in after[0]["understanding"]["reason"]


@pytest.mark.slow
def test_the_agent_pays_for_the_motion_the_robot_then_makes(tmp_path):
    """``air-no-manip`` (the default path cost, the robot's motion time): each decision's
    first view is priced at the time its move then took (the motion planner's estimate
    from the arm's joints is exact in the simulator); a batch's next view, priced from the
    first before the arm moved, is near it."""
    from air_embodied.episode import EpisodeConfig, run_episode

    run_episode(EpisodeConfig(object="tall_box", planner="air-no-manip", views=9, profile="smoke"), tmp_path, **QUIET)
    log = [json.loads(line) for line in (tmp_path / "agent/log.jsonl").read_text().splitlines()]
    steps = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    taken = iter(s for s in steps if s["kind"] == "view")
    decisions = [r for r in log if r["event"] == "decision" and r["viewpoints"]]
    assert len(decisions) >= 2
    for r in decisions:
        for i, vp in enumerate(r["viewpoints"]):
            step = next(taken)
            assert step["candidate"] == vp["candidate"] and "zeta_rad" not in vp
            assert vp["motion_s"] == pytest.approx(step["cost"]["time_s"], abs=1e-6 if i == 0 else 0.15), (i, vp, step)
    notes = [s["note"] for s in steps if s["kind"] == "view" and s.get("note")]
    assert notes and all("paying for the arm's motion time" in n for n in notes), notes[:2]


@pytest.mark.slow
def test_a_killed_air_run_resumes_without_asking_the_reasoner_again(tmp_path, monkeypatch):
    from test_episode import _kill_once, _Killed, assert_same_run, count_calls

    from air_embodied.agent.planner import AirPlanner
    from air_embodied.agent.reasoner import RuleReasoner
    from air_embodied.episode import EpisodeConfig, run_episode

    cfg = EpisodeConfig(object="tall_box", planner="air", views=9, profile="smoke", seed=2)
    ref = run_episode(cfg, tmp_path / "ref", **QUIET)
    n_ref = sum(
        json.loads(x)["event"] == "decision" for x in (tmp_path / "ref/agent/log.jsonl").read_text().splitlines()
    )
    restore = _kill_once(monkeypatch, AirPlanner, "verify_view", lambda self, ctx, *a: len(ctx.trainer.views) == 7)
    with pytest.raises(_Killed):
        run_episode(cfg, tmp_path / "run", **QUIET)
    restore()
    before = sum(
        json.loads(x)["event"] == "decision" for x in (tmp_path / "run/agent/log.jsonl").read_text().splitlines()
    )
    calls = count_calls(monkeypatch, RuleReasoner, "decide")
    again = run_episode(cfg, tmp_path / "run", **QUIET)
    assert calls["n"] == n_ref - before  # the decisions made before the kill are replayed, not recomputed
    assert_same_run(ref, again, tmp_path / "ref", tmp_path / "run")
    log = [json.loads(x) for x in (tmp_path / "run/agent/log.jsonl").read_text().splitlines()]
    assert [r for r in log if r["event"] == "decision"][-1]["decision_index"] == n_ref - 1


def test_repetition_rate_follows_its_definition():
    rep = benchmark_script("repetition")
    u = lambda *v: np.array(v, float) / np.linalg.norm(v)
    a = np.stack([u(1, 0, 0), u(0, 1, 0), u(0, 0, 1), u(1, 1, 1), u(-1, 0, 0)])
    near = a @ make_pose(axis_angle([0, 0, 1], np.radians(10)))[:3, :3].T  # every view 10 deg off: a repeat
    far = a @ make_pose(axis_angle([0, 0, 1], np.radians(40)))[:3, :3].T  # 40 deg: x, y, (1,1,1) and -x move out
    assert rep.repeats(near, a) and not rep.repeats(far, a)
    assert rep.repetition_rate([a, near, far]) == pytest.approx(2 / 3)


def test_the_map_frames_the_object_and_knows_where_views_were_taken():
    from air_embodied.agent.mapping import framing_intrinsics
    from air_embodied.splat.gaussians import from_points

    # the bounding sphere's silhouette spans the image: project its points
    r, d, res = 0.09, 0.3, 32
    K = framing_intrinsics(d, r, res)
    u = np.random.default_rng(0).normal(size=(20000, 3))
    p = u / np.linalg.norm(u, axis=1, keepdims=True) * r + [0, 0, d]  # camera at the origin looking +z
    px = p[:, 0] / p[:, 2] * K[0, 0]
    assert np.abs(px).max() == pytest.approx(res / 2, rel=2e-3)
    # seen_deg: the angle from a region's direction to the nearest view taken
    c = np.array([0.45, 0.0, 0.1])
    pts = np.random.default_rng(1).normal(size=(500, 3)) * 0.02 + c
    g = from_points(pts, np.full_like(pts, 0.5), sh_degree=0, opacity=0.3)
    taken = np.array([c + [0, 0, 0.3], c + 0.3 * np.array([np.cos(0.3), np.sin(0.3), 0.0])])
    state = build_map(g, c, r, np.eye(4), None, 0.0, MapConfig(n_samples=12), taken=taken)
    assert state.region("+z").seen_deg == pytest.approx(0.0, abs=1e-4)
    assert state.region("+x").seen_deg == pytest.approx(np.degrees(0.3), abs=1e-4)
    assert state.region("contact").seen_deg == pytest.approx(90.0, abs=1e-4)  # the side view is 90 deg from down
    assert build_map(g, c, r, np.eye(4), None, 0.0, MapConfig(n_samples=12)).region("+z").seen_deg == 180.0


def test_travel_weight_takes_the_near_one_of_two_nearly_equal_regions_first():
    """The arm's path in the rule's ranking: of two regions whose uncertainty differs by
    6%, the one opposite the camera comes first on the map alone (a weight of 0), the one
    beside it once the turn to it counts (``RuleConfig.travel_weight``, the default); with
    no camera reading the map alone decides."""
    from air_embodied.agent.config import RuleConfig

    s = _situation(
        _estimate("tall_box"), {"-x": 0.32, "+x": 0.30}, manipulation_allowed=False, camera_direction=[1.0, 0.0, 0.0]
    )
    order = lambda u: [t.region for t in u.targets]
    assert order(RuleReasoner(RuleConfig(travel_weight=0.0)).decide(s)) == ["-x", "+x"]
    assert order(RuleReasoner().decide(s)) == ["+x", "-x"]  # the default weighs the path
    assert order(RuleReasoner().decide(replace(s, camera_direction=None))) == ["-x", "+x"]


def test_free_space_synthesis_refuses_the_candidate_option_set():
    """``options="candidates"`` is ``pick_candidates``' work; the free-space synthesis says so."""
    vox = np.zeros((4, 3))
    with pytest.raises(ValueError, match="free-space synthesis takes ViewConfig.options 'voxels' or 'sphere'"):
        option_points(vox, np.zeros(3), 0.27, (0.2, 0.4), ViewConfig(options="candidates"))
