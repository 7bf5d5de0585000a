"""The command line's own behaviour (the commands' work is tested with their modules)."""

from __future__ import annotations

import numpy as np


def test_a_first_run_compiles_the_kernels_first_and_says_so(tmp_path, monkeypatch, capsys):
    """With no usable compiled compositing kernel in numba's disk cache (none, or one
    compiled from another version of its source), run/bench/rescore say that they
    compile first and compile in parallel processes (``precompile``, tested
    in test_precompile.py); once a kernel has been compiled and cached, they do nothing."""
    from air_embodied import cli, parallel, precompile
    from air_embodied.splat import kernel
    from air_embodied.splat.binning import bin_gaussians

    calls = []
    monkeypatch.setattr(precompile, "precompile", lambda n, log, progress: calls.append(n) or progress("  p") or 12.3)
    means2d = np.array([[8.0, 8.0]], np.float32)  # float32, as training: the suite compiles that one anyway
    bins = bin_gaussians(means2d, np.array([1.0]), np.array([[3, 3]]), 16, 16, 16)
    f32 = lambda *a: np.array(*a, np.float32)
    kernel.composite_forward(
        means2d,
        f32([[0.5, 0.0, 0.5]]),
        f32([0.5]),
        f32([[1.0, 1.0, 1.0]]),
        bins.offsets,
        bins.gaussian_ids,
        16,
        16,
        bins.tiles_x,
        bins.tile_size,
    )
    assert not precompile.cache_is_cold()  # compiled, and numba saved it
    cli._compile_first()
    assert calls == [] and capsys.readouterr().out == ""
    cache = kernel._forward._cache._cache_file
    with monkeypatch.context() as m:
        m.setattr(cache, "_source_stamp", ("another source", 0))  # kernel.py changed since it was cached
        assert precompile.cache_is_cold()
    assert not precompile.cache_is_cold()
    monkeypatch.setattr(cache, "_index_path", str(tmp_path / "kernel._forward-1.py311.nbi"))
    assert precompile.cache_is_cold()
    cli._compile_first()
    out = capsys.readouterr().out
    assert calls == [min(parallel.cores(), len(precompile.PARTS))]
    assert "compiling the CPU kernels" in out and str(tmp_path) in out and "compiled in 12 s" in out
    assert "\n  p\n" in out  # precompile's progress lines are shown


def _metrics(**extra) -> dict:
    m = {
        "planner": "air",
        "object": "tall_box",
        "n_views": 20,
        "wall_s": 41.2,
        "psnr": 28.514,
        "ssim": 0.9687,
        "lpips": None,
        "chamfer": 0.00143,
        "fscore_tau": 0.005,
        "fscore": 0.9291,
        "acr": 1.069,
        "manipulations": [],
        "psnr_below": None,
        "stop_reason": None,
    }
    return {**m, **extra}


def test_the_run_summary_names_its_test_views_acr_and_the_reasoner_fallbacks():
    from air_embodied.cli import summary_lines
    from air_embodied.episode import EpisodeConfig

    cfg = EpisodeConfig(object="tall_box", planner="air", profile="default")
    (line,) = summary_lines(_metrics(), cfg)
    assert "PSNR 28.51 dB, SSIM 0.969, LPIPS n/a over the 120 test views" in line
    assert "sphere of 0.25 m" in line and "progress bar's PSNR is over 12 of them" in line
    assert "Chamfer 1.43 mm, F-score@5mm 0.929" in line and "ACR 1.07% (average contribution rate" in line
    smoke = summary_lines(_metrics(), EpisodeConfig(object="tall_box", planner="air", profile="smoke"))
    assert "over the 24 test views" in smoke[0] and "over 6 of them" in smoke[0]
    lines = summary_lines(
        _metrics(
            reasoner="openai",
            reasoner_decisions=9,
            reasoner_fallbacks={"invalid": 2, "timeout": 1},
            stop_reason="no reachable candidate view is left",
        ),
        cfg,
    )
    assert lines[1] == (
        "the openai reasoner fell back to the rules in 3 of 9 decisions (invalid: 2, timeout: 1; the reasons are in "
        "metrics.json and agent/log.jsonl)"
    )
    assert lines[2] == "stopped early: no reachable candidate view is left"
    assert len(summary_lines(_metrics(reasoner="rule", reasoner_fallbacks={}), cfg)) == 1  # no fallback, no line


def test_bad_arguments_leave_nothing_in_out_and_name_what_is_wrong(tmp_path, capsys):
    """A bad --object, --reasoner openai without --model, or a negative seed is refused
    before anything is written: the corrected command then runs in the same --out."""
    from air_embodied import cli

    out = tmp_path / "run"
    cases = [
        (["run", "--object", "no_such_object", "--out", str(out), "--quiet"], "no_such_object"),
        (["run", "--reasoner", "openai", "--out", str(out), "--quiet"], "--reasoner openai needs --model"),
        (["run", "--seed", "-1", "--out", str(out), "--quiet"], "--seed must be >= 0"),
        (["run", "--planner", "no_such_planner", "--out", str(out)], "unknown planner 'no_such_planner'"),
        (["bench", "--seeds", "-1", "--out", str(out)], "--seeds must be >= 0"),
        (["bench", "--seeds", "0", "0", "--out", str(out)], "lists a seed twice"),
    ]
    for argv, said in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert said in err and "Traceback" not in err, (argv, err)
        assert not out.exists(), argv


def test_run_and_bench_help_show_every_option_with_a_line_and_its_default():
    from air_embodied import cli

    p = cli.build_parser()
    subs = p._subparsers._group_actions[0].choices
    for name in ("run", "bench", "capture"):
        for a in subs[name]._actions:
            if a.dest == "help":
                continue
            assert a.help, f"{name} {a.option_strings}: no help line"
        text = subs[name].format_help()
        assert "(default: " in text
