"""The paper's suitability experiment (Table III): how often a planner's view plan repeats
another run's, and its ACR, for ``llm-only`` and ``air``.

    python benchmarks/repetition.py --objects tall_box block cup --seeds 0 1 2 3 4 --out runs/repetition
    python benchmarks/repetition.py ... --reasoner openai --model smollm2 --base-url http://127.0.0.1:8080/v1

Repeat (our definition): run A repeats run B (another object or seed) when at least 80% of
A's chosen view directions (unit vectors from the estimated centre to the camera, object
frame, the views the planner chose after the initial ones) lie within 15 degrees of some
view direction of B. The repetition rate is the share of runs that repeat at least one
other run. A planner that ignores what it sees plans the same views everywhere and scores
near 1; one that follows the object's uncertainty scores lower.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ANGLE_DEG, SHARE = 15.0, 0.8


def directions(run: Path) -> np.ndarray:
    """[N,3] unit directions of the views the planner chose (object frame)."""
    est = [json.loads(x) for x in (run / "estimates.jsonl").read_text().splitlines()]
    c = np.asarray(est[0]["object"]["center"])
    frames = json.loads((run / "capture" / "transforms.json").read_text())["frames"]
    p = np.array([np.asarray(f["transform_matrix"])[:3, 3] for f in frames if f.get("extra", {}).get("kind") == "view"])
    if len(p) == 0:
        return np.zeros((0, 3))
    d = p - c
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def repeats(a: np.ndarray, b: np.ndarray) -> bool:
    if len(a) == 0 or len(b) == 0:
        return False
    near = (a @ b.T).max(1) >= np.cos(np.radians(ANGLE_DEG))
    return bool(near.mean() >= SHARE)


def repetition_rate(plans: list[np.ndarray]) -> float:
    hits = [any(repeats(p, q) for j, q in enumerate(plans) if j != i) for i, p in enumerate(plans)]
    return float(np.mean(hits)) if hits else float("nan")


def main() -> int:
    a = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a.add_argument("--objects", nargs="+", default=["tall_box", "block", "cup"])
    a.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    a.add_argument("--planners", nargs="+", default=["llm-only", "air"])
    a.add_argument("--views", type=int, default=10)
    a.add_argument("--profile", default="smoke")
    a.add_argument("--reasoner", default="rule")
    a.add_argument("--model", default="")
    a.add_argument("--base-url", default="")
    a.add_argument("--out", default="runs/repetition")
    args = a.parse_args()
    from air_embodied.episode import EpisodeConfig, run_episode

    llm = {k: v for k, v in {"model": args.model, "base_url": args.base_url}.items() if v}
    report = {
        "definition": f">= {SHARE:.0%} of a run's view directions within {ANGLE_DEG} deg of another run's",
        "reasoner": args.reasoner,
        "model": args.model,
        "planners": {},
    }
    for pl in args.planners:
        plans, acr, runs = [], [], []
        for obj in args.objects:
            for s in args.seeds:
                out = Path(args.out) / args.reasoner / pl / obj / f"seed{s}"
                m = run_episode(
                    EpisodeConfig(
                        object=obj,
                        planner=pl,
                        views=args.views,
                        seed=s,
                        profile=args.profile,
                        manipulations=0,
                        reasoner=args.reasoner,
                        llm=llm,
                    ),
                    out,
                    progress=False,
                    log=lambda *x: None,
                )
                plans.append(directions(out))
                acr.append(m["acr"])
                runs.append(
                    {
                        "object": obj,
                        "seed": s,
                        "acr": m["acr"],
                        "psnr": m["psnr"],
                        **{k: m.get(k) for k in ("reasoner_decisions", "reasoner_valid", "reasoner_s_median")},
                    }
                )
        report["planners"][pl] = {
            "runs": len(plans),
            "repetition_rate": repetition_rate(plans),
            "acr_mean": float(np.mean(acr)),
            "decisions": sum(r["reasoner_decisions"] or 0 for r in runs),
            "valid": sum(r["reasoner_valid"] or 0 for r in runs),
            "per_run": runs,
        }
        rep = report["planners"][pl]
        print(
            f"{pl:10s} {len(plans)} runs: repetition rate {rep['repetition_rate']:.2f}, ACR {np.mean(acr):.2f}%, "
            f"{rep['valid']}/{rep['decisions']} decisions answered by the reasoner itself",
            flush=True,
        )
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / f"repetition_{args.reasoner}.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
