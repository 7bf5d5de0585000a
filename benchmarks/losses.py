"""What each training loss term costs and buys over the episode's real schedule.

    python benchmarks/losses.py --objects PATH/glue_2 PATH/blue_cup [--seeds 0 1 2] \
        [--variants ...] [--workers 2] [--out runs/losses]

Every job is a default-profile ``uniform`` episode (20 views; Uniform's picks do not depend
on the model, so every variant trains on the same views) with the episode's TrainConfig
changed as the variant says. Variants (``default``: photometric L1 + 0.2 D-SSIM over the
whole image against a white background, mask 0.1, depth 0.5, flatten 0.1):

    no-mask, no-depth, no-flatten     one term off
    colour-only                        all three off
    black-bg, colour-only-black        the same over a black training background

Evaluation is the episode's own (test views over the ground truth's white background,
whatever the training background; TSDF geometry). Prints the bench table per variant and
the paired differences from ``default`` (same object and seed) with bootstrap intervals.
Each episode keeps its run directory under ``--out``: a rerun resumes and reuses them.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from pathlib import Path

HERE = os.path.dirname(os.path.abspath(__file__))
VARIANTS: dict[str, dict] = {
    "default": {},
    "no-mask": {"mask_weight": 0.0},
    "no-depth": {"depth_weight": 0.0},
    "no-flatten": {"flatten_weight": 0.0},
    "colour-only": {"mask_weight": 0.0, "depth_weight": 0.0, "flatten_weight": 0.0},
    "black-bg": {"background": (0.0, 0.0, 0.0)},
    "colour-only-black": {
        "mask_weight": 0.0,
        "depth_weight": 0.0,
        "flatten_weight": 0.0,
        "background": (0.0, 0.0, 0.0),
    },
}


def _job(spec: dict) -> dict:
    """One episode with the variant's TrainConfig (runs in a worker process)."""
    import air_embodied.episode.model as model
    from air_embodied.episode import EpisodeConfig, run_episode
    from air_embodied.splat.trainer import TrainConfig

    over = VARIANTS[spec["variant"]]
    model.TrainConfig = lambda **kw: TrainConfig(**{**kw, **over})
    out = Path(spec["out"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "variant.json").write_text(json.dumps({"variant": spec["variant"], "train_config": over}))
    m = run_episode(
        EpisodeConfig(
            object=spec["object"], planner="uniform", views=spec["views"], profile=spec["profile"], seed=spec["seed"]
        ),
        out,
        progress=False,
        log=lambda *a: None,
    )
    return {
        **m,
        "planner": spec["variant"],
        "object": spec["object"],
        "object_name": spec["name"],
        "seed": spec["seed"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--profile", default="default", choices=["smoke", "default"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/losses")
    args = ap.parse_args(argv)
    if importlib.util.find_spec("air_embodied") is None:  # a checkout without an install
        sys.path.insert(0, os.path.join(HERE, "..", "src"))
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from air_embodied.bench import paired_table, resolve_objects, summarise
    from air_embodied.parallel import run_local

    if "default" not in args.variants:
        args.variants = ["default"] + args.variants
    specs = [
        {
            "variant": v,
            "object": path,
            "name": name,
            "seed": s,
            "views": args.views,
            "profile": args.profile,
            "out": str(Path(args.out) / v / name / f"seed{s}"),
        }
        for name, path in resolve_objects(args.objects)
        for s in args.seeds
        for v in args.variants
    ]
    results, failed = [], []
    for i, ok, res in run_local(_job, specs, workers=args.workers):
        sp = specs[i]
        if ok:
            results.append(res)
            print(
                f"{sp['variant']:18s} {sp['name']:14s} seed {sp['seed']}: PSNR {res['psnr']:.2f} dB, Chamfer "
                f"{res['chamfer'] * 1000:.2f} mm, F-score {res['fscore']:.3f} ({res['wall_s']:.0f} s)",
                flush=True,
            )
        else:
            failed.append((sp, res))
            print(f"{sp['variant']} {sp['name']} seed {sp['seed']} FAILED:\n{res}", flush=True)
    print(summarise(results, Path(args.out)))
    print(paired_table([dict(r, object=r["object_name"]) for r in results], baseline="default"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
