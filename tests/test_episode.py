"""Episodes end to end (smoke profile): every planner improves on the 4-view start, the
run directory is complete, and a killed run resumes to the same final state."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import assert_same_run

from air_embodied.episode import Episode, EpisodeConfig, run_episode

KEYS = (
    "psnr",
    "ssim",
    "lpips",
    "psnr_below",
    "ssim_below",
    "psnr_bottom",
    "n_test_bottom",
    "accuracy",
    "completeness",
    "completeness_bottom",
    "chamfer",
    "fscore",
    "acr",
    "n_views",
    "wall_s",
    "curve",
    "manipulations",
    "motion_cost",
    "registration_error_mm",
    "registration_error_deg",
    "failed_views",
    "stop_reason",
)
QUIET = dict(progress=False, log=lambda *a: None)


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["random", "uniform", "uncertainty", "fisherrf"])
def test_smoke_episode_beats_the_initial_views(tmp_path, planner):
    m = run_episode(
        EpisodeConfig(object="tall_box", planner=planner, views=8, profile="smoke"), tmp_path / planner, **QUIET
    )
    for k in KEYS:
        assert k in m
    assert m["n_views"] == 8 and m["stop_reason"] is None
    assert m["curve"][0]["n_views"] == 4 and m["curve"][-1]["n_views"] == 8
    # more than the initial views alone give: better images and geometry
    assert m["curve"][-1]["psnr"] > m["curve"][0]["psnr"] + 0.3, m["curve"]
    assert m["lpips"] is None or 0 <= m["lpips"] <= 1
    assert 0 < m["chamfer"] < 0.005 and 0.5 < m["fscore"] <= 1
    assert m["manipulations"] == [] and m["registration_error_mm"] is None
    out = tmp_path / planner
    for f in (
        "metrics.json",
        "gaussians.ply",
        "curve.png",
        "renders.png",
        "capture/transforms.json",
        "capture/object.json",
        "steps.jsonl",
        "estimates.jsonl",
    ):
        assert (out / f).exists(), f
    frames = json.loads((out / "capture/transforms.json").read_text())["frames"]
    assert len(frames) == 8
    steps = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
    # the cost of every motion is recorded, and the totals are their sum
    assert abs(sum(s["cost"]["joint_rad"] for s in steps if "cost" in s) - m["motion_cost"]["joint_rad"]) < 1e-6
    assert m["motion_cost"]["joint_rad"] > 0 and m["motion_cost"]["tool_m"] > 0 and m["motion_cost"]["time_s"] > 0


@pytest.mark.slow
def test_initial_views_chamfer_is_worse_than_a_full_episode(tmp_path):
    """The episode's geometry figure is sensitive to the added views (not just the start)."""
    short = run_episode(
        EpisodeConfig(object="tall_box", planner="uniform", views=5, profile="smoke"), tmp_path / "short", **QUIET
    )
    full = run_episode(
        EpisodeConfig(object="tall_box", planner="uniform", views=10, profile="smoke"), tmp_path / "full", **QUIET
    )
    assert full["completeness"] < short["completeness"] and full["psnr"] > short["psnr"]


class _Killed(Exception):
    pass


def _kill_once(monkeypatch, owner, name: str, when):
    """Make ``owner.name`` raise _Killed the first time ``when(self)`` holds at a call."""
    orig = getattr(owner, name)
    fired = {"n": 0}

    def dying(self, *a, **k):
        if not fired["n"] and when(self, *a):
            fired["n"] += 1
            raise _Killed(name)
        return orig(self, *a, **k)

    monkeypatch.setattr(owner, name, dying)
    return lambda: monkeypatch.setattr(owner, name, orig)


def count_calls(monkeypatch, owner, name: str) -> dict:
    orig = getattr(owner, name)
    calls = {"n": 0}

    def counted(self, *a, **k):
        calls["n"] += 1
        return orig(self, *a, **k)

    monkeypatch.setattr(owner, name, counted)
    return calls


@pytest.mark.slow
@pytest.mark.parametrize("kill_in", ["train", "window", "initial"])
def test_killed_run_resumes_to_the_same_final_state(tmp_path, monkeypatch, kill_in):
    from air_embodied.dataset import DatasetWriter
    from air_embodied.splat.trainer import Trainer
    from air_embodied.world import SimWorld

    cfg = EpisodeConfig(object="tall_box", planner="random", views=7, profile="smoke", seed=4)
    ref = run_episode(cfg, tmp_path / "ref", **QUIET)
    if kill_in == "train":  # while training on the 6th view
        restore = _kill_once(monkeypatch, Trainer, "train", lambda self, *a: len(self.views) == 6)
    elif kill_in == "window":  # the capture is journaled, its frame not yet in the dataset
        restore = _kill_once(monkeypatch, DatasetWriter, "add", lambda self, *a: len(self) == 5)
    else:  # after 2 of the initial views
        restore = _kill_once(
            monkeypatch,
            SimWorld,
            "move_camera",
            lambda self, *a: len(list((tmp_path / "run" / "journal").glob("*capture*"))) == 2,
        )
    with pytest.raises(_Killed):
        run_episode(cfg, tmp_path / "run", **QUIET)
    restore()
    journal = lambda d: len(list((d / "journal").glob("*capture*")))
    done = journal(tmp_path / "run")
    calls = count_calls(monkeypatch, SimWorld, "move_camera")
    again = run_episode(cfg, tmp_path / "run", **QUIET)
    assert calls["n"] == journal(tmp_path / "ref") - done  # nothing captured before the kill is captured again
    assert_same_run(ref, again, tmp_path / "ref", tmp_path / "run")


