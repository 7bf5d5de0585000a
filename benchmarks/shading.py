"""What a manipulation does to the model's colours under the world's fixed lights, and what
world shading gives back.

    python benchmarks/shading.py [--objects tall_box flat_bottle PATH] [--seeds 0 1 2] [--profile default]
        [--views 20] [--variants world:0 world:1 headlight:0] [--planner uniform-knock] [--json FILE]

Each variant is ``LIGHTING:SHADING``: the world's lights (``world``: the room's two
directional lights and the headlight; ``headlight``: the headlight alone, in the world and
in the ground-truth renders) and the model's world shading degree (0: plain colours,
``splat/shading.py``). Every variant runs the same episodes (objects x seeds). Printed per
episode: the PSNR on the curve test views just before the first manipulation and at the
end (their difference: what the views after the manipulation did to the model), the final
PSNR and PSNR from under the object; then per variant the median of the differences and,
against the first variant, paired differences of the final PSNR with a 95% t interval.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np


def _interval(d):
    from scipy import stats

    d = np.asarray(d, float)
    if len(d) < 2:
        return float(d.mean()), float("nan"), float("nan")
    h = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    return float(d.mean()), float(d.mean() - h), float(d.mean() + h)


def run(objects, seeds, profile, views, variants, planner):
    from air_embodied.episode import EpisodeConfig, run_episode

    rows = []
    for obj in objects:
        for seed in seeds:
            for v in variants:
                lighting, shading = v.split(":")
                cfg = EpisodeConfig(
                    object=obj,
                    planner=planner,
                    views=views,
                    profile=profile,
                    seed=seed,
                    lighting=lighting,
                    shading_degree=int(shading),
                )
                with tempfile.TemporaryDirectory() as d:
                    m = run_episode(cfg, d, progress=False, log=lambda *a: None)
                curve = {c["n_views"]: c["psnr"] for c in m["curve"]}
                mv = m["manipulations"][0] if m["manipulations"] else None
                before = curve.get(mv["at_view"]) if mv else None
                row = {
                    "object": os.path.basename(str(obj).rstrip("/")),
                    "seed": seed,
                    "variant": v,
                    "psnr": m["psnr"],
                    "psnr_bottom": m["psnr_bottom"],
                    "psnr_before_manipulation": before,
                    "psnr_curve_end": m["curve"][-1]["psnr"],
                    "after_minus_before": (m["curve"][-1]["psnr"] - before) if before is not None else None,
                    "registration_refused": bool(mv and mv.get("registration_refused")),
                    "registration_error_mm": m["registration_error_mm"],
                }
                rows.append(row)
                fmt = lambda x: "n/a" if x is None else f"{x:.2f}"
                print(
                    f"{row['object']:>14} seed {seed} {v:>12}: before {fmt(before)}  end {fmt(row['psnr_curve_end'])}  "
                    f"(end - before {fmt(row['after_minus_before'])})  PSNR {m['psnr']:.2f}  bottom "
                    f"{fmt(m['psnr_bottom'])}" + ("  [registration refused]" if row["registration_refused"] else ""),
                    flush=True,
                )
    return rows


def report(rows, variants) -> dict:
    out = {}
    base = {(r["object"], r["seed"]): r for r in rows if r["variant"] == variants[0]}
    for v in variants:
        rs = [r for r in rows if r["variant"] == v]
        diffs = [
            r["after_minus_before"] for r in rs if r["after_minus_before"] is not None and not r["registration_refused"]
        ]
        paired = [r["psnr"] - base[(r["object"], r["seed"])]["psnr"] for r in rs if (r["object"], r["seed"]) in base]
        pb = [
            r["psnr_bottom"] - base[(r["object"], r["seed"])]["psnr_bottom"]
            for r in rs
            if (r["object"], r["seed"]) in base and r["psnr_bottom"] is not None
        ]
        out[v] = {
            "episodes": len(rs),
            "end_minus_before_median": float(np.median(diffs)) if diffs else None,
            "end_minus_before_min": min(diffs) if diffs else None,
            "n_end_below_before": sum(d < 0 for d in diffs),
            "psnr_vs_first": _interval(paired),
            "psnr_bottom_vs_first": _interval(pb) if pb else None,
        }
        o = out[v]
        print(
            f"{v:>12}: end - before median {o['end_minus_before_median']}, {o['n_end_below_before']} of {len(diffs)} "
            f"below 0; PSNR vs {variants[0]} "
            f"{o['psnr_vs_first'][0]:+.2f} [{o['psnr_vs_first'][1]:+.2f}, {o['psnr_vs_first'][2]:+.2f}] dB"
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--objects",
        nargs="+",
        default=["tall_box", "flat_bottle"],
        help="built-in names or mesh paths (objects that topple)",
    )
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--planner", default="uniform-knock")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=["world:0", "world:1", "headlight:0"],
        help="LIGHTING:SHADING pairs; the first is the baseline",
    )
    ap.add_argument("--json", help="write the rows and the summary here")
    args = ap.parse_args(argv)
    for v in args.variants:
        parts = v.split(":")
        if len(parts) != 2 or parts[0] not in ("world", "headlight") or parts[1] not in ("0", "1", "2"):
            ap.error(f"--variants: {v!r} is not LIGHTING:SHADING with LIGHTING world|headlight and SHADING 0|1|2")
    if any(s < 0 for s in args.seeds):
        ap.error("--seeds must be >= 0")
    from air_embodied.environment import setup_env

    setup_env()
    rows = run(args.objects, args.seeds, args.profile, args.views, args.variants, args.planner)
    summary = report(rows, args.variants)
    from air_embodied.timing import write_json

    write_json(args.json, {"rows": rows, "summary": summary, "args": vars(args)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
