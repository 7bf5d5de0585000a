"""Candidate viewpoints around an object: spheres of look-at poses, reachable subsets."""

from __future__ import annotations

import numpy as np

from .camera import fibonacci_sphere, look_at


def sphere_poses(center, radius: float, n: int, min_elev_deg: float = 10.0, max_elev_deg: float = 75.0, seed: int | None = None) -> np.ndarray:
    """[n,4,4] OpenCV camera poses on a sphere band, all looking at ``center``."""
    pts = fibonacci_sphere(n, radius, center, min_elev_deg, max_elev_deg, seed=seed)
    return np.stack([look_at(p, center) for p in pts])


def farthest_point_order(positions: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices of ``k`` positions [N,3] chosen greedily to be far from each other."""
    k = min(k, len(positions))
    chosen = [start]
    d = np.linalg.norm(positions - positions[start], axis=1)
    while len(chosen) < k:
        i = int(d.argmax())
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(positions - positions[i], axis=1))
    return np.asarray(chosen)


def spread_views(world, n: int, radii=(0.3, 0.4), seed: int = 0) -> np.ndarray:
    """``n`` reachable camera poses spread around the object, ordered by azimuth so that
    consecutive moves are short. Raises RuntimeError if fewer than ``n`` are reachable."""
    c = world.object_pose()[:3, 3] + [0.0, 0.0, float(world.obj.extents[2]) / 2]
    cands = np.concatenate([sphere_poses(c, r, max(4 * n, 24), seed=seed + i) for i, r in enumerate(radii)])
    ok = world.reachable(cands)
    cands = cands[ok]
    if len(cands) < n:
        raise RuntimeError(f"only {len(cands)} reachable viewpoints around the object, {n} requested; move the object closer to the robot or ask for fewer views")
    idx = farthest_point_order(cands[:, :3, 3], n)
    sel = cands[idx]
    az = np.arctan2(sel[:, 1, 3] - c[1], sel[:, 0, 3] - c[0])
    return sel[np.argsort(az)]
