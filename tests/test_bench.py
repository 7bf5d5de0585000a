"""Benchmark aggregation: the table is mean ± std over seeds of what the episodes wrote."""

from __future__ import annotations

import csv

import pytest

from air_embodied.bench import summarise
from air_embodied.cli import main


def _result(obj, planner, seed, psnr, chamfer):
    return {
        "object": obj, "planner": planner, "seed": seed, "psnr": psnr, "ssim": 0.9, "lpips": None, "accuracy": chamfer,
        "completeness": chamfer, "chamfer": chamfer, "fscore": 0.8, "fscore_tau": 0.005, "acr": 1.0, "wall_s": 10.0,
        "select_s_mean": 0.5, "curve": [{"n_views": 4, "psnr": psnr - 1}, {"n_views": 5, "psnr": psnr}],
    }


def test_summary_table_is_mean_and_std_over_seeds(tmp_path):
    results = [_result("cup", "random", 0, 20.0, 0.002), _result("cup", "random", 1, 22.0, 0.004), _result("cup", "uniform", 0, 25.0, 0.001)]
    table = summarise(results, tmp_path)
    row = next(line for line in table.splitlines() if line.startswith("| cup | random |"))
    assert "21.00 ± 1.00" in row  # PSNR mean ± population std of 20 and 22
    assert "3.00 ± 1.00" in row  # Chamfer in mm
    assert "n/a" in row  # LPIPS unavailable stays n/a
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    r = next(r for r in rows if r["object"] == "cup" and r["planner"] == "random")
    assert float(r["psnr_mean"]) == pytest.approx(21.0) and float(r["chamfer_std"]) == pytest.approx(0.001)
    assert any(r["object"] == "all" and r["planner"] == "uniform" for r in rows)
    assert (tmp_path / "results.md").read_text().count("| all |") == 2


def test_run_rejects_unknown_planner(capsys, tmp_path):
    assert main(["run", "--planner", "oracle", "--out", str(tmp_path)]) == 2
    assert "unknown planner 'oracle'" in capsys.readouterr().err
