"""Candidate viewpoints around an object: spheres of look-at poses, reachable subsets."""

from __future__ import annotations

import numpy as np

from ..geometry import farthest_point_order, sphere_poses  # noqa: F401  (re-exported)


def spread_views(world, n: int, radii=(0.3, 0.4), seed: int = 0) -> np.ndarray:
    """``n`` reachable camera poses spread around the object, ordered by azimuth so that
    consecutive moves are short. Raises RuntimeError if fewer than ``n`` are reachable."""
    c = world.object_pose()[:3, 3] + [0.0, 0.0, float(world.obj.extents[2]) / 2]
    cands = np.concatenate([sphere_poses(c, r, max(4 * n, 24), seed=seed + i) for i, r in enumerate(radii)])
    ok = world.reachable(cands)
    cands = cands[ok]
    if len(cands) < n:
        raise RuntimeError(
            f"only {len(cands)} reachable viewpoints around the object, {n} requested; move the object closer to the "
            "robot or ask for fewer views"
        )
    idx = farthest_point_order(cands[:, :3, 3], n)
    sel = cands[idx]
    az = np.arctan2(sel[:, 1, 3] - c[1], sel[:, 0, 3] - c[0])
    return sel[np.argsort(az)]
