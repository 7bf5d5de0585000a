"""Registration after a knock-over: our point-to-plane ICP (scipy) against Open3D's, on
the clouds a real episode registers.

    python benchmarks/registration.py [--objects tall_box can PATH] [--seeds 0 1 2] [--profile smoke] [--json FILE]

For each object and seed, a ``uniform-knock`` episode runs and the inputs of its
registration (the new views' points, the model's points) are kept together with the
simulator's true motion. Each engine then registers them from the same 48 rotation
hypotheses (``topple_hypotheses``) and the same selection criterion (share of points
that match in geometry and colour), so only the ICP itself differs:

- ``ours``: ``perception.register`` (coarse fits on 800 points, the 4 best refined);
- ``open3d``: ``registration_icp`` point-to-plane, the same coarse/refine schedule with
  the correspondence distance in three fixed stages;
- ``open3d-colored``: ``registration_colored_icp`` for the refinement.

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
    import air_embodied.episode.loop as loop
    from air_embodied.episode import Episode, EpisodeConfig
    from air_embodied.geometry import inverse

    cases = []
    orig = loop.register
    for obj in objects:
        for seed in seeds:
            kept = {}

            def capture(*a, **k):
                kept["args"] = a
                return orig(*a, **k)

            loop.register = capture
            with tempfile.TemporaryDirectory() as d:
                ep = Episode(EpisodeConfig(object=obj, planner="uniform-knock", views=10, profile=profile, seed=seed), d, progress=False, log=lambda *a: None)
                try:
                    ep.run()
                finally:
                    loop.register = orig
                if "args" in kept:
                    T_true = ep.world.object_pose() @ inverse(ep.eval.T_world_object0)
                    cases.append({"object": os.path.basename(obj.rstrip("/")), "seed": seed, "args": kept["args"], "T_true": T_true, "center": ep.eval.center})
                ep.world.close()
    return cases


def _open3d_register(src, scol, tgt, tcol, colored: bool):
    """The same hypotheses, schedule and selection as ``register``, Open3D's ICP inside."""
    import open3d as o3d

    from air_embodied.geometry import make_pose
    from air_embodied.perception.registration import ICPConfig, _same_pose, _score, topple_hypotheses
    from scipy.spatial import cKDTree

    cfg = ICPConfig()
    reg = o3d.pipelines.registration

    def cloud(p, c):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.colors = o3d.utility.Vector3dVector(np.clip(c, 0, 1))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.normal_k))
        return pc

    tree = cKDTree(tgt)
    spacing = float(np.median(tree.query(tgt[:: max(1, len(tgt) // 2000)], k=2)[0][:, 1]))
    inlier = max(1.5 * spacing, 0.002)
    pick = np.random.default_rng(0).permutation(len(src))[: cfg.coarse_points]
    S, Ss, Tg = cloud(src, scol), cloud(src[pick], scol[pick]), cloud(tgt, tcol)
    cs, ct = src.mean(0), tgt.mean(0)
    p2p = reg.TransformationEstimationPointToPlane()
    coarse = []
    for h, R in enumerate(topple_hypotheses()):
        T = make_pose(R, ct - R @ cs)
        for dist in (cfg.max_dist_start, 0.01, cfg.max_dist_end * 2):
            T = reg.registration_icp(Ss, Tg, dist, T, p2p, reg.ICPConvergenceCriteria(max_iteration=cfg.coarse_iters // 3)).transformation
        coarse.append((-_score(src[pick], scol[pick], tcol, tree, T, inlier * 2, cfg.colour_tol)[0], h, T))
    coarse.sort(key=lambda x: (x[0], x[1]))
    distinct = []
    for c in coarse:
        if not any(_same_pose(c[2], d[2]) for d in distinct):
            distinct.append(c)
        if len(distinct) == cfg.refine:
            break
    best = []
    for _, h, T in distinct:
        for dist in (cfg.max_dist_start / 3, 0.006, cfg.max_dist_end):
            if colored:
                T = reg.registration_colored_icp(S, Tg, dist, T, reg.TransformationEstimationForColoredICP(), reg.ICPConvergenceCriteria(max_iteration=cfg.iters // 3)).transformation
            else:
                T = reg.registration_icp(S, Tg, dist, T, p2p, reg.ICPConvergenceCriteria(max_iteration=cfg.iters // 3)).transformation
        best.append((_score(src, scol, tcol, tree, T, inlier, cfg.colour_tol)[0], h, np.asarray(T)))
    best.sort(key=lambda x: (-x[0], x[1]))
    return best[0][2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=["tall_box", "can"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--profile", default="smoke")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    import torch

    from air_embodied.cli import _setup_env

    _setup_env()
    torch.set_num_threads(2)
    from air_embodied.geometry import inverse, pose_error
    from air_embodied.perception import register

    engines = {"ours": lambda *a: register(*a).T}
    try:
        import open3d  # noqa: F401

        engines["open3d"] = lambda *a: _open3d_register(*a, colored=False)
        engines["open3d-colored"] = lambda *a: _open3d_register(*a, colored=True)
    except ImportError:
        print("open3d is not installed: only our ICP runs")
    cases = _cases(args.objects, args.seeds, args.profile)
    rows = []
    for c in cases:
        for name, fn in engines.items():
            t0 = time.perf_counter()
            try:
                T = fn(*c["args"])
            except RuntimeError as e:  # Open3D's coloured ICP raises when it loses every correspondence
                print(f"{c['object']:>10s} seed {c['seed']} {name:>15s}: failed ({str(e).splitlines()[0][-80:]})")
                rows.append({"object": c["object"], "seed": c["seed"], "engine": name, "error_mm": float("inf"), "error_deg": 180.0, "time_s": time.perf_counter() - t0, "failed": True})
                continue
            dt = time.perf_counter() - t0
            e_t, e_r = pose_error(inverse(T), c["T_true"], at=c["center"])
            rows.append({"object": c["object"], "seed": c["seed"], "engine": name, "error_mm": e_t * 1000, "error_deg": float(np.degrees(e_r)), "time_s": dt, "n_src": len(c["args"][0]), "n_model": len(c["args"][2])})
            print(f"{c['object']:>10s} seed {c['seed']} {name:>15s}: {e_t * 1000:7.2f} mm {np.degrees(e_r):7.2f} deg {dt:6.2f} s ({len(c['args'][0])} new / {len(c['args'][2])} model points)")
    print("\nmedians over", len(cases), "registrations:")
    for name in engines:
        r = [x for x in rows if x["engine"] == name]
        print(f"  {name:>15s}: {statistics.median(x['error_mm'] for x in r):.2f} mm, {statistics.median(x['error_deg'] for x in r):.2f} deg, {statistics.median(x['time_s'] for x in r):.2f} s; worst {max(x['error_mm'] for x in r):.2f} mm / {max(x['error_deg'] for x in r):.2f} deg")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
