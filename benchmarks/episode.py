"""Wall time of one episode, its top costs, and the compiled projection's share.

    python benchmarks/episode.py [--planner uniform] [--views 20] [--profile default] [--projection both] [--top 15]
    python benchmarks/episode.py --torch-threads 2 1 --rounds 2 --top 0
    python benchmarks/episode.py --ik auto dls --rounds 2 --top 0 [--planner air --profile smoke --views 12]

Runs the episode (tall_box, seed 0) in a fresh temporary directory and prints its wall
time; with ``--projection both`` the same episode runs again with the CPU backend's torch
projection (before/after, one run). Then once more under cProfile, for the functions with
the most internal time (``--top``; 0 skips it). Threads: numba's ``--threads`` (default
this process's cores) and torch's ``--torch-threads`` (default 1, as ``air-embodied``
runs); several values run alternately. ``--ik``: the arm's IK, closed form where the
chain allows it (``auto``, the default) or damped least squares only (``dls``, as before
the closed form); several alternate too.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import importlib.util
import io
import json
import os
import pstats
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def episode(planner: str, views: int, profile: str, top: int = 0) -> dict:
    from air_embodied.episode import EpisodeConfig, run_episode

    pr = cProfile.Profile() if top else None
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        if pr:
            pr.enable()
        m = run_episode(
            EpisodeConfig(object="tall_box", planner=planner, views=views, profile=profile),
            out,
            progress=False,
            log=lambda *a: None,
        )
        if pr:
            pr.disable()
        wall = time.perf_counter() - t0
    rec = {"wall_s": wall, "psnr": m["psnr"]}
    if pr:
        buf = io.StringIO()
        pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(top)
        rec["profile"] = buf.getvalue()
    return rec


@contextlib.contextmanager
def _ik_method(method: str):
    """Every world built inside uses IK ``method`` ("auto" or "dls")."""
    import dataclasses

    from air_embodied.world import sim
    from air_embodied.world.ik import IKConfig

    orig = sim.SiteIK

    def site_ik(model, site, joints, config=None):
        return orig(model, site, joints, dataclasses.replace(config or IKConfig(), method=method))

    sim.SiteIK = site_ik
    try:
        yield
    finally:
        sim.SiteIK = orig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planner", default="uniform")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--profile", default="default", choices=["smoke", "default"])
    ap.add_argument("--projection", choices=["compiled", "both"], default="compiled")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--threads", type=int, default=0, help="numba's threads (0: this process's cores)")
    ap.add_argument(
        "--torch-threads",
        type=int,
        nargs="+",
        default=[1],
        help="torch's intra-op threads; several: one episode with each, alternating (before/after, one run)",
    )
    ap.add_argument("--rounds", type=int, default=1, help="with several --torch-threads: this many alternating rounds")
    ap.add_argument(
        "--ik",
        nargs="+",
        choices=["auto", "dls"],
        default=["auto"],
        help="the arm's IK; several: one episode with each, alternating",
    )
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sys.path.insert(0, HERE)
    if importlib.util.find_spec("air_embodied") is None:  # a checkout without an install
        sys.path.insert(0, os.path.join(HERE, "..", "src"))
    os.environ.setdefault("MUJOCO_GL", "egl")
    from raster import _with_torch_projection

    from air_embodied import parallel

    recs = {}
    for r in range(args.rounds):
        for tt in args.torch_threads:
            for ik in args.ik:
                eff = parallel.set_threads(args.threads or parallel.cores(), tt)
                key = (
                    f"compiled, numba threads {eff['numba_threads']}, torch threads {eff['torch_threads']}"
                    + (f", IK {ik}" if len(args.ik) > 1 else "")
                    + (f", round {r + 1}" if args.rounds > 1 else "")
                )
                with _ik_method(ik):
                    recs[key] = dict(episode(args.planner, args.views, args.profile), **eff)
                    if args.projection == "both":
                        recs[key.replace("compiled", "torch")] = dict(
                            _with_torch_projection(episode)(args.planner, args.views, args.profile), **eff
                        )
    for k, r in recs.items():
        print(
            f"{args.planner} on tall_box, {args.views} views, {args.profile}, "
            f"{k.replace('compiled', 'compiled projection').replace('torch,', 'torch projection,')}: {r['wall_s']:.1f} "
            f"s, PSNR {r['psnr']:.2f} dB",
            flush=True,
        )
    if args.top:
        recs["profiled"] = episode(args.planner, args.views, args.profile, args.top)
        print(f"under cProfile: {recs['profiled']['wall_s']:.1f} s\n{recs['profiled']['profile']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({k: {kk: vv for kk, vv in r.items()} for k, r in recs.items()}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
