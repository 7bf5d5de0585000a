"""Thread settings under load: the CPU rasterizer's forward+backward (128x128, 20k Gaussians,
23 channels) for each numba threading layer, thread count and OpenMP waiting setting, on a
quiet machine and beside one busy process.

    python tools/perf/threads.py [--runs 15] [--layers omp workqueue] [--json FILE]
    python tools/perf/threads.py --chunks [--size 128 --gaussians 20000]
    python tools/perf/threads.py --halves [--rounds 8]
    python tools/perf/threads.py --per-gaussian [N ...]

Waiting settings: OpenMP's default (threads spin a while before sleeping),
``OMP_WAIT_POLICY=PASSIVE`` (they sleep at once), ``GOMP_SPINCOUNT=N`` (spin N times),
and passive with each thread bound to a core of its own (``OMP_PROC_BIND=true
OMP_PLACES=cores``); ``--waits`` picks some.

``--chunks``: in one process, 1 and 2 threads with static tiles (numba's default) and
with chunks of 1, 2 and 4 iterations (``numba.set_parallel_chunksize``; with numba
0.68.1 here they are handed out in order, not dynamically: docs/sweeps.md), interleaved
over 3 rounds of 8 calls; the ratio 1 thread / 2 threads is the parallel efficiency.
``--halves``: why two threads buy what they do (``halves``).
``--per-gaussian``: the compiled projection's and SH's forward+backward on 1 and 2
threads at several model sizes, interleaved in one process (``per_gaussian``): where
``splat/threads.py``'s ``MIN_PARALLEL_GAUSSIANS`` should lie.

Every setting of the main table runs in a fresh process (a threading layer is fixed at the first parallel
call); the busy process is a pure-Python loop started before and killed after each
measurement. Prints the median fwd+bwd time of each setting.
"""

from __future__ import annotations

import argparse
import itertools
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..", "..")
BENCHMARKS = os.path.join(ROOT, "benchmarks")  # raster.py
CHILD = (
    "import sys; sys.path[:0] = %r; import raster, torch, numba;"
    "torch.set_num_threads(%d); numba.set_num_threads(%d);"
    "fn = raster._fwd_bwd('cpu', 128, 128, 20000, 'cpu'); t = raster._time(fn, %d);"
    "print(numba.threading_layer(), t)"
)


BIND = "OMP_WAIT_POLICY=PASSIVE,OMP_PROC_BIND=true,OMP_PLACES=cores"  # passive, each OpenMP thread on a core of its own
WAITS = ("default", "OMP_WAIT_POLICY=PASSIVE", "GOMP_SPINCOUNT=10000", "GOMP_SPINCOUNT=1000000", BIND)


