"""Registration after a knock-over, checked by rendering the model: which fits are right,
what the render check scores them, which it accepts.

    python benchmarks/registration_check.py [--objects tall_box flat_bottle PATH ...] [--planners uniform-knock air]
        [--seeds 0 1 2 3 4] [--profile default] [--views 20] [--full] [--json FILE]

Each episode runs until its first registration (``--full``: to its end, every
manipulation counted) with the render check scoring every alternative fit but refusing
none, and the simulator's true motion scores each fit (mm at the object's centre, deg).
Printed: per registration the error of ICP's own pick (what was merged before the check)
and of the render check's pick, its score and lead; then, for the shipped ``AcceptPolicy``, the share of
registrations within 5 mm / 3 deg, the share refused, and the accepted ones outside
5 mm / 3 deg (the silent failures, which must be none). The rows in ``--json`` let a new
policy be tried without running again (``--rows FILE``).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile

import numpy as np

OK_MM, OK_DEG = 5.0, 3.0


class _Done(Exception):
    pass


def _rows(objects, planners, seeds, profile, views, full):
    import air_embodied.episode.manipulation as chain
    from air_embodied.episode import Episode, EpisodeConfig, EpisodeError
    from air_embodied.geometry import inverse
    from air_embodied.perception import AcceptPolicy

    rows = []
    seen = {}
    real_check = chain.check_registration

    def check(reg, *a, **k):  # keep ICP's own pick (before the render check reorders and refines)
        seen["icp"] = reg.alternatives[0].T
        return real_check(reg, *a, **k)

    chain.check_registration = check
    for obj in objects:
        for planner in planners:
            for seed in seeds:

                def recording(ep, register, a, found, views, render, again=False):
                    reg, verdict = register(a, found, views, render, again)
                    ep.n_registered = getattr(ep, "n_registered", 0) + (not again)
                    truth = [ep.eval.registration_error(inverse(f.T)) for f in reg.alternatives]
                    icp = ep.eval.registration_error(inverse(seen["icp"]))
                    rows.append(
                        {
                            "object": os.path.basename(str(obj).rstrip("/")),
                            "planner": planner,
                            "seed": seed,
                            "again": again,
                            "kind": a.kind,
                            "manipulation": ep.n_registered,
                            "fits": [
                                {
                                    "fitness": f.fitness,
                                    "plausible": f.plausible,
                                    "error_mm": t[0],
                                    "error_deg": t[1],
                                    **g.summary(),
                                }
                                for f, t, g in zip(reg.alternatives, truth, verdict.agreements)
                            ],
                            "icp_error_mm": icp[0],
                            "icp_error_deg": icp[1],
                            "verdict": {k: v for k, v in verdict.summary().items() if k != "agreements"},
                        }
                    )
                    if not full:
                        raise _Done
                    return reg, verdict

                with tempfile.TemporaryDirectory() as d:
                    ep = Episode(
                        EpisodeConfig(object=obj, planner=planner, views=views, profile=profile, seed=seed),
                        d,
                        progress=False,
                        log=lambda *a: None,
                    )
                    # record every fit, trust none: the verdicts are computed again from the rows
                    ep.chain.accept = AcceptPolicy(min_score=0.0, min_margin=-1.0, min_fitness=0.0)
                    ep.chain.register = functools.partial(recording, ep, ep.chain.register)
                    try:
                        ep.run()
                    except _Done:
                        pass
                    except EpisodeError as e:  # e.g. an object too small for the profile's images
                        print(f"{obj} {planner} seed {seed}: {e}", file=sys.stderr, flush=True)
                    finally:
                        ep.world.close()
                name = os.path.basename(str(obj).rstrip("/"))
                print(
                    f"{name} {planner} seed {seed}: "
                    f"{sum(1 for r in rows if (r['object'], r['planner'], r['seed']) == (name, planner, seed))} "
                    "registration(s)",
                    file=sys.stderr,
                    flush=True,
                )
    chain.check_registration = real_check
    return rows


def _ok(f) -> bool:
    return f["error_mm"] <= OK_MM and f["error_deg"] <= OK_DEG


def decide(row: dict, policy) -> tuple[bool, dict]:
    """The policy's decision on a recorded registration (``render_check.judge``)."""
    from air_embodied.perception import RenderAgreement
    from air_embodied.perception.render_check import judge

    fits = row["fits"]
    ags = [
        RenderAgreement(
            **{k: f[k] for k in ("score", "depth_share", "silhouette_iou", "colour_share", "ncc", "pixels")}
        )
        for f in fits
    ]
    v = judge([f["plausible"] for f in fits], [f["fitness"] for f in fits], ags, policy)
    return v.accepted, {**fits[v.chosen], "margin": v.margin}


