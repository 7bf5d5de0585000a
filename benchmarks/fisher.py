"""FisherRF's settings: how sensitive its picks are to each, and what Hutchinson's
estimator costs in accuracy against the exact diagonal.

    python benchmarks/fisher.py [--objects tall_box PATH ...] [--seed 0] [--views 20] [--probes 2 16] [--json FILE]

Runs a default-profile ``fisherrf`` episode per object. At every pick, on the same model
and candidates, it also scores the candidates under each variant below and records that
variant's pick; the episode itself follows the default. Variants:

- ``default``: FisherRF's settings (absolute lambda 1e-6, no rotations, all SH
  coefficients, the exact diagonal, the chain rule applied to the square);
- ``lambda-relative``: lambda = 0.1 x mean(H_train) (our earlier default);
- ``with-rotations``: the quaternions counted too;
- ``sh-dc-only``: only the DC colour coefficients of the SH;
- ``fisherrf-activation``: scale and opacity entries as FisherRF's code leaves them
  (the activated square times the activation's derivative once);
- ``hutchinson-N``: Hutchinson's estimate with N probes instead of the exact diagonal.

Prints, per variant, how often its pick equals the default's, the mean Spearman rank
correlation of its candidate scores with the default's, its regret (how much less its
pick scores under the default's acquisition than the default's pick, relative) and, for Hutchinson, the median
relative error of the diagonal's entries (entries above 1e-3 of the view's largest) and of
the candidates' scores; and the median time per view of the exact diagonal against
Hutchinson's.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a))
    rb = np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def _probe_planner(probes: list[int], records: list[dict]):
    import torch

    from air_embodied.episode.planners import register_planner
    from air_embodied.planners.information import FisherRFPlanner, expected_information_gain
    from air_embodied.splat.fisher import fisher_diagonal
    from air_embodied.splat.gaussians import PARAM_NAMES

    @register_planner
    class FisherProbe(FisherRFPlanner):
        name = "fisherrf-probe"

        def select(self, ctx, k=1):
            g = ctx.trainer.gaussians
            views = [v.c2w.numpy() for v in ctx.trainer.views]
            avail = [int(i) for i in np.flatnonzero(ctx.available)]
            cams = views + [ctx.candidates[i] for i in avail]
            s = torch.exp(g.scales.detach())
            o = torch.sigmoid(g.opacities.detach())
            deriv = {"scales": s, "opacities": o * (1 - o)}
            exact, hutch, t_exact, t_hutch = [], {n: [] for n in probes}, [], {n: [] for n in probes}
            gen = torch.Generator().manual_seed(ctx.step)
            for c2w in cams:
                vm = np.linalg.inv(c2w)
                t0 = time.perf_counter()
                exact.append(fisher_diagonal(g, vm, ctx.K, ctx.width, ctx.height, params=PARAM_NAMES, method="exact"))
                t_exact.append(time.perf_counter() - t0)
                for n in probes:
                    t0 = time.perf_counter()
                    hutch[n].append(
                        fisher_diagonal(
                            g,
                            vm,
                            ctx.K,
                            ctx.width,
                            ctx.height,
                            params=self.params,
                            method="hutchinson",
                            n_samples=n,
                            generator=gen,
                        )
                    )
                    t_hutch[n].append(time.perf_counter() - t0)
            nv = len(views)

            def flat(H, params, act="exact"):
                return torch.cat(
                    [(H[p] / deriv[p] if act == "fisherrf" and p in deriv else H[p]).reshape(-1) for p in params]
                )

            def scores(diags, lam_rel=None, lam=1e-6):
                tr = torch.stack(diags[:nv]).sum(0)
                return expected_information_gain(tr, diags[nv:], lam_rel * float(tr.mean()) if lam_rel else lam)

            default_params = list(self.params)
            variants = {
                "default": scores([flat(H, default_params) for H in exact]),
                "lambda-relative": scores([flat(H, default_params) for H in exact], lam_rel=0.1),
                "with-rotations": scores([flat(H, default_params + ["quats"]) for H in exact]),
                "sh-dc-only": scores([flat(H, [p for p in default_params if p != "shN"]) for H in exact]),
                "fisherrf-activation": scores([flat(H, default_params, "fisherrf") for H in exact]),
            }
            rec = {"step": ctx.step, "n_candidates": len(avail), "t_exact": statistics.median(t_exact)}
            for n in probes:
                variants[f"hutchinson-{n}"] = scores([flat(H, default_params) for H in hutch[n]])
                errs = []
                for He, Hh in zip(exact, hutch[n]):
                    e, h = flat(He, default_params), flat(Hh, default_params)
                    big = e > 1e-3 * float(e.max())
                    errs.append(float(((h[big] - e[big]).abs() / e[big]).median()))
                d = variants["default"]
                rec[f"entry_err_{n}"] = statistics.median(errs)
                rec[f"score_err_{n}"] = float(np.median(np.abs(variants[f"hutchinson-{n}"] - d) / np.abs(d)))
                rec[f"t_hutch_{n}"] = statistics.median(t_hutch[n])
            d = variants["default"]
            rec["picks"] = {name: avail[int(np.argmax(v))] for name, v in variants.items()}
            rec["spearman"] = {name: _spearman(v, d) for name, v in variants.items()}
            # what the variant's pick is worth under the default's scores, against the default's best
            rec["regret"] = {name: float((d.max() - d[int(np.argmax(v))]) / d.max()) for name, v in variants.items()}
            records.append(rec)
            print(
                f"  step {ctx.step}: "
                + ", ".join(
                    f"{n}={'=' if rec['picks'][n] == rec['picks']['default'] else 'x'}"
                    for n in variants
                    if n != "default"
                ),
                flush=True,
            )
            return super().select(ctx, k)

    return FisherProbe


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=["tall_box"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--profile", default="default", choices=["smoke", "default"])
    ap.add_argument("--probes", type=int, nargs="+", default=[2, 16, 64])
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if importlib.util.find_spec("air_embodied") is None:  # a checkout without an install
        sys.path.insert(0, os.path.join(HERE, "..", "src"))
    os.environ.setdefault("MUJOCO_GL", "egl")
    from air_embodied.episode import EpisodeConfig, run_episode

    records: list[dict] = []
    _probe_planner(args.probes, records)
    for obj in args.objects:
        print(f"{obj}, seed {args.seed}:", flush=True)
        start = len(records)
        with tempfile.TemporaryDirectory() as out:
            run_episode(
                EpisodeConfig(
                    object=obj, planner="fisherrf-probe", views=args.views, profile=args.profile, seed=args.seed
                ),
                out,
                progress=False,
                log=lambda *a: None,
            )
        for r in records[start:]:
            r["object"] = obj
    names = list(records[0]["picks"])
    print(f"\n{len(records)} picks ({', '.join(args.objects)}, seed {args.seed}, {args.profile} profile)")
    print(f"{'variant':22s} {'same pick':>10s} {'Spearman':>9s} {'regret (median, max)':>22s}")
    for n in names[1:]:
        same = sum(r["picks"][n] == r["picks"]["default"] for r in records)
        rho = statistics.mean(r["spearman"][n] for r in records)
        reg = [r["regret"][n] for r in records]
        print(f"{n:22s} {same:>4d}/{len(records):<5d} {rho:9.3f} {statistics.median(reg):>12.3f}, {max(reg):.3f}")
    for n in args.probes:
        print(
            f"hutchinson-{n}: median relative error of an entry "
            f"{statistics.median(r[f'entry_err_{n}'] for r in records):.3f}, of a candidate's score "
            f"{statistics.median(r[f'score_err_{n}'] for r in records):.3f}; "
            f"time per view {statistics.median(r[f't_hutch_{n}'] for r in records) * 1e3:.1f} ms against "
            f"{statistics.median(r['t_exact'] for r in records) * 1e3:.1f} ms exact (all six parameters)"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "records": records}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