def measure(layer: str, threads: int, wait: str, busy: bool, runs: int) -> tuple[str, float]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_PROC_BIND", "OMP_PLACES")
    }
    env.update(NUMBA_THREADING_LAYER=layer, NUMBA_NUM_THREADS="2", OMP_NUM_THREADS=str(threads))
    if wait != "default":
        env.update(kv.split("=") for kv in wait.split(","))
    load = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        out = subprocess.run(
            [sys.executable, "-c", CHILD % ([BENCHMARKS, os.path.join(ROOT, "src")], threads, threads, runs)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    finally:
        if load is not None:
            load.kill()
            load.wait()
    got, ms = out.stdout.split()[-2:]
    return got, float(ms)


def chunks(size: int, n: int) -> list[dict]:
    import statistics

    import numba
    import raster
    import torch

    fn = raster._fwd_bwd("cpu", size, size, n, "cpu")
    settings = ((1, 0), (2, 0), (2, 1), (2, 2), (2, 4))
    times: dict = {s: [] for s in settings}
    for _ in range(3):
        for th, cs in settings:
            numba.set_num_threads(th)
            torch.set_num_threads(th)
            numba.set_parallel_chunksize(cs)
            times[(th, cs)].append(raster._time(fn, 8))
    numba.set_parallel_chunksize(0)
    recs = [
        {"size": size, "n_gaussians": n, "threads": th, "chunksize": cs, "fwd_bwd_ms": statistics.median(v)}
        for (th, cs), v in times.items()
    ]
    for r in recs:
        how = f"dynamic chunks of {r['chunksize']}" if r["chunksize"] else "static tiles"
        print(f"{size}x{size}/{n}: {r['threads']} thread(s), {how}: {r['fwd_bwd_ms']:.1f} ms", flush=True)
    return recs


def halves(rounds: int) -> list[dict]:
    """What each of two threads does in the forward kernel, alone and side by side: on
    iteration.py's sphere (an episode's sizes; ``kernels.capture``), the tiles in the two
    groups the kernel gives two threads (``kernel._balanced_bins``), each group timed on one
    thread by itself, then the whole kernel on one thread and on two, alternating (medians
    of 7 calls per round). With two threads the kernel takes about as long as its slower
    group then runs; the ratio of that to the group alone says whether a thread runs
    slower beside the other than by itself."""
    import numba
    import numpy as np

    sys.path[:0] = [os.path.join(ROOT, "tests"), HERE, BENCHMARKS]
    from kernels import capture

    from air_embodied import parallel
    from air_embodied.splat import kernel
    from air_embodied.timing import median_times

    @numba.njit
    def group(tiles, means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile):
        cut, box = kernel.footprint_boxes(means2d, conics, opacities, width, height)
        out_feat = np.zeros((height, width, feats.shape[1]), feats.dtype)
        out_alpha = np.zeros((height, width), feats.dtype)
        n_used = np.zeros((height, width), np.int32)
        none = np.zeros(0, np.int64)
        for t in tiles:  # without recording the pairs
            kernel._forward_tile(
                t,
                means2d,
                conics,
                opacities,
                feats,
                offsets,
                ids,
                width,
                height,
                tiles_x,
                tile,
                cut,
                box,
                out_feat,
                out_alpha,
                n_used,
                False,
                0,
                none,
                none,
                np.zeros(0, np.uint16),
                np.zeros(0, feats.dtype),
            )
        return out_alpha

    f, _, _ = capture("sphere")
    offsets = f[4]
    tiles, off = kernel._balanced_bins(offsets[1:] - offsets[:-1], 2)
    parts = [tiles[off[i] : off[i + 1]] for i in range(2)]

    recs = []
    for r in range(rounds):
        parallel.set_threads(1)
        t = median_times(
            {
                "a": lambda: group(parts[0], *f),
                "b": lambda: group(parts[1], *f),
                "one": lambda: kernel.composite_forward(*f),
            },
            1,
            7,
        )
        alone, one = [1e3 * t["a"], 1e3 * t["b"]], 1e3 * t["one"]
        parallel.set_threads(2)
        two = 1e3 * median_times({"two": lambda: kernel.composite_forward(*f)}, 1, 7)["two"]
        recs.append({"group_alone_ms": alone, "one_thread_ms": one, "two_threads_ms": two})
        print(
            f"round {r}: groups alone {alone[0]:.2f} / {alone[1]:.2f} ms; kernel on 1 thread {one:.2f} ms, on 2 "
            f"{two:.2f} ms "
            f"({one / two:.2f}x; 2 threads / slower group alone {two / max(alone):.2f})",
            flush=True,
        )
    return recs


def per_gaussian(sizes: list[int], rounds: int = 10) -> list[dict]:
    """Medians of 9 calls per round of the projection's forward+backward (one camera,
    Gaussians 0.8 m in front of it) and SH's (degree 1, three channels) on 1 and 2 numba
    threads, called directly (no ``serial_below``), alternating thread counts round by
    round."""
    import statistics
    import time

    import numba
    import numpy as np

    from air_embodied.splat import projection_kernel as P
    from air_embodied.splat import sh_kernel as S

    rng = np.random.default_rng(0)
    before = numba.get_num_threads()
    recs = []
    for n in sizes:
        means = rng.normal(0, 0.05, (n, 3)).astype(np.float32)
        means[:, 2] += 0.8
        rot = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0].astype(np.float32)
        scales = np.exp(rng.normal(-5, 0.3, (n, 3))).astype(np.float32)
        cam = (
            np.ones(n, bool),
            np.eye(3, dtype=np.float32),
            np.zeros(3, np.float32),
            150.0,
            150.0,
            64.0,
            64.0,
            128,
            128,
            0.01,
            100.0,
            0.3,
        )
        out = P.project_forward(means, rot, scales, *cam)
        grads = [rng.normal(size=out[i].shape).astype(np.float32) for i in (0, 1, 2, 5)]
        coeffs, dirs, g_sh = (
            rng.normal(size=(n, 4, 3)).astype(np.float32),
            rng.normal(size=(n, 3)).astype(np.float32),
            rng.normal(size=(n, 3)).astype(np.float32),
        )
        fns = {
            "projection": lambda: (
                P.project_forward(means, rot, scales, *cam),
                P.project_backward(means, rot, scales, *cam, *grads),
            ),
            "sh": lambda: (S.sh_forward(4, coeffs, dirs), S.sh_backward(4, coeffs, dirs, g_sh)),
        }
        times: dict = {(k, t): [] for k in fns for t in (1, 2)}
        for t in (1, 2):
            numba.set_num_threads(t)
            for fn in fns.values():
                fn()
        for r in range(rounds):
            for t in (1, 2) if r % 2 == 0 else (2, 1):
                numba.set_num_threads(t)
                for k, fn in fns.items():
                    for _ in range(9):
                        t0 = time.perf_counter()
                        fn()
                        times[(k, t)].append(time.perf_counter() - t0)
        for k in fns:
            one, two = (1e3 * statistics.median(times[(k, t)]) for t in (1, 2))
            recs.append({"kernel": k, "n_gaussians": n, "one_thread_ms": one, "two_threads_ms": two})
            print(
                f"{n:7d} Gaussians, {k:10s} forward+backward: 1 thread {one:.3f} ms, 2 threads {two:.3f} ms "
                f"({one / two:.2f}x)",
                flush=True,
            )
    numba.set_num_threads(before)
    return recs


def table(layers: list[str], waits: list[str], runs: int) -> list[dict]:
    """The main table: each layer, thread count and waiting setting, quiet and beside a
    busy process, each in a fresh process (``measure``)."""
    recs = []
    print(f"{'layer':10s} {'threads':>7s} {'waiting':>60s} {'quiet ms':>9s} {'busy ms':>8s}")
    for layer, threads, wait in itertools.product(layers, (1, 2), ["default", *(w for w in waits if w != "default")]):
        if (layer == "workqueue" or threads == 1) and wait != "default":
            continue  # waiting only concerns OpenMP's threads (torch's, numba's omp layer) when there are several
        row = {"layer": layer, "threads": threads, "waiting": wait}
        for busy in (False, True):
            got, ms = measure(layer, threads, wait, busy, runs)
            row["got_layer"], row["busy_ms" if busy else "quiet_ms"] = got, ms
        recs.append(row)
        print(f"{layer:10s} {threads:7d} {wait:>60s} {row['quiet_ms']:9.1f} {row['busy_ms']:8.1f}", flush=True)
    return recs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument(
        "--chunks", action="store_true", help="static tiles against dynamic chunks, 1 and 2 threads, in one process"
    )
    ap.add_argument(
        "--halves",
        action="store_true",
        help="each thread's group of tiles in the forward kernel, alone and side by side (episode sizes)",
    )
    ap.add_argument("--rounds", type=int, default=8, help="--halves: rounds")
    ap.add_argument(
        "--per-gaussian",
        type=int,
        nargs="*",
        metavar="N",
        help="the projection and SH on 1 and 2 threads at these model sizes (default 2500 5000 10000 20000)",
    )
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--gaussians", type=int, default=20000)
    ap.add_argument("--layers", nargs="+", default=["omp", "workqueue"])
    ap.add_argument(
        "--waits",
        nargs="+",
        choices=WAITS,
        default=list(WAITS),
        help="the OpenMP waiting settings to measure (several variables: comma-separated)",
    )
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.per_gaussian is not None:
        recs = per_gaussian(args.per_gaussian or [2500, 5000, 10000, 20000])
    elif args.halves:
        recs = halves(args.rounds)
    elif args.chunks:
        sys.path[:0] = [HERE, BENCHMARKS]
        recs = chunks(args.size, args.gaussians)
    else:
        recs = table(args.layers, args.waits, args.runs)
    from air_embodied.timing import write_json

    write_json(args.json, recs)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(ROOT, "src"))
    sys.exit(main())