@pytest.mark.slow
def test_a_different_run_in_the_same_directory_is_refused(tmp_path):
    run_episode(EpisodeConfig(object="tall_box", planner="uniform", views=5, profile="smoke"), tmp_path, **QUIET)
    with pytest.raises(ValueError, match="different run"):
        Episode(EpisodeConfig(object="tall_box", planner="random", views=5, profile="smoke"), tmp_path, progress=False)


@pytest.mark.slow
def test_failed_views_cost_no_budget_and_the_attempts_are_capped(tmp_path):
    from air_embodied.episode.loop import MAX_REJECTED
    from air_embodied.episode.planners import register_planner, unregister_planner
    from air_embodied.planners.base import Decision, Planner, ViewAction

    @register_planner
    class _Unreachable(Planner):
        name = "_test_unreachable"

        def select(self, ctx, k=1):
            eye = np.array([2.0, 0.0, 0.5])  # 2 m away: beyond the arm's reach
            from air_embodied.geometry import look_at

            return Decision([ViewAction(look_at(eye, ctx.center), None)])

    try:
        lines = []
        m = run_episode(
            EpisodeConfig(object="tall_box", planner="_test_unreachable", views=6, profile="smoke"),
            tmp_path,
            progress=False,
            log=lines.append,
        )
    finally:
        unregister_planner("_test_unreachable")
    assert m["n_views"] == 4  # the initial views only: no failed view was counted
    assert m["failed_views"] == 4 * 6 and "picks without filling the budget" in m["stop_reason"]
    assert m["rejected_picks"] == 4 * 6 * MAX_REJECTED  # the motion planner said no first, each time
    steps = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    assert sum(1 for s in steps if s.get("kind") == "view" and not s["success"]) == 24
    assert all(s["failure"] == "unreachable" for s in steps if s.get("kind") == "view")
    assert any("stopped with 4 of 6 views" in line for line in lines)


@pytest.mark.slow
# candidate views (a baseline's, the agent's by default); free-space views (the paper's Stage II)
@pytest.mark.parametrize("planner", ["uniform", "air", "air-no-manip-voxels"])
def test_picks_the_motion_planner_turns_down_are_not_executed(tmp_path, planner):
    """A pick with no motion from where the arm is (the motion planner's answer) is not
    executed: no failed attempt, the planner picks again (a candidate or a free-space
    view), the budget is filled, and the count is reported. The real
    motion planner may turn down picks of its own (the agent's free-space views can be out
    of the arm's reach, and which ones it picks depends on the model, so on the machine's
    rounding): those count too, and only the test's three are asserted by name."""
    from air_embodied.world import CameraConfig, Failure, SimWorld, WorldConfig

    class _Blocked(SimWorld):
        """Turns down the first three picks after the initial views, as if every path
        collided; records what it was asked to execute."""

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.turned_down, self.since_move, self.violations = [], [], 0

        def plan_camera(self, c2w):
            if len(self.turned_down) < 3:
                self.turned_down.append(np.asarray(c2w).copy())
                self.since_move.append(self.turned_down[-1])
                return Failure.COLLISION, "every path collides (test)"
            return super().plan_camera(c2w)

        def move_camera(self, c2w):
            self.violations += any(np.allclose(c2w, t) for t in self.since_move)  # asked to do what it turned down
            self.since_move = []
            return super().move_camera(c2w)

    cfg = EpisodeConfig(object="tall_box", planner=planner, views=7, profile="smoke")
    world = _Blocked(WorldConfig(camera=CameraConfig(64, 64)))
    ep = Episode(cfg, tmp_path, world=world, **QUIET)
    try:
        m = ep.run()
    finally:
        world.close()
    assert m["n_views"] == 7 and m["failed_views"] == 0
    assert len(world.turned_down) == 3 and world.violations == 0
    steps = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    rejected = [r for s in steps for r in s.get("rejected", [])]
    assert m["rejected_picks"] == len(rejected) and all(r["failure"] == "collision" for r in rejected)
    assert sum(r["detail"].endswith("(test)") for r in rejected) == 3
    assert all((r["candidate"] is None) == (planner == "air-no-manip-voxels") for r in rejected)
    if planner != "uniform":  # a turned-down view changes nothing the map is built from: it is not built again
        decisions = [json.loads(line) for line in (tmp_path / "agent" / "log.jsonl").read_text().splitlines()]
        built = [d["n_views"] for d in decisions if d["event"] == "decision" and not d["map_reused"]]
        assert len(set(built)) == len(built)  # one map per state of the model
        assert any(d["event"] == "decision" and d["map_reused"] for d in decisions)  # and a decision again on one
