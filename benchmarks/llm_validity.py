"""How often a local language model's answers drive the agent, without falling back to the rules.

    python benchmarks/llm_validity.py --model smollm2 --objects tall_box cup block --seeds 0 1 2 --views 8 \\
        --json runs/llm_validity_smollm2.json

Runs ``air`` episodes (profile ``smoke`` unless ``--profile``) with ``--reasoner openai``
against ``--base-url``, or, without it, against a server this script starts itself
(``python -m air_embodied.agent.llm_server --model NAME --threads 1``; NAME is one of
``llm_server.MODELS`` or a GGUF file). Reports per run the decisions, the valid ones
(answered by the model, no fallback), the fallbacks by kind with their reasons and the
median seconds per decision; the JSON is ``{"model", "runs": [{"object", "seed",
"decisions", "valid", "fallbacks", "fallback_reasons", "s_per_decision"}]}``. Each run's
directory (``--out``) keeps the agent log with every request and reply.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

import numpy as np


def run_row(name: str, seed: int, metrics: dict) -> dict:
    """One run's row from its ``metrics.json`` (``AirPlanner.summary``)."""
    return {
        "object": name,
        "seed": seed,
        "decisions": metrics["reasoner_decisions"],
        "valid": metrics["reasoner_valid"],
        "fallbacks": metrics["reasoner_fallbacks"],
        "fallback_reasons": metrics["reasoner_fallback_reasons"],
        "s_per_decision": metrics["reasoner_s_median"],
    }


def summarise(runs: list[dict]) -> dict:
    """Totals over runs: decisions, the share valid, fallbacks by kind, the median of the
    runs' seconds per decision."""
    n = sum(r["decisions"] for r in runs)
    kinds: dict[str, int] = {}
    for r in runs:
        for k, v in r["fallbacks"].items():
            kinds[k] = kinds.get(k, 0) + v
    s = [r["s_per_decision"] for r in runs if r["s_per_decision"] is not None]
    return {
        "runs": len(runs),
        "decisions": n,
        "valid": sum(r["valid"] for r in runs),
        "valid_share": sum(r["valid"] for r in runs) / n if n else float("nan"),
        "fallbacks": kinds,
        "s_per_decision_median": float(np.median(s)) if s else None,
    }


def _s(v) -> str:
    return "-" if v is None else f"{v:.1f} s"


def main(argv=None) -> int:
    a = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a.add_argument("--model", required=True, help="a model name the server knows (smollm2, gemma3-270m) or a GGUF")
    a.add_argument("--objects", nargs="+", default=["tall_box", "cup", "block"], help="names or mesh paths (as bench)")
    a.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    a.add_argument("--views", type=int, default=8)
    a.add_argument("--profile", default="smoke")
    a.add_argument("--planner", default="air")
    a.add_argument("--base-url", default="", help="an endpoint already serving --model (else one is started)")
    a.add_argument("--out", default="runs/llm_validity")
    a.add_argument("--json", default=None, help="write the report here")
    args = a.parse_args(argv)
    from air_embodied.bench import resolve_objects
    from air_embodied.episode import EpisodeConfig, run_episode

    try:
        objects = resolve_objects(args.objects)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    alias = Path(args.model).stem if args.model.endswith(".gguf") else args.model
    report: dict = {"model": alias, "views": args.views, "profile": args.profile, "runs": []}
    with contextlib.ExitStack() as stack:
        url = args.base_url
        if not url:
            from air_embodied.agent.llm_server import local_server

            try:
                url = stack.enter_context(local_server(["--model", args.model, "--threads", "1"]))
            except RuntimeError as e:
                print(f"error: {e}; try: python -m air_embodied.agent.llm_server --model {args.model}", file=sys.stderr)
                return 2
        for name, obj in objects:
            for seed in args.seeds:
                out = Path(args.out) / alias / name / f"seed{seed}"
                m = run_episode(
                    EpisodeConfig(
                        object=obj,
                        planner=args.planner,
                        views=args.views,
                        seed=seed,
                        profile=args.profile,
                        reasoner="openai",
                        llm={"model": alias, "base_url": url},
                    ),
                    out,
                    progress=False,
                    log=lambda *x: None,
                )
                row = run_row(name, seed, m)
                report["runs"].append(row)
                print(
                    f"{name} seed {seed}: {row['valid']}/{row['decisions']} valid, "
                    f"fallbacks {row['fallbacks'] or '-'}, {_s(row['s_per_decision'])} per decision",
                    flush=True,
                )
                report["total"] = summarise(report["runs"])
                if args.json:  # after every run: nothing measured is lost on a crash
                    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                    Path(args.json).write_text(json.dumps(report, indent=1))
    t = report["total"]
    print(
        f"{alias}: {t['valid']}/{t['decisions']} decisions valid ({100 * t['valid_share']:.0f}%), fallbacks "
        f"{t['fallbacks'] or 'none'}, median {_s(t['s_per_decision_median'])} per decision"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
