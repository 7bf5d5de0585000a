"""Object estimates from the 4 initial views against ground truth.

    python benchmarks/perception.py [--objects tall_box can ... PATH] [--resolution 64 128] [--json FILE]

For each object (default: the procedural ones and every folder of ../shared/objects) the
episode's initial views are captured (a survey from above the workspace point, then 3
spread views), the object is estimated from them (``perception.estimate_object``), and the
estimate is compared with the ground-truth mesh: error of the axis-aligned box's centre
and size (max over x, y, z, mm), of the height, and the IoU of the estimated 2D mask with
the renderer's in two views the robot did not take.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+")
    ap.add_argument("--resolution", nargs="+", type=int, default=[64, 128])
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    from air_embodied.environment import setup_env

    setup_env()
    import torch

    torch.set_num_threads(1)
    from air_embodied.episode import Episode, EpisodeConfig
    from air_embodied.episode.config import PROFILES, Profile
    from air_embodied.geometry import look_at
    from air_embodied.world.objects import PROCEDURAL_OBJECTS

    shared = Path(__file__).resolve().parents[2] / "shared" / "objects"
    objects = args.objects or list(PROCEDURAL_OBJECTS) + (
        [str(p) for p in sorted(shared.iterdir()) if p.is_dir()] if shared.is_dir() else []
    )
    rows = []
    for res in args.resolution:
        PROFILES[f"bench{res}"] = Profile(f"bench{res}", res, 1, 1, 24, 1000, 100, 0.004, 2, 1, 32, 0.004, 0)
        print(f"\n{res} px: | object | centre err (mm) | size err (mm) | height err (mm) | mask IoU |")
        for obj in objects:
            with tempfile.TemporaryDirectory() as d:
                ep = Episode(
                    EpisodeConfig(object=obj, planner="uniform", views=6, profile=f"bench{res}"),
                    d,
                    progress=False,
                    log=lambda *a: None,
                )
                ep.initial_views()
                lo, hi = ep.world.object_mesh_world().bounds
                est = ep.estimate
                c = (lo + hi) / 2
                ious = []
                for eye in (c + [0.05, 0.3, 0.15], c + [-0.25, -0.1, 0.2]):
                    c2w = look_at(eye, c)
                    _, _, true = ep.world.render_from(c2w)
                    m = est.mask(ep.K, c2w, res, res)
                    ious.append(float((m & true).sum() / max((m | true).sum(), 1)))
                r = {
                    "object": Path(obj).name,
                    "resolution": res,
                    "center_mm": float(np.abs(est.center - c).max() * 1000),
                    "size_mm": float(np.abs(est.extent - (hi - lo)).max() * 1000),
                    "height_mm": float(abs(est.height - (hi - lo)[2]) * 1000),
                    "mask_iou": float(np.mean(ious)),
                }
                rows.append(r)
                print(
                    f"| {r['object']} | {r['center_mm']:.2f} | {r['size_mm']:.2f} | {r['height_mm']:.2f} | "
                    f"{r['mask_iou']:.3f} |",
                    flush=True,
                )
                ep.world.close()
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
