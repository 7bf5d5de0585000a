"""Pick, turn and place in physics and in the episode: the object ends on the planned face,
the gripper never goes into it, a dropped object is found again, a run killed in the lift
resumes exactly, and the face a squat object stood on gets reconstructed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_episode import QUIET, _kill_once, _Killed, assert_same_run, count_calls
from test_manipulation import runs_against_uniform

from air_embodied import grasps
from air_embodied.episode import EpisodeConfig, run_episode
from air_embodied.geometry import look_at
from air_embodied.perception import RGBD, estimate_object
from air_embodied.world import SimWorld

REORIENT = EpisodeConfig(object="block", planner="uniform-reorient", views=10, profile="smoke", seed=0)


def _perceived(w: SimWorld) -> np.ndarray:
    """The object's points (world) from four views around where it stands."""
    c = np.array([0.45, 0.0, 0.03])
    frames = []
    for az in (200, 160, 250, 110):
        a, e = math.radians(az), math.radians(45)
        o = w.move_camera(
            look_at(c + 0.4 * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]), c)
        )
        if o.success:
            frames.append(RGBD.of(o))
    return estimate_object(frames, support_z=w.table_z).points


def test_a_block_picked_turned_and_put_down_lands_on_the_planned_face():
    w = SimWorld()
    w.reset("block")
    cands, why = grasps.reorientations(_perceived(w), w.table_z)
    assert cands, why
    plan = next(r for r in cands if w.tcp_reachable(r.waypoints, gripper_closed=False))
    res = w.execute_reorientation(plan.waypoints, plan.phases)
    assert res.success and res.grip == "held" and "fingers hold" in res.events, res.detail
    up = res.object_after[:3, :3] @ res.object_before[:3, :3].T @ [0, 0, 1.0]
    assert math.degrees(math.acos(np.clip(up @ plan.expected_up, -1, 1))) < 15.0
    assert abs(math.degrees(math.acos(np.clip(up[2], -1, 1))) - 90.0) < 5.0  # on a side, at rest
    # contact only: MuJoCo's soft contacts give way by a millimetre or two, never more
    assert res.max_penetration_m < 0.003, res.max_penetration_m
    assert res.cost.time_s > 3.0 and res.cost.tool_m > 0.3 and res.settled
    # the arm is back where views start from, the fingers closed as for a view
    assert w.gripper_opening() > 0.7
    w.close()


def test_a_grasp_the_nearest_stand_off_cannot_finish_is_reached_from_another(monkeypatch):
    """After a low view from the far side the arm's joints are such that the stand-off
    configuration nearest them reaches the grasp but not the whole sequence (a joint would
    swing the wrist the other way round at its limit); another of the stand-off's
    configurations finishes it, and it is executed as planned."""
    import air_embodied.world.sim as sim

    w = SimWorld()
    w.reset("block")
    cands, why = grasps.reorientations(_perceived(w), w.table_z)
    assert cands, why
    c = np.array([0.45, 0.0, 0.03])
    a, e = math.radians(30), math.radians(30)
    assert w.move_camera(
        look_at(c + 0.3 * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]), c)
    ).success
    plan = cands[0]
    monkeypatch.setattr(sim, "STANDOFF_BRANCHES", 1)
    assert not w.tcp_reachable(plan.waypoints, gripper_closed=False)
    monkeypatch.undo()
    assert w.tcp_reachable(plan.waypoints, gripper_closed=False)
    res = w.execute_reorientation(plan.waypoints, plan.phases)
    assert res.success and res.grip == "held", res.detail
    up = res.object_after[:3, :3] @ res.object_before[:3, :3].T @ [0, 0, 1.0]
    assert math.degrees(math.acos(np.clip(up @ plan.expected_up, -1, 1))) < 15.0
    assert res.max_penetration_m < 0.003, res.max_penetration_m
    w.close()


@pytest.fixture(scope="module")
def reorient_runs(tmp_path_factory):
    return runs_against_uniform(tmp_path_factory, REORIENT, "reorient")


@pytest.mark.slow
def test_uniform_reorient_shows_the_face_a_squat_block_stood_on(reorient_runs):
    d, m, base = reorient_runs
    [mv] = m["manipulations"]
    assert mv["kind"] == "reorient" and mv["outcome"] == "reoriented" and mv["grip"] == "held", mv
    assert mv["registration_error_mm"] <= 5.0 and mv["registration_error_deg"] <= 3.0
    assert mv["cost"]["time_s"] > 3.0 and mv["cost"]["joint_rad"] > 1.0
    assert m["completeness_bottom"] < 0.5 * base["completeness_bottom"], (
        m["completeness_bottom"],
        base["completeness_bottom"],
    )
    assert m["fscore"] > base["fscore"]
    steps = [json.loads(line) for line in (d / "reorient/steps.jsonl").read_text().splitlines()]
    [s] = [s for s in steps if s.get("kind") == "manipulation"]
    assert s["phases"][:3] == ["standoff", "grasp", "lift"] and len(s["phases"]) == len(s["waypoints"])
    assert s["grasp"]["width_m"] < grasps.GRIPPER.max_width and s["true_max_penetration_m"] < 0.003


@pytest.mark.slow
def test_killed_during_the_lift_resumes_bit_identically(tmp_path, monkeypatch, reorient_runs):
    d, ref, _ = reorient_runs
    restore = _kill_once(monkeypatch, SimWorld, "_holding", lambda self: True)  # first asked right after the lift
    with pytest.raises(_Killed):
        run_episode(REORIENT, tmp_path / "run", **QUIET)
    restore()
    calls = count_calls(monkeypatch, SimWorld, "execute_reorientation")
    again = run_episode(REORIENT, tmp_path / "run", **QUIET)
    assert calls["n"] == 1  # the interrupted pick is executed again from the state before it
    assert_same_run(ref, again, d / "reorient", tmp_path / "run")
    assert again["manipulations"] == ref["manipulations"]


@pytest.mark.slow
def test_an_object_dropped_during_the_turn_is_reported_and_found_again(tmp_path, monkeypatch):
    """A gripper fault: the fingers let go as the turn begins. The gripper's reading (closed
    on nothing) says so, and the episode looks for the object without the plan's prior and registers it."""
    orig = SimWorld._holding
    asked = {"n": 0}

    def failing(self):
        asked["n"] += 1
        if asked["n"] == 2:  # the first check in the turn: the fingers let go, then close again on nothing
            grip = self.d.ctrl[self.grip_act]
            self.d.ctrl[self.grip_act] = 0.0
            self._step(0.4)
            self.d.ctrl[self.grip_act] = grip
            self._step(0.5)
        return orig(self)

    monkeypatch.setattr(SimWorld, "_holding", failing)
    m = run_episode(REORIENT, tmp_path / "drop", **QUIET)
    [mv] = m["manipulations"][:1]
    assert mv["grip"] == "dropped" and mv["outcome"] == "dropped", mv
    assert mv["true_tilt_deg"] < 60  # it fell from the fingers before the turn got far
    assert "registration_fitness" in mv  # found again and registered (accepted or refused, never lost)
    steps = [json.loads(line) for line in (tmp_path / "drop/steps.jsonl").read_text().splitlines()]
    assert any("left the fingers" in e for s in steps if s.get("kind") == "manipulation" for e in s["events"])
