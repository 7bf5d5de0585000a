"""Training benchmark: iterations/s and PSNR reached on a fixed synthetic object, or on a
captured dataset (the protocol of the OpenSplat comparison).

    python benchmarks/train.py [--size 128] [--gaussians 10000] [--iters 300] [--json FILE]
    python benchmarks/train.py --dataset DIR --gaussians 5000 30000 [--iters 300] [--densify 100]

Synthetic: Gaussians on a 10 cm sphere with a smooth colour pattern, rendered from 20
cameras (4 held out). The model starts from the ground truth perturbed (``tests/helpers.perturbed``:
positions 4 mm, colours, scales, rotations, opacities reset) and trains with the default TrainConfig.

``--dataset``: an ``air-embodied capture`` folder (e.g. ``capture --object glue_2 --views 20
--resolution 256``); every frame but the 2 held out (the first and the middle one) trains,
from N points back-projected from the training frames' depth (uniformly drawn, fixed seed,
colours from the pixels, SH degree 3), with OpenSplat's loss: L1 + 0.2 D-SSIM over the
whole image, no mask, depth or flattening terms, and no densification (N stays fixed); the
other settings are the default TrainConfig's. Reports iterations/s after 10 warm-up
iterations, the process's peak resident memory and the held-out PSNR.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import time

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--gaussians", type=int, nargs="+", default=[10000])
    ap.add_argument("--dataset", help="an `air-embodied capture` folder instead of the synthetic sphere")
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2, help="numba's threads (the compiled kernels)")
    ap.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch's intra-op threads (its own ops: losses, Adam, the autograd graph)",
    )
    ap.add_argument(
        "--densify",
        type=int,
        default=0,
        help="--dataset: run 3DGS density control every N iterations and report, per round, how many Gaussians pass "
        "the gradient threshold against the growth cap",
    )
    ap.add_argument(
        "--projection",
        choices=["compiled", "both"],
        default="compiled",
        help="both: also train with the torch projection in the CPU backend (before/after, one run)",
    )
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:0] = [os.path.join(here, "..", "tests"), here]
    if importlib.util.find_spec("air_embodied") is None:  # a checkout without an install
        sys.path.insert(0, os.path.join(here, "..", "src"))
    torch.set_num_threads(args.torch_threads)
    import numba

    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    from raster import _with_torch_projection

    run = _dataset if args.dataset else _synthetic
    recs = []
    for n in args.gaussians:
        recs.append(dict(run(args, n), projection="compiled"))
        if args.projection == "both":
            print("  with the torch projection:", end=" ")
            recs.append(dict(_with_torch_projection(run)(args, n), projection="torch"))
    from air_embodied.timing import write_json

    write_json(args.json, recs if len(recs) > 1 else recs[0])
    return 0


def _peak_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmHWM"))


def _dataset(args, n_points: int) -> dict:
    import numpy as np

    from air_embodied.dataset import load_frames
    from air_embodied.geometry import backproject
    from air_embodied.splat.gaussians import from_points
    from air_embodied.splat.losses import psnr
    from air_embodied.splat.trainer import TrainConfig, Trainer, View

    frames, K = load_frames(args.dataset)
    held = {0, len(frames) // 2}
    f64 = lambda a: torch.from_numpy(np.asarray(a, np.float64))
    views = [View(torch.from_numpy(f.rgb), f64(f.c2w), f64(K)) for f in frames]  # the whole image: no mask, no depth
    train = [v for i, v in enumerate(views) if i not in held]
    pts, cols = [], []
    for i, f in enumerate(frames):
        if i not in held and f.depth is not None:
            sel = f.depth > 0
            pts.append(backproject(f.depth, K, f.c2w))
            cols.append(f.rgb[sel])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    pick = np.random.default_rng(0).choice(len(pts), n_points, replace=len(pts) < n_points)
    dens = {"densify_every": args.densify} if args.densify else {}
    tr = Trainer(
        from_points(pts[pick], cols[pick], sh_degree=3, opacity=0.1),
        TrainConfig(mask_weight=0.0, depth_weight=0.0, flatten_weight=0.0, **dens),
    )
    tr.add_views(train)
    tr.train(10)
    t0 = time.perf_counter()
    tr.train(args.iters)
    dt = time.perf_counter() - t0
    H, W = frames[0].rgb.shape[:2]
    with torch.no_grad():
        p = sum(psnr(tr.render(views[i].c2w, views[i].K, W, H).colors[0], views[i].rgb) for i in held) / len(held)
    rec = {
        "dataset": args.dataset,
        "size": [W, H],
        "n_gaussians": len(tr.gaussians),
        "train_views": len(train),
        "iters": args.iters,
        "it_per_s": args.iters / dt,
        "held_out_psnr": float(p),
        "peak_rss_mb": _peak_mb(),
        "threads": args.threads,
        "torch_threads": args.torch_threads,
    }
    print(
        f"{W}x{H}, {rec['n_gaussians']} Gaussians, {len(train)} views: {rec['it_per_s']:.1f} it/s, peak RSS "
        f"{rec['peak_rss_mb']:.0f} MB, held-out PSNR {p:.2f} dB",
        flush=True,
    )
    if tr.density_log:
        rec["density"] = tr.density_log
        for d in tr.density_log:
            print(
                f"  step {d['step']}: {d['above_threshold']} of {d['n_before']} above the gradient threshold, room "
                f"{d['room']}; cloned {d['cloned']}, split {d['split']}, pruned {d['pruned']} -> {d['n']}"
            )
    return rec


def _synthetic(args, n_gaussians: int) -> dict:
    from helpers import perturbed, render_views, ring_cameras, sphere_scene

    from air_embodied.splat.losses import psnr
    from air_embodied.splat.trainer import TrainConfig, Trainer

    gt = sphere_scene(n_gaussians)
    # scale Gaussians so that any N covers the sphere similarly
    gt.scales = gt.scales + math.log(math.sqrt(300 / n_gaussians))
    views = render_views(gt, ring_cameras(20), args.size, args.size)
    held = [views[i] for i in (1, 5, 11, 17)]
    train = [v for i, v in enumerate(views) if i not in (1, 5, 11, 17)]
    init = perturbed(gt)
    n = len(init)
    tr = Trainer(init, TrainConfig())
    tr.add_views(train)
    tr.train(10)  # warm-up: numba compilation
    t0 = time.perf_counter()
    tr.train(args.iters)
    dt = time.perf_counter() - t0
    with torch.no_grad():
        p = sum(psnr(tr.render(v.c2w, v.K, args.size, args.size).colors[0], v.rgb) for v in held) / len(held)
    rec = {"size": args.size, "n_gaussians": n, "iters": args.iters, "it_per_s": args.iters / dt, "held_out_psnr": p}
    print(
        f"{args.size}x{args.size}, {n} Gaussians: {rec['it_per_s']:.1f} it/s, held-out PSNR after {args.iters + 10} "
        f"it: {p:.2f} dB"
    )
    return rec


if __name__ == "__main__":
    sys.exit(main())
