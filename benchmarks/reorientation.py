"""Reorientation in the episode: how often pick, turn and place puts the object on a side,
how it fails, what it costs, and how the registration after it fares.

    python benchmarks/reorientation.py [--objects block cup can PATH ...] [--seeds 0 1 2]
        [--profile smoke] [--views 10] [--knock-objects tall_box] [--workers 2] [--json FILE]
        [--keep DIR]

Each episode runs ``uniform-reorient`` (Uniform's views, one scripted reorientation once half
the views are spent, a failed grasp tried once more) until its manipulations are done,
then stops: the outcome is read as the robot reads it (the gripper's report, then the
registered motion), and the simulator's true motion scores it. ``--knock-objects`` run
``uniform-knock`` the same way, for a knock-over's robot time beside a reorientation's.

Printed per episode: whether a grasp fitted (the planner's reason when not), the outcome
as the robot concluded it, the true tilt and the true angle between the object's up axis
and the planned one ("up err"), the registration's true error, the robot time; then the
share ``reoriented`` among the episodes where a grasp was offered, the share truly on the
planned side (a refused registration leaves the robot's outcome "unknown" whatever
happened), and every outcome by kind.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import sys
import tempfile

BUILTIN = ("block", "cup", "can")
TRUE_REORIENTED_DEG = (
    30.0  # the true up axis this close to the planned one: the turn went as planned (the robot's own test)
)


class _Done(Exception):
    pass


def run_one(job: tuple) -> dict:
    """One episode up to the end of its manipulations; its row."""
    obj, planner, seed, profile, views, keep = job
    from air_embodied.episode import Episode, EpisodeConfig, EpisodeError
    from air_embodied.parallel import set_threads

    set_threads(1)
    lines: list[str] = []
    name = os.path.basename(str(obj).rstrip("/"))
    row = {"object": name, "planner": planner, "seed": seed, "manipulations": []}
    where = (
        contextlib.nullcontext(os.path.join(keep, name, planner, f"seed{seed}"))
        if keep
        else tempfile.TemporaryDirectory()
    )
    with where as d:
        ep = Episode(
            EpisodeConfig(object=obj, planner=planner, views=views, profile=profile, seed=seed),
            d,
            progress=False,
            log=lines.append,
        )
        manipulate = ep._manipulate

        def once(a, plan):
            manipulate(a, plan)
            last = ep.manipulations[-1] if ep.manipulations else {}
            if last.get("outcome") != "grasp_failed" or ep.manip_left <= 0:
                raise _Done

        ep._manipulate = once
        try:
            ep.run()
        except _Done:
            pass
        except EpisodeError as e:
            row["error"] = str(e)
        finally:
            ep.world.close()
        steps = [s for s in ep.steps if s.get("kind") == "manipulation"]
        for mv, s in zip(ep.manipulations, steps, strict=False):
            row["manipulations"].append(
                {
                    **{
                        k: mv.get(k)
                        for k in (
                            "kind",
                            "outcome",
                            "grip",
                            "turn_deg",
                            "tilt_deg",
                            "registration_refused",
                            "registration_error_mm",
                            "registration_error_deg",
                        )
                    },
                    "true_tilt_deg": s.get("true_tilt_deg"),
                    "true_up_error_deg": s.get("true_up_error_deg"),
                    "robot_time_s": s["cost"]["time_s"] if "cost" in s else None,
                    "tool_m": s["cost"]["tool_m"] if "cost" in s else None,
                    "max_penetration_mm": 1000 * s.get("true_max_penetration_m", 0.0),
                }
            )
    row["no_manipulation"] = next((ln.split(": ", 2)[-1] for ln in lines if ": no " in ln), None)
    return row


def outcome_of(row: dict) -> str:
    """The episode's outcome: that of its last manipulation (after a retried grasp, the retry's)."""
    if not row["manipulations"]:
        return "none offered"
    return row["manipulations"][-1]["outcome"]


def report(rows: list[dict]) -> dict:
    head = f"{'object':>22} {'planner':>16} {'seed':>4}  {'outcome':<14} {'tilt':>5} {'up err':>6} {'reg mm/deg':>12}"
    print(f"{head} {'robot s':>8}  note")
    for r in rows:
        o = outcome_of(r)
        last = r["manipulations"][-1] if r["manipulations"] else {}
        reg = (
            f"{last['registration_error_mm']:.1f}/{last['registration_error_deg']:.1f}"
            if last.get("registration_error_mm") is not None
            else "-"
        )
        t = sum(m["robot_time_s"] or 0.0 for m in r["manipulations"])
        note = r.get("error") or r.get("no_manipulation") or ""
        if last.get("registration_refused"):
            note = "registration refused " + note
        if len(r["manipulations"]) > 1:
            note = f"after {len(r['manipulations']) - 1} failed grasp(s) " + note
        tilt, up = last.get("true_tilt_deg"), last.get("true_up_error_deg")
        print(
            f"{r['object']:>22} {r['planner']:>16} {r['seed']:>4}  {o:<14} "
            f"{'-' if tilt is None else f'{tilt:.0f}':>5} {'-' if up is None else f'{up:.0f}':>6} {reg:>12} "
            f"{t:>8.1f}  {note[:90]}"
        )
    summary = {}
    for planner in sorted({r["planner"] for r in rows}):
        mine = [r for r in rows if r["planner"] == planner]
        offered = [r for r in mine if r["manipulations"]]
        kinds = collections.Counter(outcome_of(r) for r in mine)
        good = "reoriented" if planner == "uniform-reorient" else "toppled"
        times = sorted(m["robot_time_s"] for r in offered for m in r["manipulations"] if m["robot_time_s"])
        median = times[len(times) // 2] if times else None
        truly = sum(
            1 for r in offered if (r["manipulations"][-1].get("true_up_error_deg") or 180.0) <= TRUE_REORIENTED_DEG
        )
        summary[planner] = {
            "episodes": len(mine),
            "offered": len(offered),
            f"share_{good}_of_offered": (kinds[good] / len(offered)) if offered else None,
            "share_truly_on_the_planned_side_of_offered": (truly / len(offered)) if offered else None,
            "outcomes": dict(kinds),
            "median_robot_time_s": median,
        }
        share = f"{kinds[good] / len(offered):.0%}" if offered else "-"
        true_share = f"{truly / len(offered):.0%}" if offered and planner == "uniform-reorient" else "-"
        print(
            f"\n{planner}: {len(mine)} episodes, a manipulation in {len(offered)}; {good} {share} of those "
            f"(truly within {TRUE_REORIENTED_DEG:.0f} deg of the planned up axis: {true_share}); "
            f"outcomes {dict(kinds)}; median robot time per manipulation "
            f"{'-' if median is None else f'{median:.1f} s'}"
        )
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=list(BUILTIN), help="built-in names or mesh paths")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="episode seeds (default: 0 1 2)")
    ap.add_argument("--profile", default="smoke", help="episode profile (default: smoke)")
    ap.add_argument("--views", type=int, default=10, help="view budget (default: 10)")
    ap.add_argument("--knock-objects", nargs="*", default=[], help="objects to knock over for comparison")
    ap.add_argument("--workers", type=int, default=2, help="episodes run at once (default: 2)")
    ap.add_argument("--json", help="write the rows and the summary here")
    ap.add_argument("--keep", help="keep each episode's folder under DIR/OBJECT/PLANNER/seedN (default: discarded)")
    args = ap.parse_args(argv)
    if any(s < 0 for s in args.seeds):
        ap.error("--seeds must be >= 0")
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    from air_embodied.environment import setup_env

    setup_env()
    from air_embodied.episode import PROFILES
    from air_embodied.world import ObjectError, get_object

    if args.profile not in PROFILES:
        ap.error(f"--profile: choose {', '.join(PROFILES)}")
    for o in args.objects + args.knock_objects:
        try:
            get_object(o)
        except ObjectError as e:
            ap.error(f"--objects: {e}")
    jobs = [(o, "uniform-reorient", s, args.profile, args.views, args.keep) for o in args.objects for s in args.seeds]
    jobs += [
        (o, "uniform-knock", s, args.profile, args.views, args.keep) for o in args.knock_objects for s in args.seeds
    ]
    rows = []
    if args.workers == 1:
        for j in jobs:
            rows.append(run_one(j))
            print(f"{len(rows)}/{len(jobs)} {rows[-1]['object']} seed {rows[-1]['seed']}", file=sys.stderr, flush=True)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            for r in pool.imap(run_one, jobs):
                rows.append(r)
                print(f"{len(rows)}/{len(jobs)} {r['object']} seed {r['seed']}", file=sys.stderr, flush=True)
    summary = report(rows)
    from air_embodied.timing import write_json

    write_json(args.json, {"rows": rows, "summary": summary, "args": vars(args)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
