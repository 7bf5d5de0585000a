"""Registration after a knock-over: our point-to-plane ICP (scipy) against Open3D's, on
the clouds a real episode registers.

    python benchmarks/registration.py [--objects tall_box can PATH] [--seeds 0 1 2] [--profile smoke] [--json FILE]

For each object and seed, a ``uniform-knock`` episode runs and the inputs of its
registration (the new views' points, the model's points) are kept together with the
simulator's true motion. Each engine then registers them from the same 112 rotation
hypotheses (``topple_hypotheses``) and the same selection criterion (share of points
that match in geometry and colour), so only the ICP itself differs:

- ``ours``: ``perception.register`` (coarse fits on 800 points, the 4 best refined);
- ``open3d``: ``registration_icp`` point-to-plane inside ``register`` (its ``icp``
  argument), the correspondence distance in three fixed stages over the same schedule;
- ``open3d-colored``: ``registration_colored_icp`` for the refinement on all points;
- ``ours AxR`` (``--grids``): ours from ``topple_hypotheses(A, R)`` instead of the default.

The episode's own arguments (the push direction as prior) are passed to every engine.

Prints error (mm at the object's centre, degrees) and time per registration; medians.
Open3D is optional (``pip install open3d``); without it only ours runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np


def _cases(objects, seeds, profile):
    import air_embodied.episode.manipulation as chain
    from air_embodied.episode import Episode, EpisodeConfig
    from air_embodied.geometry import inverse

    cases = []
    orig = chain.register
    for obj in objects:
        for seed in seeds:
            kept = {}

            def capture(*a, **k):
                kept["args"], kept["kwargs"] = a, k
                return orig(*a, **k)

            chain.register = capture
            with tempfile.TemporaryDirectory() as d:
                ep = Episode(
                    EpisodeConfig(object=obj, planner="uniform-knock", views=10, profile=profile, seed=seed),
                    d,
                    progress=False,
                    log=lambda *a: None,
                )
                try:
                    ep.run()
                finally:
                    chain.register = orig
                if "args" in kept:
                    T_true = ep.world.object_pose() @ inverse(ep.eval.T_world_object0)
                    cases.append(
                        {
                            "object": os.path.basename(obj.rstrip("/")),
                            "seed": seed,
                            "args": kept["args"],
                            "kwargs": kept["kwargs"],
                            "T_true": T_true,
                            "center": ep.eval.center,
                        }
                    )
                ep.world.close()
    return cases


def _open3d_icp(colored: bool):
    """An ICP engine for ``register`` on Open3D: point-to-plane (or, for the refinement on
    all points, coloured) ICP with the cut-off in three fixed stages over the schedule."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def cloud(p, c=None):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        if c is not None:
            pc.colors = o3d.utility.Vector3dVector(np.clip(c, 0, 1))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
        return pc

    def build(tgt, normals, tree, tgt_col=None, src_all=None, src_col=None):
        T_cloud = cloud(tgt, tgt_col)
        full = None if src_all is None else cloud(src_all, src_col)

        def fit(src, T0, iters, cut):
            stages = np.geomspace(cut[0], cut[1], 3)
            use_colour = colored and full is not None and len(src) == len(src_all)
            S = full if use_colour else cloud(src)
            T = T0
            for d in stages:
                est = (
                    reg.TransformationEstimationForColoredICP()
                    if use_colour
                    else reg.TransformationEstimationPointToPlane()
                )
                fn = reg.registration_colored_icp if use_colour else reg.registration_icp
                T = np.asarray(
                    fn(
                        S, T_cloud, float(d), T, est, reg.ICPConvergenceCriteria(max_iteration=max(1, iters // 3))
                    ).transformation
                )
            return T

        return fit

    return build


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=["tall_box", "can"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--profile", default="smoke")
    ap.add_argument(
        "--grids",
        nargs="*",
        default=[],
        metavar="AxR",
        help="also ours with topple_hypotheses(A azimuths, R rolls), e.g. 8x4 8x12",
    )
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    import torch

    from air_embodied.environment import setup_env

    setup_env()
    torch.set_num_threads(2)
    from air_embodied.geometry import inverse, pose_error
    from air_embodied.perception import register, topple_hypotheses

    engines = {"ours": lambda src, sc, tgt, tc, kw: register(src, sc, tgt, tc, **kw).T}
    for g in args.grids:
        na, nr = (int(x) for x in g.split("x"))
        H = topple_hypotheses(na, nr)
        engines[f"ours {g}"] = lambda src, sc, tgt, tc, kw, H=H: register(src, sc, tgt, tc, **kw, hypotheses=H).T
    try:
        import open3d  # noqa: F401

        for name, col in (("open3d", False), ("open3d-colored", True)):
            engines[name] = lambda src, sc, tgt, tc, kw, col=col: (
                register(src, sc, tgt, tc, **kw, icp=lambda t, n, tr: _open3d_icp(col)(t, n, tr, tc, src, sc)).T
            )
    except ImportError:
        print("open3d is not installed: only our ICP runs")
    cases = _cases(args.objects, args.seeds, args.profile)
    rows = []
    for c in cases:
        for name, fn in engines.items():
            t0 = time.perf_counter()
            try:
                T = fn(*c["args"][:4], c["kwargs"])
            except RuntimeError as e:  # Open3D's coloured ICP raises when it loses every correspondence
                print(f"{c['object']:>10s} seed {c['seed']} {name:>15s}: failed ({str(e).splitlines()[0][-80:]})")
                rows.append(
                    {
                        "object": c["object"],
                        "seed": c["seed"],
                        "engine": name,
                        "error_mm": float("inf"),
                        "error_deg": 180.0,
                        "time_s": time.perf_counter() - t0,
                        "failed": True,
                    }
                )
                continue
            dt = time.perf_counter() - t0
            e_t, e_r = pose_error(inverse(T), c["T_true"], at=c["center"])
            rows.append(
                {
                    "object": c["object"],
                    "seed": c["seed"],
                    "engine": name,
                    "error_mm": e_t * 1000,
                    "error_deg": float(np.degrees(e_r)),
                    "time_s": dt,
                    "n_src": len(c["args"][0]),
                    "n_model": len(c["args"][2]),
                }
            )
            print(
                f"{c['object']:>10s} seed {c['seed']} {name:>15s}: {e_t * 1000:7.2f} mm {np.degrees(e_r):7.2f} deg "
                f"{dt:6.2f} s ({len(c['args'][0])} new / {len(c['args'][2])} model points)"
            )
    print("\nmedians over", len(cases), "registrations:")
    for name in engines:
        r = [x for x in rows if x["engine"] == name]
        print(
            f"  {name:>15s}: {statistics.median(x['error_mm'] for x in r):.2f} mm, "
            f"{statistics.median(x['error_deg'] for x in r):.2f} deg, {statistics.median(x['time_s'] for x in r):.2f} "
            f"s; worst {max(x['error_mm'] for x in r):.2f} mm / {max(x['error_deg'] for x in r):.2f} deg"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
