"""Benchmark aggregation: the table is mean ± std over seeds of what the episodes wrote."""

from __future__ import annotations

import csv

import pytest

from air_embodied.bench import summarise
from air_embodied.cli import main


def _result(obj, planner, seed, psnr, chamfer):
    return {
        "object": obj,
        "planner": planner,
        "seed": seed,
        "psnr": psnr,
        "ssim": 0.9,
        "lpips": None,
        "accuracy": chamfer,
        "completeness": chamfer,
        "chamfer": chamfer,
        "fscore": 0.8,
        "fscore_tau": 0.005,
        "acr": 1.0,
        "wall_s": 10.0,
        "select_s_mean": 0.5,
        "curve": [{"n_views": 4, "psnr": psnr - 1}, {"n_views": 5, "psnr": psnr}],
    }


def test_summary_table_is_mean_and_std_over_seeds(tmp_path):
    results = [
        _result("cup", "random", 0, 20.0, 0.002),
        _result("cup", "random", 1, 22.0, 0.004),
        _result("cup", "uniform", 0, 25.0, 0.001),
    ]
    table = summarise(results, tmp_path)
    row = next(line for line in table.splitlines() if line.startswith("| cup | random |"))
    assert "21.00 ± 1.00" in row  # PSNR mean ± population std of 20 and 22
    assert "3.00 ± 1.00" in row  # Chamfer in mm
    assert "n/a" in row  # PSNR bottom absent stays n/a
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    r = next(r for r in rows if r["object"] == "cup" and r["planner"] == "random")
    assert float(r["psnr_mean"]) == pytest.approx(21.0) and float(r["chamfer_std"]) == pytest.approx(0.001)
    assert any(r["object"] == "all" and r["planner"] == "uniform" for r in rows)
    md = (tmp_path / "results.md").read_text()
    assert md.count("| all |") == 4  # the main table and the diagnostics table, one row per planner each


def test_tables_name_the_manipulations_and_the_motion(tmp_path):
    from air_embodied.bench import manipulation_outcomes, table_rows

    a = _result("cup", "air", 0, 25.0, 0.001)
    a["manipulations"] = [
        {"kind": "knock_over", "outcome": "toppled"},
        {"kind": "reorient", "outcome": "reoriented", "registration_refused": True},
    ]
    a["motion_cost"] = {"joint_rad": 3.0, "tool_m": 1.5, "time_s": 40.0}
    b = dict(_result("cup", "air", 1, 24.0, 0.001), manipulations=[{"kind": "knock_over", "outcome": "toppled"}])
    assert manipulation_outcomes([a, b]) == "knock_over: toppled 2, reorient: refused 1"
    assert manipulation_outcomes([_result("cup", "uniform", 0, 25.0, 0.001)]) == "none"
    r = table_rows([a])[0]
    assert r["motion_time_s"] == 40.0 and r["tcp_path_m"] == 1.5
    table = summarise([a, b], tmp_path)
    row = next(line for line in table.splitlines() if line.startswith("| cup | air |"))
    assert row.endswith("| knock_over: toppled 2, reorient: refused 1 |")


def test_run_rejects_unknown_planner(capsys, tmp_path):
    assert main(["run", "--planner", "oracle", "--out", str(tmp_path)]) == 2
    assert "unknown planner 'oracle'" in capsys.readouterr().err


def test_objects_are_named_unambiguously():
    from air_embodied.bench import object_name, resolve_objects

    assert object_name("tall_box") == ("tall_box", "tall_box")
    assert object_name("scans/mug/textured.obj")[0] == "mug"
    assert object_name("ycb/003_cracker_box/google_16k/textured.obj")[0] == "003_cracker_box"
    assert object_name("omni/toy_001/Scan/Scan.obj")[0] == "toy_001"
    assert object_name("objects/glue_2")[0] == "glue_2"
    assert object_name("mug=/data/x/textured.obj") == ("mug", "/data/x/textured.obj")
    with pytest.raises(ValueError, match="no folder in the path names the object"):
        object_name("./textured.obj")
    with pytest.raises(ValueError, match="plain name"):
        object_name("a/b=c.obj")
    with pytest.raises(ValueError, match="would both be named 'mug'"):
        resolve_objects(["scans/mug/textured.obj", "other/mug/model.obj"])
    assert [n for n, _ in resolve_objects(["scans/mug/textured.obj", "scans/box/textured.obj"])] == ["mug", "box"]


def test_a_finished_episode_of_another_config_is_not_reused(tmp_path):
    import json
    from dataclasses import asdict

    from air_embodied.bench import EpisodeJob, _one
    from air_embodied.episode import EpisodeConfig

    out = tmp_path / "box" / "uniform" / "seed0"
    out.mkdir(parents=True)
    (out / "metrics.json").write_text(json.dumps({"psnr": 30.0}))
    (out / "config.json").write_text(
        json.dumps(
            {"object": "scans/mug/textured.obj", "planner": "uniform", "seed": 0, "views": 20, "profile": "default"}
        )
    )
    with pytest.raises(ValueError, match="holds a different episode.*object"):
        _one(
            EpisodeJob(
                "box",
                asdict(EpisodeConfig(object="scans/box/textured.obj", planner="uniform", views=20, profile="default")),
                str(out),
            )
        )


def test_a_setting_an_episode_does_not_record_counts_as_its_default():
    """A run recorded before a setting existed had that setting's default: it is the run
    asked for when the default is asked for, a different one otherwise."""
    import json
    from dataclasses import asdict

    from air_embodied.episode import EpisodeConfig
    from air_embodied.episode.config import config_differences

    cfg = EpisodeConfig(object="tall_box", planner="uniform", views=20, profile="default")
    recorded = json.loads(json.dumps(asdict(cfg)))
    del recorded["register_later"], recorded["shading_degree"]
    assert config_differences(recorded, cfg) == {}
    asked = EpisodeConfig(object="tall_box", planner="uniform", views=20, profile="default", shading_degree=0)
    assert config_differences(recorded, asked) == {"shading_degree": ("(not set)", 0)}
    assert config_differences({**recorded, "gone": 1}, cfg) == {"gone": (1, "(unknown)")}


def test_paired_differences_with_a_bootstrap_interval(tmp_path):
    from air_embodied.bench import paired_differences, paired_table

    rs = []
    for seed, (u, k) in enumerate([(20.0, 21.0), (22.0, 23.5), (21.0, 21.5)]):
        rs += [_result("cup", "uniform", seed, u, 0.002), _result("cup", "knock", seed, k, 0.002)]
    m, lo, hi, n = paired_differences(rs, "knock", "psnr")
    assert n == 3 and m == pytest.approx(1.0)  # (1 + 1.5 + 0.5) / 3 by hand
    assert 0.5 <= lo < m < hi <= 1.5  # a resampled mean lies within the smallest and largest pair
    table = paired_table(rs)
    assert "| knock | 3 | +1.00 [" in table and "]*" in table  # the interval excludes 0
    rs.append(_result("box", "knock", 0, 30.0, 0.002))  # no uniform partner: not paired
    assert paired_differences(rs, "knock", "psnr")[3] == 3
    one = [_result("cup", "uniform", 0, 20.0, 0.002), _result("cup", "knock", 0, 21.0, 0.002)]
    assert "| knock | 1 | +1.00 [n/a] |" in paired_table(one)  # a single pair proves nothing
