"""What a fresh process pays before it trains: imports, the first iteration, peak memory.

    python tools/perf/startup.py [--runs 3] [--against OTHER/src]

Each run is a new interpreter that imports the trainer, builds a small scene (300
Gaussians on a sphere, 4 views at 32^2; ``tests/helpers``), then constructs a
``Trainer`` and runs one iteration (compiled kernels from numba's cache, which a first
run here fills). Prints per run the seconds to the end of the imports and scene, the
seconds of the ``Trainer`` and its first iteration, the whole process's wall time and its
peak resident memory, then the medians. ``--against``: another tree's ``src`` (e.g. from
``git archive``), run alternately with this one (``PYTHONPATH``). Threads: numba 1.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
CHILD = """
import sys, time, json
t0 = time.perf_counter()
sys.path.insert(0, {tests!r})
from helpers import perturbed, render_views, ring_cameras, sphere_scene
from air_embodied.splat.trainer import Trainer
gt = sphere_scene(300)
views = render_views(gt, ring_cameras(4), 32, 32)
t1 = time.perf_counter()
tr = Trainer(perturbed(gt))
tr.add_views(views)
tr.train(1)
t2 = time.perf_counter()
peak = next(int(line.split()[1]) / 1024 for line in open("/proc/self/status") if line.startswith("VmHWM"))
print(json.dumps({{"imports_s": t1 - t0, "first_iteration_s": t2 - t1, "peak_mb": peak}}))
"""


def one(src: str | None) -> dict:
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    if src:
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", CHILD.format(tests=os.path.join(HERE, "..", "..", "tests"))],
        env=env,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(
            f"startup.py: the child failed ({'tree ' + src if src else 'this tree'}):\n{out.stderr[-2000:]}"
        )
    return {**json.loads(out.stdout.strip().splitlines()[-1]), "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--against", help="another tree's src folder, run alternately")
    args = ap.parse_args(argv)
    if args.against and not os.path.isfile(os.path.join(args.against, "air_embodied", "splat", "trainer.py")):
        ap.error(f"--against: no air_embodied/splat/trainer.py under {args.against}")
    this = os.path.join(HERE, "..", "..", "src")
    trees = {"other": args.against, "this": this} if args.against else {"this": this}
    for src in trees.values():  # numba's cache for both trees
        one(src)
    recs: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(args.runs):
        for name, src in trees.items():
            r = one(src)
            recs[name].append(r)
            print(
                f"{name}: imports and scene {r['imports_s']:.2f} s, Trainer and its first iteration "
                f"{r['first_iteration_s']:.2f} s, process {r['wall_s']:.2f} s, peak {r['peak_mb']:.0f} MB",
                flush=True,
            )
    for name, rs in recs.items():
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        print(
            f"median, {name}: imports and scene {med['imports_s']:.2f} s, Trainer and its first iteration "
            f"{med['first_iteration_s']:.2f} s, process {med['wall_s']:.2f} s, peak {med['peak_mb']:.0f} MB"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
