"""One results table from several bench folders, with paired differences against baselines.

    python benchmarks/tables.py OUT RUN[:PLANNER,...] ... [--against uniform fisherrf air]

Each RUN is a bench's --out (its finished episodes are read from their metrics.json);
``:air,uniform`` keeps only those planners of it; an episode (object, planner, seed) that a
later RUN holds too is taken from the later one (a re-run). Writes OUT/results.md and OUT/results.csv
(the bench's own tables) and prints the main table and one paired table per --against
planner (same object and seed, bootstrap 95% intervals). BENCHMARKS.md's Table I is
``python benchmarks/tables.py /tmp/table1 runs/table1_v3:fisherrf,uniform runs/table1_v3b
runs/table1_v4 runs/table1_v4a``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from air_embodied.bench import paired_table, summarise, table_rows

ORDER = [
    "air",
    "air-no-manip",
    "air-no-loop",
    "llm-only",
    "uniform-knock",
    "random",
    "uniform",
    "uncertainty",
    "fisherrf",
]


def load(spec: str) -> list[dict]:
    folder, _, planners = spec.partition(":")
    keep = set(planners.split(",")) if planners else None
    found = sorted(Path(folder).rglob("metrics.json"))
    if not found:
        raise SystemExit(f"{folder}: no finished episode (metrics.json) in it")
    runs = [json.loads(p.read_text()) for p in found]
    return [m for m in runs if keep is None or m["planner"] in keep]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("runs", nargs="+", metavar="RUN[:PLANNER,...]")
    ap.add_argument("--against", nargs="*", default=["uniform"], help="baselines of the paired tables")
    args = ap.parse_args()
    by_key: dict[tuple, dict] = {}
    replaced = 0
    for spec in args.runs:
        for m in load(spec):
            key = (m["object"].rstrip("/").split("/")[-1], m["planner"], m["seed"])
            replaced += key in by_key
            by_key[key] = m  # a later folder's re-run of the same episode wins
    res = list(by_key.values())
    res.sort(
        key=lambda r: (ORDER.index(r["planner"]) if r["planner"] in ORDER else len(ORDER), r["planner"], r["seed"])
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summarise(res, out, against=args.against)
    md = (out / "results.md").read_text()
    table = md[md.index("| object | planner") :]
    print(f"{len(res)} episodes ({replaced} replaced by a later folder's re-run)\n\n" + table[: table.index("\n\n")])
    rows = table_rows(res)
    for b in args.against:
        print("\n" + paired_table(rows, b))


if __name__ == "__main__":
    main()
