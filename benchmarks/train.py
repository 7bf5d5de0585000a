"""Training benchmark: iterations/s and PSNR reached on a fixed synthetic object.

    python benchmarks/train.py [--size 128] [--gaussians 10000] [--iters 300] [--json FILE]

Ground truth: Gaussians on a 10 cm sphere with a smooth colour pattern, rendered from 20
cameras (4 held out). The model starts from the ground truth perturbed (``tests/helpers.perturbed``:
positions 4 mm, colours, scales, rotations, opacities reset) and trains with the default TrainConfig.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--gaussians", type=int, default=10000)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:0] = [os.path.join(here, "..", "src"), os.path.join(here, "..", "tests")]
    torch.set_num_threads(args.threads)
    from helpers import perturbed, render_views, ring_cameras, sphere_scene

    from air_embodied.splat.losses import psnr
    from air_embodied.splat.trainer import TrainConfig, Trainer

    gt = sphere_scene(args.gaussians)
    # scale Gaussians so that any N covers the sphere similarly
    gt.scales = gt.scales + math.log(math.sqrt(300 / args.gaussians))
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
    print(f"{args.size}x{args.size}, {n} Gaussians: {rec['it_per_s']:.1f} it/s, held-out PSNR after {args.iters + 10} it: {p:.2f} dB")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rec, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
