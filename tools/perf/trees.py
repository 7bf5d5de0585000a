"""Episodes of two source trees side by side: wall time and paired quality, one run.

    git archive <commit> src | tar -x -C /tmp/before
    python tools/perf/trees.py --before /tmp/before/src [--after src] [--objects tall_box] [--seeds 0 1 2]
        [--planner uniform] [--views 20] [--profile default] [--out runs/trees]

For every (object, seed) pair both trees run the same `air-embodied run` episode, each in
a process of its own with its ``src`` first on ``PYTHONPATH`` (the order alternating from
pair to pair, so a drift of the machine's speed falls on both alike). Before the timed
episodes each tree runs one untimed episode of 5 views with the same settings, so that
neither pays numba's compilation inside them. Prints each pair's wall times (the whole
process, imports included), the medians and their ratio, and the paired differences
after - before of PSNR, Chamfer distance and F-score (mean, bootstrap 95% interval over
the pairs; none for a single pair). Each finished episode is recorded in
``OUT/trees.jsonl`` as it ends; a second call with the same ``--out`` and settings goes on
from there.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT / "src"))

from air_embodied.bench import bootstrap_interval  # noqa: E402

QUALITY = (("psnr", "PSNR", "dB", 1.0), ("chamfer", "Chamfer", "mm", 1000.0), ("fscore", "F-score", "", 1.0))


def check_tree(src: str, flag: str) -> str:
    """``src`` as an absolute path once a fresh interpreter with it first on PYTHONPATH
    imports ``air_embodied`` from it; SystemExit naming ``flag`` otherwise."""
    src = os.path.abspath(src)
    if not os.path.isfile(os.path.join(src, "air_embodied", "__init__.py")):
        raise SystemExit(
            f"{flag} {src}: no air_embodied package in it; give a tree's src folder (e.g. from `git archive <commit> "
            "src | tar -x -C /tmp/before`)"
        )
    got = subprocess.run(
        [sys.executable, "-c", "import air_embodied; print(air_embodied.__file__)"],
        env=_env(src),
        capture_output=True,
        text=True,
    )
    if got.returncode != 0:
        raise SystemExit(f"{flag} {src}: importing air_embodied from it failed:\n{got.stderr.strip()}")
    if not os.path.abspath(got.stdout.strip()).startswith(src + os.sep):
        raise SystemExit(
            f"{flag} {src}: a process with it on PYTHONPATH imported air_embodied from {got.stdout.strip()} instead"
        )
    return src


def _env(src: str) -> dict:
    return {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}


def run_episode(src: str, out: Path, obj: str, seed: int, planner: str, views: int, profile: str) -> dict:
    """One `air-embodied run` of tree ``src`` into ``out`` (fresh); its metrics.json with the
    process's wall time in seconds added as ``process_s``."""
    cmd = [
        sys.executable,
        "-c",
        "import sys; from air_embodied.cli import main; sys.exit(main())",
        "run",
        "--object",
        obj,
        "--seed",
        str(seed),
        "--planner",
        planner,
        "--views",
        str(views),
        "--profile",
        profile,
        "--out",
        str(out),
        "--quiet",
    ]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=_env(src), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0 or not (out / "metrics.json").exists():
        raise RuntimeError(
            f"episode {obj} seed {seed} of {src} failed (exit {done.returncode}); its "
            f"output:\n{(done.stdout + done.stderr)[-3000:]}"
        )
    return {**json.loads((out / "metrics.json").read_text()), "process_s": wall}


def _interval(d: list[float]) -> tuple[float, float] | None:
    """The bootstrap 95% interval of the mean of ``d`` (``bench.bootstrap_interval``), None
    below two values: one pair has no spread to resample."""
    return bootstrap_interval(d) if len(d) >= 2 else None


def report(rows: list[dict]) -> str:
    """The text ``main`` prints for ``rows`` (dicts with object, seed, tree "before" or
    "after", process_s and the metrics): per pair wall times, medians and their ratio, the
    paired quality differences (after - before)."""
    pairs = {}
    for r in rows:
        pairs.setdefault((r["object"], r["seed"]), {})[r["tree"]] = r
    pairs = {k: v for k, v in sorted(pairs.items()) if len(v) == 2}
    if not pairs:
        return "no pair has finished yet"
    lines = [
        f"{o} seed {s}: {p['before']['process_s']:.1f} -> {p['after']['process_s']:.1f} s"
        for (o, s), p in pairs.items()
    ]
    before = statistics.median(p["before"]["process_s"] for p in pairs.values())
    after = statistics.median(p["after"]["process_s"] for p in pairs.values())
    lines.append(f"median wall time over {len(pairs)} pair(s): {before:.1f} -> {after:.1f} s ({before / after:.2f}x)")
    for key, name, unit, scale in QUALITY:
        d = [
            scale * (p["after"][key] - p["before"][key])
            for p in pairs.values()
            if p["after"].get(key) is not None and p["before"].get(key) is not None
        ]
        if not d:
            continue
        ci = _interval(d)
        each = ", ".join(f"{x:+.3f}" for x in d)
        lines.append(
            f"{name} after - before: mean {statistics.fmean(d):+.3f} {unit}".rstrip()
            + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "")
            + f" (each pair: {each})"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="the earlier tree's src folder")
    ap.add_argument("--after", default=str(ROOT / "src"), help="the later tree's src folder (default: this checkout's)")
    ap.add_argument("--objects", nargs="+", default=["tall_box"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--planner", default="uniform")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--profile", choices=["smoke", "default"], default="default")
    ap.add_argument(
        "--out", default="", help="keep the run directories and trees.jsonl here (default: a temporary folder)"
    )
    args = ap.parse_args(argv)
    trees = {"before": check_tree(args.before, "--before"), "after": check_tree(args.after, "--after")}
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="trees-"))
    out.mkdir(parents=True, exist_ok=True)
    log = out / "trees.jsonl"
    settings = {"planner": args.planner, "views": args.views, "profile": args.profile, **trees}
    rows = []
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            if {k: r.get(k) for k in settings} == settings:
                rows.append(r)
    have = {(r["object"], r["seed"], r["tree"]) for r in rows}
    print(f"before {trees['before']}\nafter  {trees['after']}\nrun directories in {out}", flush=True)
    for name, src in trees.items():  # untimed, the same profile: numba's cache filled before the timed episodes
        print(f"warm-up episode of {name} ...", flush=True)
        run_episode(
            src, Path(tempfile.mkdtemp(prefix=f"warm-{name}-")), args.objects[0], 0, args.planner, 5, args.profile
        )
    i = 0
    for obj in args.objects:
        for seed in args.seeds:
            order = ["before", "after"] if i % 2 == 0 else ["after", "before"]
            i += 1
            for name in order:
                if (obj, seed, name) in have:
                    continue
                run_dir = out / name / f"{obj}_s{seed}"
                if run_dir.exists():  # a half-finished episode would resume, and its time would be a part's
                    shutil.rmtree(run_dir)
                m = run_episode(trees[name], run_dir, obj, seed, args.planner, args.views, args.profile)
                row = {
                    "object": obj,
                    "seed": seed,
                    "tree": name,
                    **settings,
                    "process_s": m["process_s"],
                    **{k: m.get(k) for k, *_ in QUALITY},
                }
                with log.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                rows.append(row)
                print(f"{obj} seed {seed} {name}: {m['process_s']:.1f} s, PSNR {m['psnr']:.2f} dB", flush=True)
    print(report(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
