"""Rasterizer benchmark: compiled CPU backend vs the pure-torch reference (and gsplat on CUDA).

    python benchmarks/raster.py [--quick] [--json FILE] [--runs 20] [--threads 2] [--projection both]
    python benchmarks/raster.py --profile 20     # cProfile of 20 CPU fwd+bwd calls at 128x128 / 20k

Renders RGB + depth + normals + 16 feature channels of random Gaussians filling the view
and times forward and forward+backward; prints medians after warm-up and the
pixel-Gaussian evaluations per second of the CPU kernel. ``--projection both`` also times
the CPU backend with the pure-torch projection (autograd) in place of the compiled one,
interleaved in the same run, and prints the ratio.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time

import torch


def _scene(n: int, width: int, height: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * 0.5
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.012 + 0.004
    opac = torch.rand(n, generator=g) * 0.6 + 0.2
    colors = torch.rand(n, 3, generator=g)
    feats = torch.rand(n, 16, generator=g)
    f = 0.5 * width / math.tan(math.radians(60) / 2)
    K = torch.tensor([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]])
    viewmat = torch.eye(4)[None]
    viewmat[0, 2, 3] = 0.8
    ts = [means, quats, scales, opac, colors, feats]
    return [t.to(device) for t in ts], viewmat.to(device), K.to(device)


def _time(fn, runs: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _status_mb(key: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb(backend: str, width: int, height: int, n: int, device: str) -> float:
    """Extra peak memory of one steady-state fwd+bwd, in MB.

    CUDA: the allocator's peak over what was allocated before. CPU: in a fresh process
    with glibc's mmap threshold pinned at 64 KiB (freed buffers go back to the OS, so the
    resident set tracks live memory), after two warm-up calls: reset the high-water mark
    (/proc/self/clear_refs), run once, and report VmHWM minus the resident set before.
    """
    if device == "cuda":
        fn = _fwd_bwd(backend, width, height, n, device)
        fn()
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fn()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    here = os.path.dirname(os.path.abspath(__file__))
    code = (
        f"import gc, sys; sys.path.insert(0, {here!r}); import raster, torch;"
        f"torch.set_num_threads({torch.get_num_threads()});"
        f"fn = raster._fwd_bwd({backend!r}, {width}, {height}, {n}, 'cpu'); fn(); fn(); gc.collect();"
        "open('/proc/self/clear_refs', 'w').write('5'); base = raster._status_mb('VmRSS'); fn();"
        "print(raster._status_mb('VmHWM') - base)"
    )
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return float(out.stdout.strip().splitlines()[-1])


def _fwd_bwd(backend: str, width: int, height: int, n: int, device: str):
    from air_embodied.splat import rasterization

    params, viewmat, K = _scene(n, width, height, device)
    leaves = [p.clone().requires_grad_() for p in params]

    def fn():
        out = rasterization(*leaves[:5], viewmat, K, width, height, features=leaves[5], backend=backend)
        loss = out.colors.sum() + out.depths.sum() + out.normals.sum() + out.features.sum()
        loss.backward()

    return fn


def _with_torch_projection(fn):
    """``fn`` run with the CPU backend's compiled projection swapped for the torch one."""
    from air_embodied.splat import rasterize
    from air_embodied.splat.projection import project

    def wrapped(*a, **k):
        saved = rasterize.project_compiled
        rasterize.project_compiled = project
        try:
            return fn(*a, **k)
        finally:
            rasterize.project_compiled = saved

    return wrapped


