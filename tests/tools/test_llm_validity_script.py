"""benchmarks/llm_validity.py: totals over crafted runs, the row of a real episode's
metrics, and a bad object refused with the reason."""

from __future__ import annotations

import pytest
from helpers import benchmark_script


def _row(decisions, valid, fallbacks, s):
    return {"decisions": decisions, "valid": valid, "fallbacks": fallbacks, "s_per_decision": s}


def test_totals_count_decisions_and_fallbacks_by_kind():
    script = benchmark_script("llm_validity")
    t = script.summarise(
        [_row(4, 4, {}, 10.0), _row(3, 1, {"invalid": 1, "cut_short": 1}, 30.0), _row(1, 0, {"invalid": 1}, 20.0)]
    )
    assert (t["runs"], t["decisions"], t["valid"]) == (3, 8, 5)
    assert t["valid_share"] == pytest.approx(5 / 8)
    assert t["fallbacks"] == {"invalid": 2, "cut_short": 1}
    assert t["s_per_decision_median"] == 20.0
    assert script.summarise([])["decisions"] == 0


@pytest.mark.slow
def test_a_rule_episode_gives_a_row_with_every_decision_valid(tmp_path):
    from air_embodied.episode import EpisodeConfig, run_episode

    script = benchmark_script("llm_validity")
    m = run_episode(
        EpisodeConfig(object="tall_box", planner="air", views=6, profile="smoke", seed=0),
        tmp_path,
        progress=False,
        log=lambda *a: None,
    )
    row = script.run_row("tall_box", 0, m)
    assert row["decisions"] >= 1 and row["valid"] == row["decisions"] and row["fallbacks"] == {}
    assert m["reasoner"] == "rule" and row["s_per_decision"] > 0


def test_an_unknown_object_is_refused_with_the_reason(capsys):
    script = benchmark_script("llm_validity")
    assert script.main(["--model", "smollm2", "--objects", "meshes/textured/model.obj"]) == 2
    assert "no folder in the path names the object" in capsys.readouterr().err
