"""What a training iteration costs outside the compositing kernels, one piece at a time.

    python tools/perf/iteration.py [--gaussians 5000] [--size 128] [--rounds 8] [--variants NAME ...] [--json FILE]

The episode's setting: a model of a few thousand Gaussians (SH degree 1) at 128^2 with
every default loss term (masks and depth from the renders). Synthetic: Gaussians on a
10 cm sphere (``tests/helpers.sphere_scene``), 16 views rendered from the ground truth
at 0.8 m (the object covers ~10% of the image, as in an episode), training from its
perturbed copy. Each variant replaces one piece of the CPU path by
what it was before (torch's ops, always-parallel kernels, torch.optim's fused Adam, the
densification statistics gathered with density control off); all
variants train the same trainer in alternating blocks of 50 iterations in one process,
and the medians of ``--rounds`` blocks are reported with their ratio to the defaults.
Threads: numba 2, torch 1 (``parallel.set_threads``); ``--torch-threads 2`` is the
variant "torch on two threads".
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import importlib.util
import math
import os
import statistics
import sys

import torch


@contextlib.contextmanager
def _variant(name: str, trainer):
    from air_embodied.splat import losses, projection, projection_kernel, rasterize, sh, sh_kernel, ssim_kernel

    undo = []  # callables that put each patched piece back

    def patch(obj, attr, value):
        old = getattr(obj, attr)
        undo.append(lambda: setattr(obj, attr, old))
        setattr(obj, attr, value)

    if name == "SSIM as torch ops":

        class TorchOps:  # the torch-op form on the same [B,H,W,C] inputs
            @staticmethod
            def apply(x, y, g):
                return losses._SSIM.apply(x.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2), g)

        patch(losses, "_SSIMCompiled", TorchOps)
    elif name == "SH as torch ops":
        patch(rasterize, "eval_sh_compiled", sh.eval_sh)
    elif name == "rotations as torch ops":
        patch(rasterize, "quat_to_rotmat_compiled", projection.quat_to_rotmat)
    elif name == "small kernels on two threads":
        patch(projection_kernel, "MIN_PARALLEL_GAUSSIANS", 0)
        patch(sh_kernel, "MIN_PARALLEL_GAUSSIANS", 0)
        patch(ssim_kernel, "MIN_PARALLEL_PIXELS", 0)
    elif name == "torch's fused Adam":
        ours = trainer.opt
        theirs = torch.optim.Adam(
            [{k: v for k, v in g.items() if k != "betas" and k != "eps"} for g in ours.param_groups],
            eps=ours.param_groups[0]["eps"],
            fused=True,
        )
        theirs.load_state_dict(copy.deepcopy(ours.state_dict()))
        trainer.opt = theirs

        def back():  # density control may have replaced the parameters meanwhile
            for a, b in zip(ours.param_groups, theirs.param_groups):
                a["params"] = list(b["params"])
            ours.load_state_dict(theirs.state_dict())
            trainer.opt = ours

        undo.append(back)
    elif name == "gradient statistics gathered":  # as before they were skipped with density control off
        cfg = trainer.cfg
        undo.append(lambda: setattr(trainer, "cfg", cfg))
        # on, but no round within the run
        trainer.cfg = dataclasses.replace(cfg, densify_every=10**9, opacity_reset_every=0)
    elif name == "torch on two threads":
        n = torch.get_num_threads()
        undo.append(lambda: torch.set_num_threads(n))
        torch.set_num_threads(2)
    try:
        yield
    finally:
        for fn in reversed(undo):
            fn()


VARIANTS = (
    "defaults",
    "SSIM as torch ops",
    "SH as torch ops",
    "rotations as torch ops",
    "small kernels on two threads",
    "torch's fused Adam",
    "gradient statistics gathered",
    "torch on two threads",
)


def sphere_trainer(n_gaussians: int = 5000, size: int = 128):
    """A trainer in an episode's setting (the module docstring's): a perturbed copy of a
    10 cm sphere of n Gaussians (SH degree 1) learning from 16 views of it at 0.8 m,
    size x size, with depth and masks. Needs ``tests`` on sys.path (``helpers``)."""
    from helpers import perturbed, render_views, ring_cameras, sphere_scene

    from air_embodied.splat.trainer import TrainConfig, Trainer, View

    gt = sphere_scene(n_gaussians)
    gt.scales = gt.scales + math.log(math.sqrt(300 / n_gaussians))
    gt.shN = torch.zeros(n_gaussians, 3, 3)  # SH degree 1, as the default profile
    views = [
        View(v.rgb, v.c2w, v.K, depth=v.depth, mask=v.depth > 0)
        for v in render_views(gt, ring_cameras(16, dist=0.8), size, size)
    ]
    tr = Trainer(perturbed(gt), TrainConfig(sh_degree_interval=1))
    tr.add_views(views)
    return tr


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaussians", type=int, default=5000)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--block", type=int, default=50, help="iterations per timed block")
    ap.add_argument(
        "--variants",
        nargs="+",
        choices=VARIANTS[1:],
        default=list(VARIANTS[1:]),
        help="which variants to time against the defaults",
    )
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    variants = ("defaults", *args.variants)
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:0] = [os.path.join(here, "..", "..", "tests"), here]
    if importlib.util.find_spec("air_embodied") is None:  # a checkout without an install
        sys.path.insert(0, os.path.join(here, "..", "..", "src"))
    from air_embodied import parallel
    from air_embodied.timing import interleaved, write_json

    eff = parallel.set_threads(2)
    tr = sphere_trainer(args.gaussians, args.size)
    tr.train(args.block)  # compilation, and the SH degree up to 1

    def block(name):
        def run():
            with _variant(name, tr):
                tr.train(args.block)

        return run

    blocks = interleaved({name: block(name) for name in variants}, args.rounds, warmup=0)
    times = {k: [t / args.block * 1e3 for t in v] for k, v in blocks.items()}  # ms per iteration
    base = statistics.median(times["defaults"])
    rec = {
        "size": args.size,
        "n_gaussians": args.gaussians,
        "block": args.block,
        "rounds": args.rounds,
        **eff,
        "ms_per_iteration": {},
    }
    print(
        f"{args.size}^2, {args.gaussians} Gaussians, SH degree 1, numba {eff['numba_threads']} / torch "
        f"{eff['torch_threads']} threads; medians of {args.rounds} blocks of {args.block} iterations"
    )
    for name in variants:
        m = statistics.median(times[name])
        rec["ms_per_iteration"][name] = m
        print(f"  {name:30s} {m:6.2f} ms/iteration  ({m / base:.2f}x the defaults)", flush=True)
    write_json(args.json, rec)
    return 0


if __name__ == "__main__":
    sys.exit(main())