def compare_projection(width: int, height: int, n: int, runs: int) -> dict:
    """Medians of fwd+bwd with the compiled and the torch projection, alternating blocks of 5."""
    fast = _fwd_bwd("cpu", width, height, n, "cpu")
    slow = _with_torch_projection(_fwd_bwd("cpu", width, height, n, "cpu"))
    a, b = [], []
    for _ in range(max(1, runs // 5)):
        a.append(_time(fast, 5))
        b.append(_time(slow, 5))
    return {
        "width": width,
        "height": height,
        "n_gaussians": n,
        "compiled_ms": statistics.median(a),
        "torch_projection_ms": statistics.median(b),
    }


def bench(backend: str, width: int, height: int, n: int, runs: int, device: str) -> dict:
    from air_embodied.splat import rasterization

    params, viewmat, K = _scene(n, width, height, device)

    def fwd():
        with torch.no_grad():
            rasterization(*params[:5], viewmat, K, width, height, features=params[5], backend=backend)

    fwd_bwd = _fwd_bwd(backend, width, height, n, device)
    rec = {
        "backend": backend,
        "width": width,
        "height": height,
        "n_gaussians": n,
        "channels": 3 + 1 + 3 + 16,
        "fwd_ms": _time(fwd, runs),
        "fwd_bwd_ms": _time(fwd_bwd, runs),
        "peak_mb": _peak_mb(backend, width, height, n, device),
    }
    if backend == "cpu":
        rec["pixel_gaussian_evals_per_s"] = _count_evals(params, viewmat, K, width, height) / (rec["fwd_ms"] / 1e3)
    return rec


def _count_evals(params, viewmat, K, width, height) -> int:
    """Pixel-Gaussian pairs the forward kernel visits (before early termination)."""
    from air_embodied.splat.binning import bin_gaussians
    from air_embodied.splat.projection import project, quat_to_rotmat

    means, quats, scales = params[0], params[1], params[2]
    finite = torch.ones(means.shape[0], dtype=torch.bool)
    p = project(means, quat_to_rotmat(quats), scales, finite, viewmat[0], K[0], width, height, 0.01, 1e10, 0.3)
    bins = bin_gaussians(p.means2d.double().numpy(), p.depths.double().numpy(), p.radii.numpy(), width, height)
    per_tile = bins.offsets[1:] - bins.offsets[:-1]
    return int(per_tile.sum()) * bins.tile_size**2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 128x128 / 20k Gaussians")
    ap.add_argument("--json", help="write the records to this file")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("NUMBA_NUM_THREADS", "2")))
    ap.add_argument("--no-reference", action="store_true", help="skip the slow pure-torch reference")
    ap.add_argument(
        "--projection",
        choices=["compiled", "both"],
        default="compiled",
        help="both: also time the CPU backend with the torch projection",
    )
    ap.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="N",
        help="only profile N CPU fwd+bwd calls at 128x128 / 20k (cProfile, internal time)",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    import numba

    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    if args.profile:
        import cProfile
        import pstats

        fn = _fwd_bwd("cpu", 128, 128, 20000, "cpu")
        for _ in range(3):
            fn()
        pr = cProfile.Profile()
        pr.enable()
        for _ in range(args.profile):
            fn()
        pr.disable()
        pstats.Stats(pr).sort_stats("tottime").print_stats(12)
        return 0
    configs = [(128, 128, 20000)] if args.quick else [(128, 128, 5000), (128, 128, 20000), (256, 256, 50000)]
    device = "cuda" if torch.cuda.is_available() else "cpu"
    backends = (
        (["gsplat"] if device == "cuda" else [])
        + (["cpu"] if device == "cpu" else [])
        + ([] if args.no_reference or device == "cuda" else ["torch"])
    )
    if device == "cuda":
        backends = ["gsplat"]
    records = []
    print(f"{'backend':8s} {'size':>9s} {'N':>7s} {'fwd ms':>9s} {'fwd+bwd ms':>11s} {'peak MB':>8s} {'Mevals/s':>9s}")
    for w, h, n in configs:
        for b in backends:
            r = bench(b, w, h, n, args.runs, device)
            records.append(r)
            ev = r.get("pixel_gaussian_evals_per_s")
            print(
                f"{b:8s} {w}x{h:<5d} {n:7d} {r['fwd_ms']:9.1f} {r['fwd_bwd_ms']:11.1f} {r['peak_mb']:8.1f} "
                f"{ev / 1e6 if ev else float('nan'):9.1f}",
                flush=True,
            )
        byb = {r["backend"]: r for r in records if (r["width"], r["n_gaussians"]) == (w, n)}
        if "cpu" in byb and "torch" in byb:
            print(
                "  speed-up cpu vs torch reference, fwd+bwd: "
                f"{byb['torch']['fwd_bwd_ms'] / byb['cpu']['fwd_bwd_ms']:.1f}x"
            )
        if args.projection == "both" and device == "cpu":
            c = compare_projection(w, h, n, args.runs)
            records.append(c)
            print(
                f"  fwd+bwd with the compiled projection {c['compiled_ms']:.1f} ms, with the torch projection "
                f"{c['torch_projection_ms']:.1f} ms: {c['torch_projection_ms'] / c['compiled_ms']:.2f}x",
                flush=True,
            )
    from air_embodied.timing import write_json

    write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    sys.exit(main())
