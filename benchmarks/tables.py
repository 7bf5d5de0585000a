"""One results table from several bench folders, with paired differences against baselines.

    python benchmarks/tables.py OUT RUN[:PLANNER,...] ... [--against uniform fisherrf air]
        [--best-of uniform-knock uniform-reorient]

Each RUN is a bench's --out (its finished episodes are read from their metrics.json);
``:air,uniform`` keeps only those planners of it; an episode (object, planner, seed) that a
later RUN holds too is taken from the later one (a re-run). Writes OUT/results.md and OUT/results.csv
(the bench's own tables) and prints the main table and one paired table per --against
planner (same object and seed, bootstrap 95% intervals); with --best-of, one row per object
of ``air`` against the better (by mean PSNR) of those planners there, and against
``fisherrf``, with ``air``'s manipulations. BENCHMARKS.md's Table I is
``python benchmarks/tables.py /tmp/table1 runs/table1 --against uniform fisherrf
--best-of uniform-knock uniform-reorient``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from air_embodied.bench import (
    difference_cell,
    manipulation_outcome,
    paired_differences,
    paired_table,
    summarise,
    table_rows,
)

ORDER = [
    "air",
    "air-no-manip",
    "air-no-loop",
    "llm-only",
    "uniform-knock",
    "uniform-reorient",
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


def _manipulations(rows: list[dict]) -> str:
    """The manipulations of some episodes by kind, e.g. "knock-over at 13–14: toppled 3"
    (after that many views; each counted by ``manipulation_outcome``)."""
    by: dict[str, list[dict]] = {}
    for r in rows:
        for m in r.get("manipulations") or []:
            by.setdefault(m["kind"], []).append(m)
    parts = []
    for kind, ms in sorted(by.items()):
        at = sorted({m["at_view"] for m in ms})
        span = f"{at[0]}" if len(at) == 1 else f"{at[0]}–{at[-1]}"
        counts: dict[str, int] = {}
        for m in ms:
            k = manipulation_outcome(m).replace("_", " ")
            counts[k] = counts.get(k, 0) + 1
        parts.append(f"{kind.replace('_', '-')} at {span}: " + ", ".join(f"{k} {n}" for k, n in sorted(counts.items())))
    return "; ".join(parts) or "none"


BEST = "the better fixed"  # the label of the better fixed planner's episodes, per object


def best_of_table(rows: list[dict], fixed: list[str], planner: str = "air", against: str = "fisherrf") -> str:
    """Markdown, one row per object: ``planner`` against the better of ``fixed`` there (by
    mean PSNR over seeds; "did none" where it executed no manipulation on the object) and
    against ``against``, paired over seeds (``paired_differences``), with its
    manipulations; the last row pools every object's pairs."""
    lines = [
        f"| object | better fixed | `{planner}` − it: Δ PSNR | Δ PSNR bottom | `{planner}` − `{against}`: Δ PSNR "
        f"| `{planner}`'s manipulations |",
        "|---|---|---|---|---|---|",
    ]
    keys = ("psnr", "psnr_bottom")
    pooled: list[dict] = []  # every object's planner, against and better-fixed episodes
    for obj in dict.fromkeys(r["object"] for r in rows):
        rs = [r for r in rows if r["object"] == obj]
        means = {f: np.mean([r["psnr"] for r in rs if r["planner"] == f]) for f in fixed}
        means = {f: v for f, v in means.items() if np.isfinite(v)}
        if not means or not any(r["planner"] == planner for r in rs):
            continue
        f = max(means, key=means.get)
        best = [dict(r, planner=BEST) for r in rs if r["planner"] == f]
        acted = any(m.get("executed") for r in best for m in r.get("manipulations") or [])
        mine = [r for r in rs if r["planner"] in (planner, against)] + best
        pooled += mine
        cells = [difference_cell(paired_differences(mine, planner, k, BEST)) for k in keys]
        vs = difference_cell(paired_differences(mine, planner, "psnr", against))
        done = _manipulations([r for r in rs if r["planner"] == planner])
        lines.append(f"| {obj} | {f}{'' if acted else ' (did none)'} | {cells[0]} | {cells[1]} | {vs} | {done} |")
    cells = [difference_cell(paired_differences(pooled, planner, k, BEST)) for k in keys]
    vs = difference_cell(paired_differences(pooled, planner, "psnr", against))
    n = sum(r["planner"] == BEST for r in pooled)
    lines.append(f"| all ({n} pairs) | | {cells[0]} | {cells[1]} | {vs} | |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("runs", nargs="+", metavar="RUN[:PLANNER,...]")
    ap.add_argument("--against", nargs="*", default=["uniform"], help="baselines of the paired tables")
    ap.add_argument(
        "--best-of", nargs="*", default=[], metavar="PLANNER", help="fixed planners of the per-object table"
    )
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
    if args.best_of:
        print("\n" + best_of_table(rows, args.best_of))


if __name__ == "__main__":
    main()
