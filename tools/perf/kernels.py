"""The compositing kernels of this tree against another tree's, side by side in one process.

    git archive <commit> src | tar -x -C /tmp/before
    python tools/perf/kernels.py --against /tmp/before/src [--scene raster|sphere] [--threads 1 2] [--rounds 6]

Captures the inputs the CPU backend hands to ``composite_forward`` and
``composite_backward`` for one scene: ``raster`` (default), the rasterizer benchmark's
(``raster.py``: 128x128, 20k random Gaussians filling the view, 23 channels); ``sphere``,
an episode's setting (``iteration.py``'s: a 10 cm sphere of 5000 Gaussians at 0.8 m,
~10% of a 128x128 image, RGB + depth, one iteration of training). Then it times both
trees' kernels on those same inputs in alternating blocks of 9 calls (kernels alone), and
the whole step (the rasterizer's forward+backward, or the training iteration) with each
tree's kernels swapped in (blocks of 8). Threads: numba's as given, torch's 1. Prints
medians and the ratios, and how far the outputs of the two kernels differ. The lists are
this tree's, cut to the footprint boxes (``binning``); a last line per thread count
times the other tree's kernels on the lists binned by the radii alone, as trees before
that cut (2026-12-20) bin them, against this tree's on its own.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import shutil
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..", "..")
BENCHMARKS = os.path.join(ROOT, "benchmarks")  # raster.py


def _load_copy(path: str, name: str):
    """The module at ``path``, imported from a copy named ``name`` in a temporary folder.
    Loaded in place under another name, its numba cache would be written beside the other
    tree's source with environments that name a module that tree does not have, and that
    tree's own processes would then fail to load it ("No module named '<dynamic>'")."""
    folder = tempfile.mkdtemp(prefix="kernels-")
    shutil.copy(path, os.path.join(folder, name + ".py"))
    sys.path.insert(0, folder)
    return importlib.import_module(name)


def _sphere_step():
    """One training iteration on iteration.py's sphere (an episode's sizes), as a callable."""
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from iteration import sphere_trainer

    tr = sphere_trainer()
    tr.train(50)
    return lambda: tr.train(1)


def capture(scene: str, cut: bool = True):
    """(forward args, backward args, step): the arguments the CPU backend hands to
    ``composite_forward`` and ``composite_backward`` in one step of ``scene`` (``raster`` or
    ``sphere``, as the module docstring says), and the step as a callable. ``cut`` False:
    the lists binned by the radii alone (no footprint boxes), as before 2026-12-20."""
    sys.path[:0] = [HERE, BENCHMARKS]
    import raster

    from air_embodied.splat import rasterize as R

    captured = {}
    fwd0, bwd0 = R.composite_forward, R.composite_backward

    def grab_f(*a, **kw):
        captured["f"] = a
        return fwd0(*a, **kw)

    def grab_b(*a):
        captured["b"] = a
        return bwd0(*a)

    step = raster._fwd_bwd("cpu", 128, 128, 20000, "cpu") if scene == "raster" else _sphere_step()
    boxes0 = R.footprint_boxes
    R.composite_forward, R.composite_backward = grab_f, grab_b
    if not cut:
        R.footprint_boxes = lambda *a: None
    try:
        step()
    finally:
        R.composite_forward, R.composite_backward, R.footprint_boxes = fwd0, bwd0, boxes0
    return captured["f"], captured["b"], step


