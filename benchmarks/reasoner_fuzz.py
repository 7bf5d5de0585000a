"""Fuzz the reasoner's validation and planning path with hostile model replies.

    python benchmarks/reasoner_fuzz.py --n 2000 --json runs/fuzz.json

Reports crashes, executed code, motions outside their bounds and fallbacks (targets 0, 0, 0).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> int:
    a = argparse.ArgumentParser()
    a.add_argument("--n", type=int, default=1000)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--json", default=None)
    args = a.parse_args()
    from test_llm import _situation, _toolbox  # the crafted tall_box situation and a toolbox over a uniform map

    from air_embodied.agent.fuzz import run_fuzz

    out = run_fuzz(args.n, args.seed, _situation(), _toolbox())
    print(json.dumps({k: v for k, v in out.items() if k != "by_category"}, indent=1))
    for c, v in out["by_category"].items():
        print(f"  {c:13s} {v['n']:5d} replies, {v['fallbacks']:5d} fell back")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0 if out["crashes"] == out["executed"] == out["unvalidated_motions"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
