"""Manipulation in the episode: a knock-over executed in physics, re-perception and
registration into the object frame, faces revealed and scored, exact resume, and
planners that never see ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_episode import QUIET, _kill_once, _Killed, assert_same_run, count_calls

from air_embodied.episode import EpisodeConfig, run_episode
from air_embodied.episode import reperception as rp
from air_embodied.world import SimWorld

KNOCK = EpisodeConfig(object="tall_box", planner="uniform-knock", views=16, profile="smoke", seed=3)


def runs_against_uniform(tmp_path_factory, cfg: EpisodeConfig, name: str):
    """(folder, metrics of ``cfg``'s run in folder/name, metrics of ``uniform`` on the same seed)."""
    d = tmp_path_factory.mktemp(name)
    acting = run_episode(cfg, d / name, **QUIET)
    without = run_episode(EpisodeConfig(**{**cfg.__dict__, "planner": "uniform"}), d / "uniform", **QUIET)
    return d, acting, without


@pytest.fixture(scope="module")
def knock_runs(tmp_path_factory):
    return runs_against_uniform(tmp_path_factory, KNOCK, "knock")


@pytest.mark.slow
def test_knock_over_topples_registers_and_reveals_the_bottom(knock_runs):
    d, m, base = knock_runs
    assert m["n_views"] == 16 and m["stop_reason"] is None
    [mv] = m["manipulations"]
    assert mv["kind"] == "knock_over" and mv["outcome"] == "toppled"
    assert mv["true_tilt_deg"] > 60 and mv["tilt_deg"] > 60
    assert m["registration_error_mm"] <= 3.0 and m["registration_error_deg"] <= 2.0, (
        m["registration_error_mm"],
        m["registration_error_deg"],
    )
    # the newly exposed face is learned and scored
    assert m["psnr_below"] > base["psnr_below"], (m["psnr_below"], base["psnr_below"])
    assert m["completeness_bottom"] < 0.7 * base["completeness_bottom"], (
        m["completeness_bottom"],
        base["completeness_bottom"],
    )
    assert base["manipulations"] == []
    steps = [json.loads(line) for line in (d / "knock/steps.jsonl").read_text().splitlines()]
    manip = [s for s in steps if s.get("kind") == "manipulation"]
    assert len(manip) == 1 and manip[0]["cost"]["tool_m"] > 0.1 and manip[0]["settled"]
    assert [s["kind"] for s in steps].count("reperception") == KNOCK.reperception_views
    assert manip[0]["cost"]["time_s"] > 1.0 and manip[0]["settle_s"] > 0  # the push and the settling take robot time
    # every motion counted
    assert abs(sum(s["cost"]["time_s"] for s in steps if "cost" in s) - m["motion_cost"]["time_s"]) < 1e-6
    est = [json.loads(line) for line in (d / "knock/estimates.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in est] == ["initial", "registration"]
    assert not np.allclose(est[1]["T_world_object"], np.eye(4), atol=0.01)


@pytest.mark.slow
def test_a_finished_episode_rescored_with_the_same_evaluation_gives_its_metrics(knock_runs, tmp_path, capsys):
    import shutil

    from air_embodied.cli import main
    from air_embodied.episode.rescore import RescoreError, rescore

    d, m, _ = knock_runs
    run = tmp_path / "knock"
    shutil.copytree(d / "knock", run)
    (run / "renders.png").unlink()
    assert main(["rescore", str(tmp_path)]) == 0
    assert "1 finished episode" in capsys.readouterr().out
    r = json.loads((run / "metrics.json").read_text())
    assert json.loads((run / "metrics_asrun.json").read_text()) == m  # the metrics as run are kept
    for k in ("psnr", "ssim", "psnr_below", "psnr_bottom", "acr"):
        assert abs(r[k] - m[k]) < 1e-4, (k, r[k], m[k])  # every checkpoint's model, against ground truth rendered again
    for k in ("accuracy", "completeness", "completeness_bottom", "fscore"):
        assert abs(r[k] - m[k]) < 1e-6, (k, r[k], m[k])
    assert [c["n_views"] for c in r["curve"]] == [c["n_views"] for c in m["curve"]]
    assert np.allclose([c["psnr"] for c in r["curve"]], [c["psnr"] for c in m["curve"]], atol=1e-4)
    assert r["rescored"]["changed"] == {} and r["registration_error_mm"] == m["registration_error_mm"]
    assert (run / "renders.png").exists()
    # a second rescore keeps the metrics as first run
    rescore(run, log=lambda *a: None)
    assert json.loads((run / "metrics_asrun.json").read_text()) == m
    # an incomplete run is refused, naming it
    (run / "checkpoints/model_002.pt").unlink()
    with pytest.raises(RescoreError, match="checkpoints but"):
        rescore(run)
    shutil.copytree(d / "knock", tmp_path / "other")
    assert main(["rescore", str(tmp_path)]) == 2  # the others are rescored, the incomplete one named
    err = capsys.readouterr().err
    assert "1 of 2 episode(s) not rescored" in err and str(run) in err
    assert (tmp_path / "other/metrics_asrun.json").exists()
    assert main(["rescore", str(tmp_path / "nothing")]) == 2
    assert "not a directory" in capsys.readouterr().err


@pytest.mark.slow
def test_frames_after_the_knock_are_stored_in_the_object_frame(knock_runs):
    """Depth of every frame, back-projected with the pose in transforms.json, lands on the
    ground-truth mesh at the object's *initial* pose; the world pose beside it on the mesh
    where the object lies now."""
    import trimesh

    from air_embodied.dataset import load_frames
    from air_embodied.geometry import backproject

    d, m, _ = knock_runs
    frames, K = load_frames(d / "knock/capture")
    data = json.loads((d / "knock/capture/transforms.json").read_text())
    obj = json.loads((d / "knock/capture/object.json").read_text())
    from air_embodied.world import get_object

    mesh = get_object("tall_box").trimesh()
    mesh.apply_transform(np.asarray(obj["pose"]))  # the initial pose (written at setup)
    kinds = [fr["extra"]["kind"] for fr in data["frames"]]
    assert kinds.count("reperception") == 3
    for fr, rec in zip(frames, data["frames"]):
        pts = backproject(fr.depth, K, fr.c2w, fr.mask)
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts[:: max(1, len(pts) // 200)])
        assert np.median(dist) < 0.003, (rec["extra"]["kind"], np.median(dist))
    after = [fr for fr, rec in zip(frames, data["frames"]) if rec["extra"]["kind"] == "reperception"]
    world = np.asarray(data["frames"][kinds.index("reperception")]["world_transform_matrix"]) @ np.diag(
        [1.0, -1, -1, 1]
    )
    assert not np.allclose(world, after[0].c2w, atol=0.01)  # the object moved: the frames differ


@pytest.mark.slow
def test_squat_object_is_not_knocked_over_and_the_log_says_why(tmp_path):
    lines = []
    m = run_episode(
        EpisodeConfig(object="block", planner="uniform-knock", views=8, profile="smoke"),
        tmp_path,
        progress=False,
        log=lines.append,
    )
    assert m["manipulations"] == [] and m["n_views"] == 8
    assert any("squat" in line for line in lines), lines
    steps = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    assert any("squat" in (s.get("note") or "") for s in steps)


RESUME = EpisodeConfig(object="tall_box", planner="uniform-knock", views=10, profile="smoke", seed=3)


@pytest.fixture(scope="module")
def resume_ref(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume")
    return d, run_episode(RESUME, d / "ref", **QUIET)


@pytest.mark.slow
@pytest.mark.parametrize("kill_in", ["manipulation", "after_manipulation", "reperception_window", "after_registration"])
def test_killed_around_a_manipulation_resumes_bit_identically(tmp_path, monkeypatch, resume_ref, kill_in):
    from air_embodied.dataset import DatasetWriter
    from air_embodied.episode.manipulation import ManipulationChain

    d, ref = resume_ref
    assert ref["manipulations"] and ref["manipulations"][0]["outcome"] == "toppled"
    if kill_in == "manipulation":  # the object is falling, nothing of it recorded yet
        restore = _kill_once(monkeypatch, SimWorld, "_settle", lambda self: True)
    elif kill_in == "after_manipulation":
        restore = _kill_once(monkeypatch, ManipulationChain, "reperceive", lambda self, *a: True)
    elif kill_in == "reperception_window":  # a re-perception view journaled, not yet in the dataset
        restore = _kill_once(monkeypatch, DatasetWriter, "add", lambda self, *a, **k: len(self) == 6)
    else:
        orig = rp.outcome
        fired = []

        def dying(*a):
            if not fired:
                fired.append(1)
                raise _Killed("outcome")
            return orig(*a)

        monkeypatch.setattr(rp, "outcome", dying)
        restore = lambda: monkeypatch.setattr(rp, "outcome", orig)
    with pytest.raises(_Killed):
        run_episode(RESUME, tmp_path / "run", **QUIET)
    restore()
    calls = count_calls(monkeypatch, SimWorld, "execute_trajectory")
    again = run_episode(RESUME, tmp_path / "run", **QUIET)
    assert calls["n"] == (1 if kill_in == "manipulation" else 0)  # a finished manipulation is never repeated
    assert_same_run(ref, again, d / "ref", tmp_path / "run")
    assert again["manipulations"] == ref["manipulations"]


class _LyingWorld(SimWorld):
    """Ground truth that is wrong: the object is reported 4 cm off, turned, and twice its
    size. Only evaluation reads these, so the run's decisions must not change."""

    def object_pose(self):
        from air_embodied.geometry import axis_angle, make_pose

        return make_pose(axis_angle((0, 0, 1), 0.4), (0.04, -0.03, 0.0)) @ super().object_pose()

    def object_mesh_world(self):
        m = super().object_mesh_world()
        m.apply_scale(2.0)
        return m


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["uniform-knock", "uncertainty"])
def test_planners_and_episode_never_read_ground_truth(tmp_path, monkeypatch, planner):
    from air_embodied.episode.loop import Episode
    from air_embodied.world import CameraConfig, WorldConfig
    from air_embodied.world.objects import TexturedMesh

    cfg = EpisodeConfig(
        object="tall_box", planner=planner, views=10 if planner == "uniform-knock" else 7, profile="smoke", seed=1
    )
    honest = run_episode(cfg, tmp_path / "honest", **QUIET)
    monkeypatch.setattr(
        TexturedMesh, "extents", property(lambda self: 2.0 * (self.vertices.max(0) - self.vertices.min(0)))
    )
    ep = Episode(cfg, tmp_path / "lying", world=_LyingWorld(WorldConfig(camera=CameraConfig(64, 64))), **QUIET)
    lied = ep.run()
    ep.world.close()
    steps = lambda d: [json.loads(line) for line in (d / "steps.jsonl").read_text().splitlines()]
    a, b = steps(tmp_path / "honest"), steps(tmp_path / "lying")
    assert [s.get("requested") for s in a] == [s.get("requested") for s in b]
    assert [s.get("kind") for s in a] == [s.get("kind") for s in b]
    assert [mv["tilt_deg"] for mv in honest["manipulations"]] == [mv["tilt_deg"] for mv in lied["manipulations"]]
    assert lied["chamfer"] != honest["chamfer"]  # the lie did reach evaluation
