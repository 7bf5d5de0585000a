"""Episodes per hour of ``air-embodied bench`` with K = 1 and K = 2 local workers, on a quiet
machine and beside one busy process (a pure-Python loop on one core).

    python benchmarks/workers.py [--profiles smoke default] [--episodes 4] [--json FILE]

Each measurement is a fresh bench of ``uniform`` on ``tall_box`` over seeds 0..episodes-1
(20 views at the default profile, 8 at smoke) in a new temporary directory, with the
thread count per worker left to the bench (cores / K). Compiled kernels are cached
before the first measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

VIEWS = {"smoke": 8, "default": 20}


def bench_seconds(profile: str, workers: int, episodes: int, busy: bool) -> float:
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "air_embodied.cli", "bench", "--objects", "tall_box", "--planners", "uniform", "--seeds", *map(str, range(episodes)),
               "--views", str(VIEWS[profile]), "--profile", profile, "--workers", str(workers), "--out", out]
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
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    bench_seconds("smoke", 1, 1, False)  # numba's cache and MuJoCo's first load
    recs = []
    print(f"{'profile':8s} {'load':6s} {'K':>2s} {'wall s':>8s} {'episodes/h':>11s}")
    for profile in args.profiles:
        for busy in (False, True):
            for k in (1, 2):
                s = bench_seconds(profile, k, args.episodes, busy)
                recs.append({"profile": profile, "busy": busy, "workers": k, "episodes": args.episodes, "wall_s": s, "episodes_per_h": args.episodes * 3600 / s})
                print(f"{profile:8s} {'busy' if busy else 'quiet':6s} {k:2d} {s:8.1f} {recs[-1]['episodes_per_h']:11.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(recs, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
    sys.exit(main())
