"""Tile binning: which Gaussians touch which 16x16 tile, front to back.

Not differentiable (integer bookkeeping). Deterministic: Gaussians are ordered by a
stable sort on depth (ties broken by index), then bucketed per tile with a counting sort.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


@dataclass
class TileBins:
    """Per-tile Gaussian lists for one camera.

    offsets: [n_tiles+1] int64; tile t owns ``gaussian_ids[offsets[t]:offsets[t+1]]``.
    gaussian_ids: [n_isect] int64 Gaussian indices, front to back within each tile.
    tiles_x, tiles_y: tile grid size; tile_size: tile edge in pixels.
    """

    offsets: np.ndarray
    gaussian_ids: np.ndarray
    tiles_x: int
    tiles_y: int
    tile_size: int


@numba.njit(cache=True)
def _bin(order, mx, my, radii, tiles_x, tiles_y, tile):
    n = order.shape[0]
    n_tiles = tiles_x * tiles_y
    x0 = np.zeros(n, np.int64)
    x1 = np.zeros(n, np.int64)
    y0 = np.zeros(n, np.int64)
    y1 = np.zeros(n, np.int64)
    counts = np.zeros(n_tiles + 1, np.int64)
    for g in range(n):
        rx = radii[g, 0]
        ry = radii[g, 1]
        if rx <= 0 or ry <= 0:
            continue
        a = int(np.floor((mx[g] - rx) / tile))
        b = int(np.ceil((mx[g] + rx) / tile))
        c = int(np.floor((my[g] - ry) / tile))
        d = int(np.ceil((my[g] + ry) / tile))
        x0[g] = min(max(a, 0), tiles_x)
        x1[g] = min(max(b, 0), tiles_x)
        y0[g] = min(max(c, 0), tiles_y)
        y1[g] = min(max(d, 0), tiles_y)
        for ty in range(y0[g], y1[g]):
            for tx in range(x0[g], x1[g]):
                counts[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    cursor = counts[:-1].copy()
    ids = np.empty(counts[n_tiles], np.int64)
    for k in range(n):
        g = order[k]
        if radii[g, 0] <= 0 or radii[g, 1] <= 0:
            continue
        for ty in range(y0[g], y1[g]):
            for tx in range(x0[g], x1[g]):
                t = ty * tiles_x + tx
                ids[cursor[t]] = g
                cursor[t] += 1
    return counts, ids


def bin_gaussians(means2d: np.ndarray, depths: np.ndarray, radii: np.ndarray, width: int, height: int, tile_size: int = 16) -> TileBins:
    """Bin Gaussians into tiles.

    Args:
        means2d: [N,2] pixel centres. depths: [N] camera z (sort key).
        radii: [N,2] int pixel half-extents (x, y); 0 = culled.
    """
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    order = np.argsort(depths, kind="stable").astype(np.int64)
    offsets, ids = _bin(
        order,
        np.ascontiguousarray(means2d[:, 0], dtype=np.float64),
        np.ascontiguousarray(means2d[:, 1], dtype=np.float64),
        np.ascontiguousarray(radii, dtype=np.int64),
        tiles_x,
        tiles_y,
        tile_size,
    )
    return TileBins(offsets=offsets, gaussian_ids=ids, tiles_x=tiles_x, tiles_y=tiles_y, tile_size=tile_size)
