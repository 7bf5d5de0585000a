"""Episodes end to end (smoke profile): every planner improves on the 4-view start, the
run directory is complete, and a killed run resumes to the same final state."""

from __future__ import annotations

import json

import pytest
import torch

from air_embodied.episode import Episode, EpisodeConfig, run_episode
from air_embodied.splat.ply import load_ply

KEYS = ("psnr", "ssim", "lpips", "accuracy", "completeness", "chamfer", "fscore", "acr", "n_views", "wall_s", "curve")


@pytest.mark.parametrize("planner", ["random", "uniform", "uncertainty", "fisherrf"])
def test_smoke_episode_beats_the_initial_views(tmp_path, planner):
    m = run_episode(EpisodeConfig(object="tall_box", planner=planner, views=8, profile="smoke"), tmp_path / planner, progress=False)
    for k in KEYS:
        assert k in m
    assert m["n_views"] == 8
    assert m["curve"][0]["n_views"] == 4 and m["curve"][-1]["n_views"] == 8
    assert m["curve"][-1]["psnr"] > m["curve"][0]["psnr"], m["curve"]
    assert m["lpips"] is None or 0 <= m["lpips"] <= 1
    assert 0 < m["chamfer"] < 0.02 and 0 < m["fscore"] <= 1
    out = tmp_path / planner
    for f in ("metrics.json", "gaussians.ply", "curve.png", "renders.png", "capture/transforms.json", "capture/object.json", "steps.jsonl"):
        assert (out / f).exists(), f
    assert len(json.loads((out / "capture/transforms.json").read_text())["frames"]) == 8


class _Killed(Exception):
    pass


@pytest.mark.parametrize("kill_in", ["train", "capture", "initial"])
def test_killed_run_resumes_to_the_same_final_state(tmp_path, monkeypatch, kill_in):
    cfg = EpisodeConfig(object="tall_box", planner="random", views=7, profile="smoke", seed=4)
    ref = run_episode(cfg, tmp_path / "ref", progress=False)

    # kill after the 6th view was captured (during its training, or right after capture),
    # or after 2 of the 4 initial views
    target = {"train": "_train_step", "capture": "_grow", "initial": "_capture"}[kill_in]
    at = 2 if kill_in == "initial" else 6
    orig = getattr(Episode, target)
    calls = {"n": 0}

    def dying(self, *a, **k):
        if len(self.writer) == at:
            calls["n"] += 1
            raise _Killed()
        return orig(self, *a, **k)

    monkeypatch.setattr(Episode, target, dying)
    with pytest.raises(_Killed):
        run_episode(cfg, tmp_path / "run", progress=False)
    monkeypatch.setattr(Episode, target, orig)
    frames_before = len(json.loads((tmp_path / "run/capture/transforms.json").read_text())["frames"])
    assert frames_before == at
    again = run_episode(cfg, tmp_path / "run", progress=False)
    assert len(json.loads((tmp_path / "run/capture/transforms.json").read_text())["frames"]) == 7  # nothing re-captured
    a, b = load_ply(tmp_path / "ref/gaussians.ply"), load_ply(tmp_path / "run/gaussians.ply")
    for k, v in a.params().items():
        assert torch.equal(v, getattr(b, k)), k
    for k in ("psnr", "ssim", "chamfer", "fscore", "acr"):
        assert again[k] == ref[k], k
    assert [c["psnr"] for c in again["curve"]] == [c["psnr"] for c in ref["curve"]]


def test_a_different_run_in_the_same_directory_is_refused(tmp_path):
    run_episode(EpisodeConfig(object="tall_box", planner="uniform", views=5, profile="smoke"), tmp_path, progress=False)
    with pytest.raises(ValueError, match="different run"):
        Episode(EpisodeConfig(object="tall_box", planner="random", views=5, profile="smoke"), tmp_path, progress=False)
