"""benchmarks/reorientation.py: outcomes counted by kind from crafted rows, and one real
episode row."""

from __future__ import annotations

import pytest
from helpers import benchmark_script


def _mv(outcome, time_s=10.0, kind="reorient"):
    return {
        "kind": kind,
        "outcome": outcome,
        "grip": "held",
        "turn_deg": -80.0,
        "tilt_deg": 80.0,
        "registration_refused": False,
        "registration_error_mm": 0.1,
        "registration_error_deg": 0.2,
        "true_tilt_deg": 85.0,
        "robot_time_s": time_s,
        "tool_m": 1.0,
        "max_penetration_mm": 1.0,
    }


def test_the_share_reoriented_counts_only_objects_a_grasp_fitted(capsys):
    bench = benchmark_script("reorientation")
    row = lambda obj, seed, mvs, why=None: {
        "object": obj,
        "planner": "uniform-reorient",
        "seed": seed,
        "manipulations": mvs,
        "no_manipulation": why,
    }
    rows = [
        row("a", 0, [_mv("reoriented", 12.0)]),
        row("a", 1, [_mv("grasp_failed", 6.0), _mv("reoriented", 14.0)]),  # the retry decides
        row("b", 0, [_mv("dropped", 8.0)]),
        row("c", 0, [], "the object is at least 120 mm wide"),  # none offered: not in the share
    ]
    s = bench.report(rows)["uniform-reorient"]
    assert s["episodes"] == 4 and s["offered"] == 3
    assert s["share_reoriented_of_offered"] == pytest.approx(2 / 3)
    assert s["outcomes"] == {"reoriented": 2, "dropped": 1, "none offered": 1}
    assert s["median_robot_time_s"] == 12.0  # of the four manipulations executed: 6, 8, 12, 14
    out = capsys.readouterr().out
    assert "after 1 failed grasp(s)" in out and "120 mm wide" in out


@pytest.mark.slow
def test_one_episode_row_reads_the_outcome_and_the_truth(tmp_path):
    bench = benchmark_script("reorientation")
    row = bench.run_one(("block", "uniform-reorient", 0, "smoke", 10, str(tmp_path)))
    [mv] = row["manipulations"]
    assert mv["kind"] == "reorient" and mv["outcome"] == "reoriented" and mv["true_tilt_deg"] > 60
    assert mv["robot_time_s"] > 3 and mv["max_penetration_mm"] < 3.0
    # --keep: the episode's folder stays, its journal with the manipulation in it
    kept = tmp_path / "block" / "uniform-reorient" / "seed0"
    assert any(p.name.endswith("_manipulation.pkl") for p in (kept / "journal").iterdir())
    assert (kept / "steps.jsonl").exists()
