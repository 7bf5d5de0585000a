"""The command line's own behaviour (the commands' work is tested with their modules)."""

from __future__ import annotations

import numpy as np


def test_a_first_run_says_it_compiles_the_kernels(tmp_path, monkeypatch):
    """With no compiled compositing kernel in numba's disk cache, run/bench/rescore say
    that they compile first (a minute and more with no progress bar otherwise); once a
    kernel has been compiled and cached, they say nothing."""
    from air_embodied import cli
    from air_embodied.splat import kernel
    from air_embodied.splat.binning import bin_gaussians

    means2d = np.array([[8.0, 8.0]], np.float32)  # float32, as training: the suite compiles that one anyway
    bins = bin_gaussians(means2d, np.array([1.0]), np.array([[3, 3]]), 16, 16, 16)
    f32 = lambda *a: np.array(*a, np.float32)
    kernel.composite_forward(means2d, f32([[0.5, 0.0, 0.5]]), f32([0.5]), f32([[1.0, 1.0, 1.0]]), bins.offsets, bins.gaussian_ids, 16, 16, bins.tiles_x, bins.tile_size)
    assert cli._first_compile_note() is None  # compiled, and numba saved it
    cache = kernel._forward._cache._cache_file
    monkeypatch.setattr(cache, "_index_path", str(tmp_path / "kernel._forward-1.py311.nbi"))
    note = cli._first_compile_note()
    assert note is not None and "compiling the CPU kernels" in note and str(tmp_path) in note
