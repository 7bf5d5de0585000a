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
    monkeypatch.setattr(precompile, "precompile", lambda n, log: calls.append(n) or 12.3)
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