def report(rows, policy) -> dict:
    # the last registration of each manipulation decides (a second one after more views)
    last = {}
    for r in rows:
        last[(r["object"], r["planner"], r["seed"], r.get("manipulation", 0))] = r
    final = list(last.values())
    print(
        f"{'object':>22} {'planner':>14} {'seed':>4} {'ICP pick mm/deg':>18} {'render pick mm/deg':>19} {'score':>6} "
        f"{'lead':>6}  verdict"
    )
    n_ok = n_ref = n_bad = 0
    for r in final:
        ic = {"error_mm": r["icp_error_mm"], "error_deg": r["icp_error_deg"]}
        acc, ch = decide(r, policy)
        good = _ok(ch)
        n_ok += good and acc
        n_ref += not acc
        n_bad += acc and not good
        v = "accepted" if acc else "refused"
        print(
            f"{r['object']:>22} {r['planner']:>14} {r['seed']:>4} {ic['error_mm']:>9.1f}/{ic['error_deg']:<8.1f} "
            f"{ch['error_mm']:>9.1f}/{ch['error_deg']:<9.1f} {ch['score']:>6.2f} {ch['margin']:>6.2f}  "
            f"{v}{'' if good else ' (wrong fit)'}"
        )
    n = max(len(final), 1)
    right = [f["score"] for r in final for f in r["fits"] if _ok(f)]
    wrong = [f["score"] for r in final for f in r["fits"] if not _ok(f)]
    summary = {
        "registrations": len(final),
        "within_5mm_3deg_accepted": n_ok / n,
        "refused": n_ref / n,
        "accepted_outside": n_bad,
        "score_right_fits": _quantiles(right),
        "score_wrong_fits": _quantiles(wrong),
    }
    print(
        f"\n{len(final)} registrations: {n_ok / n:.0%} accepted within {OK_MM:g} mm / {OK_DEG:g} deg, {n_ref / n:.0%} "
        f"refused, {n_bad} accepted outside"
    )
    print(
        f"render score of fits within {OK_MM:g} mm / {OK_DEG:g} deg: {summary['score_right_fits']}; of fits outside: "
        f"{summary['score_wrong_fits']}"
    )
    return summary


def _quantiles(x):
    if not x:
        return None
    q = np.quantile(x, [0.0, 0.1, 0.5, 0.9, 1.0])
    return {"n": len(x), **{k: round(float(v), 3) for k, v in zip(("min", "p10", "median", "p90", "max"), q)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--objects",
        nargs="+",
        default=["tall_box", "flat_bottle", "two_tone_box", "thin_tube", "plain_can", "can"],
        help="built-in names or mesh paths",
    )
    ap.add_argument(
        "--planners",
        nargs="+",
        default=["uniform-knock"],
        help="planners whose knock-overs are registered (default: uniform-knock)",
    )
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="episode seeds (default: 0 1 2)")
    ap.add_argument("--profile", default="default", help="episode profile (default: default)")
    ap.add_argument("--views", type=int, default=20, help="view budget (default: 20)")
    ap.add_argument(
        "--full",
        action="store_true",
        help="run every episode to its end (every manipulation), not only to its first registration",
    )
    ap.add_argument("--rows", help="score recorded rows (a --json file) instead of running episodes")
    ap.add_argument("--json", help="write the rows and the summary here")
    args = ap.parse_args(argv)
    if any(s < 0 for s in args.seeds):
        ap.error("--seeds must be >= 0")
    from air_embodied.environment import setup_env

    setup_env()
    from air_embodied.perception import AcceptPolicy
    from air_embodied.world import ObjectError, get_object

    for o in [] if args.rows else args.objects:
        try:
            get_object(o)
        except ObjectError as e:
            ap.error(f"--objects: {e}")
    if args.rows:
        rows = json.loads(open(args.rows).read())["rows"]
    else:
        rows = _rows(args.objects, args.planners, args.seeds, args.profile, args.views, args.full)
    from air_embodied.episode import PROFILES

    policy = AcceptPolicy(min_score=PROFILES[args.profile].registration_min_score)
    summary = report(rows, policy)
    from air_embodied.timing import write_json

    write_json(args.json, {"rows": rows, "summary": summary, "policy": policy.__dict__, "args": vars(args)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
