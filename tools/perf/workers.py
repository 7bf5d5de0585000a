"""Episodes per hour of ``air-embodied bench`` with K = 1 and K = 2 local workers, on a quiet
machine and beside one busy process (a pure-Python loop on one core).

    python tools/perf/workers.py [--profiles smoke default] [--loads quiet busy] \
        [--episodes 4] [--rounds 1] [--json FILE]

Each measurement is a fresh bench of ``uniform`` on ``tall_box`` over seeds 0..episodes-1
(20 views at the default profile, 8 at smoke) in a new temporary directory, with the
thread count per worker left to the bench (cores / K). Compiled kernels are cached
before the first measurement. With ``--rounds R`` each (profile, load) is measured R
times, K = 1 and K = 2 in alternating order from round to round, and a summary gives the
median wall times, their ratio and each round's K = 1 / K = 2 ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

VIEWS = {"smoke": 8, "default": 20}


def bench_seconds(profile: str, workers: int, episodes: int, busy: bool) -> float:
    with tempfile.TemporaryDirectory() as out:
        cmd = [
            sys.executable,
            "-m",
            "air_embodied.cli",
            "bench",
            "--objects",
            "tall_box",
            "--planners",
            "uniform",
            "--seeds",
            *map(str, range(episodes)),
            "--views",
            str(VIEWS[profile]),
            "--profile",
            profile,
            "--workers",
            str(workers),
            "--out",
            out,
        ]
        load = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
        try:
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            return time.perf_counter() - t0
        finally:
            if load is not None:
                load.kill()
                load.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", nargs="+", default=["smoke", "default"], choices=list(VIEWS))
    ap.add_argument("--loads", nargs="+", default=["quiet", "busy"], choices=["quiet", "busy"])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument(
        "--rounds", type=int, default=1, help="measurements of each (profile, load), K = 1 and 2 alternating in order"
    )
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.rounds < 1:
        ap.error(f"--episodes {args.episodes} --rounds {args.rounds}: both must be at least 1")
    bench_seconds("smoke", 1, 1, False)  # numba's cache and MuJoCo's first load
    recs = []
    print(f"{'profile':8s} {'load':6s} {'round':>5s} {'K':>2s} {'wall s':>8s} {'episodes/h':>11s}")
    for profile in args.profiles:
        for load in args.loads:
            for r in range(args.rounds):
                for k in (1, 2) if r % 2 == 0 else (2, 1):
                    s = bench_seconds(profile, k, args.episodes, load == "busy")
                    recs.append(
                        {
                            "profile": profile,
                            "busy": load == "busy",
                            "round": r,
                            "workers": k,
                            "episodes": args.episodes,
                            "wall_s": s,
                            "episodes_per_h": args.episodes * 3600 / s,
                        }
                    )
                    print(
                        f"{profile:8s} {load:6s} {r:5d} {k:2d} {s:8.1f} {recs[-1]['episodes_per_h']:11.1f}", flush=True
                    )
                    if args.json:  # after each measurement: a cut-off run keeps what it measured
                        with open(args.json, "w") as f:
                            json.dump(recs, f, indent=1)
    print(summary(recs))
    return 0


def summary(recs: list[dict]) -> str:
    """Per (profile, load): median wall s at K = 1 and 2, their ratio (K = 2's speed-up)
    and each round's K = 1 / K = 2 ratio."""
    lines = ["profile  load   median K=1  median K=2  K=1/K=2  per round"]
    for key in dict.fromkeys((r["profile"], r["busy"]) for r in recs):
        wall = {
            k: {r["round"]: r["wall_s"] for r in recs if (r["profile"], r["busy"]) == key and r["workers"] == k}
            for k in (1, 2)
        }
        rounds = sorted(set(wall[1]) & set(wall[2]))
        if not rounds:
            continue
        m1, m2 = statistics.median(wall[1][r] for r in rounds), statistics.median(wall[2][r] for r in rounds)
        per = " ".join(f"{wall[1][r] / wall[2][r]:.2f}" for r in rounds)
        lines.append(f"{key[0]:8s} {'busy' if key[1] else 'quiet':6s} {m1:10.1f}  {m2:10.1f}  {m1 / m2:6.2f}x  {per}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "src"))
    sys.exit(main())
