"""tools/perf/trees.py: two source trees' episodes side by side (the orchestration and the
report; the episodes themselves are the CLI's, tested elsewhere)."""

import json
import statistics
from pathlib import Path

import numpy as np
import pytest
from helpers import benchmark_script

SRC = Path(__file__).parents[2] / "src"


def _trees():
    return benchmark_script("trees", "tools/perf")


def _row(obj, seed, tree, s, psnr, chamfer, f):
    return {"object": obj, "seed": seed, "tree": tree, "process_s": s, "psnr": psnr, "chamfer": chamfer, "fscore": f}


def test_report_medians_ratio_and_paired_differences():
    t = _trees()
    # no "after": not a pair, left out
    rows = [
        _row("box", 0, "before", 100.0, 20.0, 0.0020, 0.90),
        _row("box", 0, "after", 40.0, 20.5, 0.0021, 0.91),
        _row("box", 1, "before", 130.0, 21.0, 0.0030, 0.80),
        _row("box", 1, "after", 60.0, 20.8, 0.0027, 0.82),
        _row("box", 2, "before", 90.0, 22.0, 0.0025, 0.85),
        _row("box", 2, "after", 45.0, 22.1, 0.0025, 0.85),
        _row("box", 3, "before", 999.0, 0.0, 0.0, 0.0),
    ]
    text = t.report(rows)
    # medians 100 and 45 s (means 106.7 and 48.3): 2.22x
    assert "median wall time over 3 pair(s): 100.0 -> 45.0 s (2.22x)" in text
    assert "box seed 1: 130.0 -> 60.0 s" in text and "seed 3" not in text
    # PSNR differences +0.5, -0.2, +0.1 dB: mean +0.133; Chamfer +0.1, -0.3, 0 mm: mean -0.067
    assert "PSNR after - before: mean +0.133 dB" in text and "(each pair: +0.500, -0.200, +0.100)" in text
    assert "Chamfer after - before: mean -0.067 mm" in text
    line = next(x for x in text.splitlines() if x.startswith("F-score"))
    lo, hi = (float(v) for v in line[line.index("[") + 1 : line.index("]")].split(","))
    assert lo <= statistics.fmean([0.01, 0.02, 0.0]) <= hi and 0.0 <= lo and hi <= 0.02
    assert "no pair" in t.report(rows[-1:])


def test_one_pair_has_no_interval():
    t = _trees()
    text = t.report([_row("box", 0, "before", 10.0, 20.0, 0.002, 0.9), _row("box", 0, "after", 5.0, 21.0, 0.002, 0.9)])
    assert "PSNR after - before: mean +1.000 dB (each pair" in text and "[" not in text


def test_interval_is_the_bootstrap_of_the_mean():
    t = _trees()
    d = [0.3, -0.1, 0.2, 0.5, 0.0]
    lo, hi = t._interval(d)
    boot = np.asarray(d)[np.random.default_rng(0).integers(0, 5, (10_000, 5))].mean(1)
    assert (lo, hi) == (float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5)))
    assert lo < np.mean(d) < hi and lo >= min(d) and hi <= max(d)


def test_a_tree_is_checked_in_a_fresh_process(tmp_path):
    t = _trees()
    with pytest.raises(SystemExit, match="no air_embodied package"):
        t.check_tree(str(tmp_path), "--before")
    broken = tmp_path / "broken"
    (broken / "air_embodied").mkdir(parents=True)
    (broken / "air_embodied" / "__init__.py").write_text("raise ImportError('this tree is broken')\n")
    with pytest.raises(SystemExit, match="(?s)importing air_embodied from it failed.*this tree is broken"):
        t.check_tree(str(broken), "--before")
    assert t.check_tree(str(SRC), "--after") == str(SRC.resolve())


def test_main_alternates_the_order_records_each_episode_and_goes_on(tmp_path, monkeypatch):
    t = _trees()
    ran, cut = [], [True]

    def fake(src, out, obj, seed, planner, views, profile):
        ran.append((src, obj, seed, views))
        if len(ran) == 5 and cut and cut.pop():  # the first call's third timed episode: cut off there
            raise RuntimeError("cut off")
        return {"process_s": 1.0 + seed, "psnr": 20.0 + (src == str(SRC)), "chamfer": 0.002, "fscore": 0.9}

    monkeypatch.setattr(t, "run_episode", fake)
    monkeypatch.setattr(t, "check_tree", lambda src, flag: str(Path(src).resolve()))
    before = tmp_path / "before_src"
    args = ["--before", str(before), "--after", str(SRC), "--seeds", "0", "1", "--out", str(tmp_path / "out")]
    with pytest.raises(RuntimeError, match="cut off"):
        t.main(args)
    # two warm-ups of 5 views, then seed 0 before -> after, seed 1 after -> before
    assert [(Path(s).name, v) for s, _, _, v in ran[:2]] == [("before_src", 5), ("src", 5)]
    assert [(Path(s).name, seed) for s, _, seed, _ in ran[2:]] == [("before_src", 0), ("src", 0), ("src", 1)]
    log = [json.loads(x) for x in (tmp_path / "out" / "trees.jsonl").read_text().splitlines()]
    assert [(r["tree"], r["seed"]) for r in log] == [("before", 0), ("after", 0)]
    ran.clear()
    t.main(args)  # goes on: only the episodes not recorded run (after the warm-ups)
    assert [(Path(s).name, seed) for s, _, seed, _ in ran[2:]] == [("src", 1), ("before_src", 1)]
    log = [json.loads(x) for x in (tmp_path / "out" / "trees.jsonl").read_text().splitlines()]
    assert sorted((r["tree"], r["seed"]) for r in log) == [("after", 0), ("after", 1), ("before", 0), ("before", 1)]
    # other settings do not take these records
    ran.clear()
    t.main(args + ["--views", "12"])
    assert len(ran) == 2 + 4
