"""Tile binning: which Gaussians touch which 16x16 tile, front to back.

Not differentiable (integer bookkeeping). A Gaussian goes to the tiles its screen-space
radii reach, cut, when the caller gives them, to those its footprint box holds pixels
of (``kernel.footprint_boxes``: the pixels where its alpha can reach 1/255). The radii
are 3.33 sigma whatever the opacity; the boxes drop the (tile, Gaussian) entries that no
pixel of the tile could take (19% of them at 128^2 / 20k, 18% on an episode's sphere),
and with them the kernels' time on them (measured when written: git log). Deterministic: Gaussians are
ordered by a stable sort on depth (ties broken by index; ``stable_argsort``, a radix
sort: numpy's stable argsort took 3.6x its time at 5k Gaussians, measured when written: git log), then
bucketed per tile with a counting sort.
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
    footprints: (cut [N], box [N,4]) of ``kernel.footprint_boxes`` that the lists were cut
        to, for the compositing kernel to reuse; None when binned by the radii alone.
    """

    offsets: np.ndarray
    gaussian_ids: np.ndarray
    tiles_x: int
    tiles_y: int
    tile_size: int
    footprints: tuple[np.ndarray, np.ndarray] | None = None


@numba.njit(cache=True)
def stable_argsort(keys):
    """The permutation ``np.argsort(keys, kind="stable")`` gives for float64 keys [N]:
    ascending, equal keys (0.0 and -0.0 included) in index order, NaNs last. An LSD radix
    sort over the keys' bits, 8 at a time, mapped so that unsigned order is float order;
    a byte that all keys share (the exponent's, mostly) is skipped."""
    n = keys.shape[0]
    bits = (keys + 0.0).view(np.uint64)  # + 0.0: -0.0 becomes 0.0
    u = np.empty(n, np.uint64)
    top = np.uint64(1) << np.uint64(63)
    for i in range(n):
        b = bits[i]
        if keys[i] != keys[i]:  # NaN: after everything, in index order
            u[i] = ~np.uint64(0)
        else:
            u[i] = ~b if b & top else b | top
    counts = np.zeros((8, 257), np.int64)  # per byte, histograms from one pass
    for i in range(n):
        b = u[i]
        for byte in range(8):
            counts[byte, ((b >> np.uint64(8 * byte)) & np.uint64(255)) + 1] += 1
    order = np.arange(n)
    u2 = np.empty(n, np.uint64)
    order2 = np.empty(n, np.int64)
    for byte in range(8):
        c = counts[byte]
        if c.max() == n:  # every key has this byte
            continue
        for d in range(256):
            c[d + 1] += c[d]
        sh = np.uint64(8 * byte)
        for i in range(n):  # the keys travel with the indices: no gathers
            b = u[i]
            d = (b >> sh) & np.uint64(255)
            u2[c[d]] = b
            order2[c[d]] = order[i]
            c[d] += 1
        u, u2 = u2, u
        order, order2 = order2, order
    return order


@numba.njit(cache=True)
def _bin(order, mx, my, radii, boxes, tiles_x, tiles_y, tile):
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
        if boxes.shape[0]:  # inclusive pixel ranges; the tiles holding them
            if boxes[g, 0] > boxes[g, 1] or boxes[g, 2] > boxes[g, 3]:
                x1[g] = x0[g]  # no pixel: no tile (the second pass reads these ranges)
                continue
            x0[g] = max(x0[g], boxes[g, 0] // tile)
            x1[g] = min(x1[g], boxes[g, 1] // tile + 1)
            y0[g] = max(y0[g], boxes[g, 2] // tile)
            y1[g] = min(y1[g], boxes[g, 3] // tile + 1)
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


def bin_gaussians(
    means2d: np.ndarray,
    depths: np.ndarray,
    radii: np.ndarray,
    width: int,
    height: int,
    tile_size: int = 16,
    footprints: tuple[np.ndarray, np.ndarray] | None = None,
) -> TileBins:
    """Bin Gaussians into tiles.

    Args:
        means2d: [N,2] pixel centres. depths: [N] camera z (sort key).
        radii: [N,2] int pixel half-extents (x, y); 0 = culled.
        footprints: (cut [N], box [N,4] int64 inclusive pixel ranges x0, x1, y0, y1) of
            ``kernel.footprint_boxes`` for the arrays the kernel will composite, or None.
            With them, a Gaussian goes only to the tiles both its radii and its box reach.
    """
    boxes = np.zeros((0, 4), np.int64) if footprints is None else np.ascontiguousarray(footprints[1], dtype=np.int64)
    if footprints is not None and boxes.shape != (len(depths), 4):
        raise ValueError(
            f"footprints: the boxes must be [N,4] for the N = {len(depths)} Gaussians binned, got {boxes.shape}"
        )
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    order = stable_argsort(np.ascontiguousarray(depths, dtype=np.float64))
    offsets, ids = _bin(
        order,
        np.ascontiguousarray(means2d[:, 0], dtype=np.float64),
        np.ascontiguousarray(means2d[:, 1], dtype=np.float64),
        np.ascontiguousarray(radii, dtype=np.int64),
        boxes,
        tiles_x,
        tiles_y,
        tile_size,
    )
    return TileBins(
        offsets=offsets, gaussian_ids=ids, tiles_x=tiles_x, tiles_y=tiles_y, tile_size=tile_size, footprints=footprints
    )