def _training_api(mod):
    """(forward, backward) of a kernel module as the rasterizer calls them in training. A
    tree from before the binning's footprint boxes takes no ``footprints`` (it finds them
    itself); one from before the forward recorded its pairs takes no ``record`` or
    ``contribs``: its forward gives None for them and its backward finds the pairs itself."""
    params = inspect.signature(mod.composite_forward).parameters
    if "footprints" in params:
        return mod.composite_forward, mod.composite_backward
    if "record" in params:
        return (lambda *a, footprints=None, **kw: mod.composite_forward(*a, **kw)), mod.composite_backward

    def forward(*a, record=False, footprints=None):
        out = mod.composite_forward(*a)
        return (*out, None) if record else out

    return forward, lambda *a: mod.composite_backward(*a[:14])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", required=True, help="the other tree's src folder (e.g. from `git archive`)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--scene", choices=["raster", "sphere"], default="raster")
    args = ap.parse_args(argv)
    other = os.path.join(args.against, "air_embodied", "splat", "kernel.py")
    if not os.path.isfile(other):
        ap.error(f"--against: no air_embodied/splat/kernel.py under {args.against}")

    from air_embodied.splat import kernel as mine
    from air_embodied.splat import rasterize as R
    from air_embodied.timing import median_times

    theirs = _load_copy(other, "kernel_other")
    fwd0, bwd0 = R.composite_forward, R.composite_backward
    f, b, step = capture(args.scene)
    f_radii, b_radii, _ = capture(args.scene, cut=False)
    (fwd_m, bwd_m), (fwd_t, bwd_t) = _training_api(mine), _training_api(theirs)
    out_m, out_t = fwd_m(*f), fwd_t(*f)
    g_m, g_t = bwd_m(*b), bwd_t(*b)
    rel = lambda x, y: float(np.abs(x.astype(np.float64) - y).max() / max(np.abs(y).max(), 1e-30))
    print(
        f"outputs, this vs other: features {rel(out_m[0], out_t[0]):.1e}, alpha {rel(out_m[1], out_t[1]):.1e} "
        "(relative max), "
        f"n_used equal: {bool(np.array_equal(out_m[2], out_t[2]))}; gradients "
        + ", ".join(f"{rel(x, y):.1e}" for x, y in zip(g_m, g_t))
    )

    def pipeline(mod):
        def run():
            R.composite_forward, R.composite_backward = _training_api(mod)
            try:
                step()
            finally:
                R.composite_forward, R.composite_backward = fwd0, bwd0

        return run

    from air_embodied import parallel

    whole = "rasterizer fwd+bwd" if args.scene == "raster" else "training iteration"
    for nt in args.threads:
        parallel.set_threads(nt)  # numba nt, torch 1 (as training runs)
        # the forwards as training calls them: recording their pairs where they do
        k = median_times(
            {
                "fwd this": lambda: fwd_m(*f, record=True),
                "fwd other": lambda: fwd_t(*f, record=True),
                "bwd this": lambda: bwd_m(*b),
                "bwd other": lambda: bwd_t(*b),
            },
            args.rounds,
            9,
        )
        p = median_times({"this": pipeline(mine), "other": pipeline(theirs)}, args.rounds, 8)
        print(
            f"{nt} thread(s): kernels fwd {1e3 * k['fwd other']:.1f} -> {1e3 * k['fwd this']:.1f} ms "
            f"({k['fwd other'] / k['fwd this']:.2f}x), "
            f"bwd {1e3 * k['bwd other']:.1f} -> {1e3 * k['bwd this']:.1f} ms ({k['bwd other'] / k['bwd this']:.2f}x); "
            f"{whole} {1e3 * p['other']:.1f} -> {1e3 * p['this']:.1f} ms ({p['other'] / p['this']:.2f}x)",
            flush=True,
        )
        own = median_times(
            {
                "this": lambda: (fwd_m(*f, record=True), bwd_m(*b)),
                "other": lambda: (fwd_t(*f_radii, record=True), bwd_t(*b_radii)),
            },
            args.rounds,
            9,
        )
        print(
            f"  kernels fwd+bwd, each on its tree's lists ({len(f_radii[5])} entries binned by the radii, {len(f[5])} "
            "cut to the boxes): "
            f"{1e3 * own['other']:.1f} -> {1e3 * own['this']:.1f} ms ({own['other'] / own['this']:.2f}x)",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(ROOT, "src"))
    sys.exit(main())
