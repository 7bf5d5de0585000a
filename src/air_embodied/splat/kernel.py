"""Compiled alpha compositing (forward and backward), numba, CPU.

Per 16x16 tile, its pixels' state lives in small local arrays, and the tile's Gaussian
list is walked once, in depth order; each Gaussian visits only the pixels of its
footprint (``footprint_boxes``: the bounding box of its cutoff ellipse, alpha >= 1/255,
with a margin for float32's rounding, once per Gaussian and call; for a needle across
the axes, per row of it, the span the ellipse crosses), tests each exactly, branch-free
(``_footprint_hits``), and composites those within it. The forward pass walks front to
back and stops a pixel as the per-pixel walk does; for training it also records the
pairs it composited, each with its falloff (``Contributions``). The backward pass walks
back to front from the deepest last contributor of the tile's pixels over those
recorded pairs (no footprint tests, no exp: that was about half its time), recovers
each pixel's transmittance by division, and sums a Gaussian's gradient over the tile's
pixels before writing it once. Each pixel sees the same Gaussians in the same order as
a walk of the tile's whole list at that pixel would, so the result is that walk's, to
float rounding. Tiles go to threads in groups of about equal work (``_balanced_bins``):
an object covers a few tiles of the image.

The backward pass writes each tile's gradient into its own rows of a buffer with a row
per list entry that composited a pair (``_buffer_rows``), reduced afterwards in a fixed
order, so results are bit-identical run to run whatever the thread count. Per (pixel,
Gaussian) pair the backward's gradient is
v = d(pixel . g)/d(mean x, mean y, conic a, b, c, opacity, feats); training takes the sum
of v over pixels (``composite_backward``), the Fisher diagonal the sum of v v^T
(``composite_fisher``).

Numerics (gsplat): sigma = 0.5(a dx^2 + c dy^2) + b dx dy, alpha = min(0.999,
o exp(-sigma)) (the exp in float32 by ``_exp_neg``, within an ulp), Gaussians with
alpha < 1/255 are skipped, and a pixel stops before the Gaussian that would take its
transmittance below 1e-4. Pixel centres are (px + 0.5, py + 0.5) in the features'
precision.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numba import prange

ALPHA_MAX = 0.999  # as gsplat (the Inria code clamps at 0.99); both backends must agree
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4


@numba.njit(cache=True, inline="always")
def _sigma_cutoff(opacity):
    # alpha = o exp(-sigma) < 1/255  <=>  sigma > log(255 o); a small margin keeps the exact
    # alpha test below authoritative near the boundary.
    if opacity <= 0.0:
        return -1.0
    return np.log(opacity / ALPHA_MIN) + 1e-3


@numba.njit(cache=True, inline="always")
def _raised_cutoff(s_cut):
    """The cutoff whose ellipse bounds a footprint, in float64: a superset of the pixels that
    pass the float32 test sigma <= s_cut, whose rounding is relative to the quadratic form's
    terms (large for needles). Footprints are widened by FOOTPRINT_PAD px beyond it."""
    return np.float64(s_cut) * (1.0 + 1e-3) + 1e-3


FOOTPRINT_PAD = 0.01  # px, beyond the ellipse of _raised_cutoff

EXP_S_MAX = 8.0  # _exp_neg's range; a hit's sigma is at most log(255) + 1e-3 < 5.55


@numba.njit(cache=True, inline="always")
def _exp_neg(s):
    """exp(-s) to float32's precision for 0 <= s <= EXP_S_MAX (larger s is taken as
    EXP_S_MAX), as float64 arithmetic only, so that a loop of it vectorises: numba's exp
    is a libm call per element, the costliest step per (pixel, Gaussian) pair. exp(-s) =
    exp(-s/16)^16, the inner one by its Taylor polynomial of degree 8 (error < 1e-9 at
    s/16 <= 0.5). Rounded to float32 it is within 1 ulp of the correctly rounded value on
    [0, 5.6] (tested), which numpy's float32 exp is not (2 ulps); 2 ulps at s = 8."""
    t = min(np.float64(s), EXP_S_MAX) * 0.0625
    e = 1.0 + t * (
        -1.0
        + t
        * (
            0.5
            + t
            * (
                -1.0 / 6.0
                + t * (1.0 / 24.0 + t * (-1.0 / 120.0 + t * (1.0 / 720.0 + t * (-1.0 / 5040.0 + t * (1.0 / 40320.0)))))
            )
        )
    )
    e = e * e
    e = e * e
    e = e * e
    return e * e


@numba.njit(cache=True)
def footprint_boxes(means2d, conics, opacities, width, height):
    """Per Gaussian, once per call rather than once per tile it touches: its sigma cutoff
    cut [N] and its footprint box [N,4] (first x, last x, first y, last y; inclusive
    pixel indices within the image): the pixels whose centres the bounding box of its
    cutoff ellipse holds, for the cutoff raised by 0.1% (+ 1e-3) and widened by 0.01 px as
    ``_footprint_hits``' spans are, which keeps it a superset of the pixels the float32
    test lets through. Empty (first > last) for zero opacity or off the image; the whole
    image for a conic that is not positive definite. (It was widened by a whole pixel, a
    margin left from the 4x4 blocks: 1.37x the pixel tests at 128^2 / 20k and 1.67x on an
    episode's sphere.)"""
    n = means2d.shape[0]
    cut = np.empty(n, means2d.dtype)
    box = np.empty((n, 4), np.int64)
    for g in range(n):
        s = _sigma_cutoff(opacities[g])
        cut[g] = s
        a = np.float64(conics[g, 0])
        b = np.float64(conics[g, 1])
        c = np.float64(conics[g, 2])
        det = a * c - b * b
        box[g, 0] = 0
        box[g, 1] = width - 1
        box[g, 2] = 0
        box[g, 3] = height - 1
        if s < 0.0:
            box[g, 0] = 1
            box[g, 1] = 0
        elif a > 0.0 and c > 0.0 and det > 0.0:
            s_m = _raised_cutoff(s)
            rx = np.sqrt(2.0 * s_m * c / det) + FOOTPRINT_PAD
            ry = np.sqrt(2.0 * s_m * a / det) + FOOTPRINT_PAD
            mx = np.float64(means2d[g, 0])
            my = np.float64(means2d[g, 1])
            # clamped before the conversion to integers: a needle's radius can be huge
            box[g, 0] = max(int(np.ceil(max(mx - rx - 0.5, -1.0))), 0)
            box[g, 1] = min(int(np.floor(min(mx + rx - 0.5, width + 0.0))), width - 1)
            box[g, 2] = max(int(np.ceil(max(my - ry - 0.5, -1.0))), 0)
            box[g, 3] = min(int(np.floor(min(my + ry - 0.5, height + 0.0))), height - 1)
    return cut, box


CHUNK = 64  # the forward's list entries whose features a tile holds at once (6 KB at 24 float32 channels)


@numba.njit(cache=True, inline="always")
def _feature_rows(feats, n):
    """Zeros [n, Kp] in the features' dtype for ``_gather_features``, K zero-padded to a
    multiple of 8 so that the channel loops have no remainder."""
    return np.zeros((n, (feats.shape[1] + 7) // 8 * 8), feats.dtype)


@numba.njit(cache=True, inline="always")
def _gather_features(feats, ids, start, k0, k1, lf):
    """The features of a tile's list entries k0..k1-1 (entries start + k) into rows
    0..k1-k0-1 of lf (``_feature_rows``); its padding columns stay zero."""
    for q in range(k1 - k0):
        g = ids[start + k0 + q]
        for ch in range(feats.shape[1]):
            lf[q, ch] = feats[g, ch]


@numba.njit(cache=True, inline="always")
def _clip(box, g, x0, y0, tile):
    """Gaussian g's footprint box in the tile at pixel (x0, y0), tile-local and inclusive:
    (i0, i1, j0, j1); empty when i0 > i1 or j0 > j1."""
    return max(box[g, 0] - x0, 0), min(box[g, 1] - x0, tile - 1), max(box[g, 2] - y0, 0), min(box[g, 3] - y0, tile - 1)


@numba.njit(cache=True)
def _balanced_bins(cost, n_bins):
    """The tiles in n_bins groups of about equal total cost (greedy, costliest first), one
    group per thread, because an object covers a few tiles of the image, wherever it
    lies. Returns (tiles, off): group b is tiles[off[b]:off[b+1]]. Which
    thread renders a tile does not change its result."""
    n = cost.shape[0]
    order = np.argsort(-cost, kind="mergesort")
    load = np.zeros(n_bins, np.int64)
    of = np.empty(n, np.int64)
    for r in range(n):
        t = order[r]
        b = np.argmin(load)
        of[t] = b
        load[b] += cost[t] + 1
    off = np.zeros(n_bins + 1, np.int64)
    for t in range(n):
        off[of[t] + 1] += 1
    off = np.cumsum(off)
    fill = off[:-1].copy()
    tiles = np.empty(n, np.int64)
    for t in range(n):
        tiles[fill[of[t]]] = t
        fill[of[t]] += 1
    return tiles, off


@numba.njit(cache=True)
def _tile_work(n_used, offsets, tiles_x, tile):
    """Per tile, the list entries its pixels walk back, summed over its pixels: a proxy of
    the backward's work on it."""
    work = np.zeros(offsets.shape[0] - 1, np.int64)
    for py in range(n_used.shape[0]):
        for px in range(n_used.shape[1]):
            work[(py // tile) * tiles_x + px // tile] += n_used[py, px]
    return work


@numba.njit(cache=True, inline="always")
def _tile_at(t, offsets, tiles_x, tile):
    """Tile t's list (entries start..start+n) and its first pixel (x0, y0)."""
    start = offsets[t]
    ty = t // tiles_x
    return start, offsets[t + 1] - start, (t - ty * tiles_x) * tile, ty * tile


@numba.njit(cache=True, inline="always")
def _centres(x0, y0, tile, dtype):
    """Pixel centres of the tile at pixel (x0, y0): x [tile], y [tile], rounded to dtype."""
    cx = np.empty(tile, dtype)
    cy = np.empty(tile, dtype)
    for i in range(tile):
        cx[i] = x0 + i + 0.5
        cy[i] = y0 + i + 0.5
    return cx, cy


@numba.njit(cache=True, inline="always")
def _footprint_hits(mx, my, a, b, c, s_cut, i0, i1, j0, j1, cx, cy, x0, tile, lim, k, hit, sg, m):
    """The pixels p = j * tile + i of a Gaussian's clipped footprint box (i0..i1, j0..j1)
    with lim[p] > k and 0 <= sigma <= s_cut, in row-major order: p into hit and the
    Gaussian's falloff there, exp(-sigma), into sg, from entry m on; returns the new end.
    The falloffs are taken in a pass of their own over the hits, which vectorises in
    float32 (``_exp_neg``).

    For an ellipse that fills less than about half its box (b^2 > a c / 2: a needle
    across the axes; it fills pi/4 sqrt(1 - b^2 / (a c)) of it), only the span of each row
    where the ellipse of ``_raised_cutoff`` crosses it is tested (float64 roots of the
    quadratic in x, widened by FOOTPRINT_PAD), a superset of the pixels that pass the
    exact test in float32, as the box of ``footprint_boxes`` is. Other footprints test whole
    rows of the box: a span's root costs more than the few pixels it saves there
    (measured when written: git log).
    The test is exact and branch-free: about half of a box's pixels pass, in no pattern a
    branch predictor learns.

    Indices in the loops per pixel and per hit are cast to unsigned (np.uintp, here and in
    ``_forward_tile``): numba wraps a negative signed index around, a test and an add per
    access that LLVM does not prove away; without them the forward ran 1.10-1.17x faster
    (tools/perf/native.py). None of them is ever negative."""
    a64 = np.float64(a)
    b64 = np.float64(b)
    det = a64 * np.float64(c) - b64 * b64
    # positive definite, as footprint_boxes decides, and a needle
    spans = a64 > 0.0 and det > 0.0 and b64 * b64 > 0.5 * a64 * np.float64(c)
    m0 = m
    for j in range(j0, j1 + 1):
        dy = my - cy[j]
        lo = i0
        hi = i1
        if spans:
            dy64 = np.float64(dy)
            disc = 2.0 * a64 * _raised_cutoff(s_cut) - det * dy64 * dy64
            if disc < 0.0:
                continue
            r = np.sqrt(disc) / a64 + FOOTPRINT_PAD
            xm = np.float64(mx) + b64 * dy64 / a64 - x0 - 0.5  # the span's centre, tile-local index
            lo = max(lo, int(np.ceil(max(xm - r, -1.0))))
            hi = min(hi, int(np.floor(min(xm + r, tile + 0.0))))
        for i in range(lo, hi + 1):
            p = j * tile + i
            dx = mx - cx[np.uintp(i)]
            sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
            hit[np.uintp(m)] = p
            sg[np.uintp(m)] = sigma
            m += (sigma >= 0.0) & (sigma <= s_cut) & (lim[np.uintp(p)] > k)
    fall = sg[m0:m]  # indices from 0: without a possible negative index the loop vectorises
    if sg.itemsize == 4:
        for h in range(fall.shape[0]):
            fall[h] = _exp_neg(fall[h])
    else:  # float64 features: libm's exp, to float64's precision
        for h in range(fall.shape[0]):
            fall[h] = np.exp(-fall[h])
    return m


@numba.njit(cache=True, fastmath=True)
def _forward_tile(
    t,
    means2d,
    conics,
    opacities,
    feats,
    offsets,
    ids,
    width,
    height,
    tiles_x,
    tile,
    cut,
    box,
    out_feat,
    out_alpha,
    n_used,
    record,
    pos,
    ent_lo,
    ent_hi,
    rec_p,
    rec_g,
):
    """Tile t of ``composite_forward``, written into its pixels of the outputs; when
    ``record``, its contributions too, from position ``pos`` of rec_p, rec_g on
    (``Contributions``)."""
    K = feats.shape[1]
    dtype = feats.dtype
    start, n, x0, y0 = _tile_at(t, offsets, tiles_x, tile)
    if n == 0:  # the outputs are np.empty (``_forward``): zeros here, on this tile's thread
        for j in range(min(tile, height - y0)):
            for i in range(min(tile, width - x0)):
                for ch in range(K):
                    out_feat[y0 + j, x0 + i, ch] = 0.0
                out_alpha[y0 + j, x0 + i] = 0.0
                n_used[y0 + j, x0 + i] = 0
        return
    if record:  # entries the walk skips or does not reach record no pairs
        for k in range(n):
            ent_lo[start + k] = 0
            ent_hi[start + k] = 0
    # the features of list entries k - k % CHUNK .. of the walk, a chunk at a time: the rows
    # stay in L1 beside the pixels' arrays, and a tile whose pixels all stop early gathers
    # no more than it walked (forward 1.09-1.25x at 128^2 / 20k, measured when written: git log)
    lf = _feature_rows(feats, CHUNK)
    Kp = lf.shape[1]
    # the tile's pixels, p = j * tile + i; live[p] = 1 while pixel p takes Gaussians, 0
    # once it has stopped and for pixels off the image
    T = np.ones(tile * tile, dtype)
    acc = np.zeros((tile * tile, Kp), dtype)
    last = np.zeros(tile * tile, np.int32)
    live = np.zeros(tile * tile, np.int64)
    n_live = 0
    for j in range(min(tile, height - y0)):
        for i in range(min(tile, width - x0)):
            live[j * tile + i] = 1
            n_live += 1
    cx, cy = _centres(x0, y0, tile, dtype)
    hit = np.empty(tile * tile, np.int64)
    sg = np.empty(tile * tile, dtype)
    for k in range(n):
        kk = k % CHUNK
        if kk == 0:
            _gather_features(feats, ids, start, k, min(k + CHUNK, n), lf)
        g = ids[start + k]
        i0, i1, j0, j1 = _clip(box, g, x0, y0, tile)
        if i0 > i1 or j0 > j1:
            continue
        o = opacities[g]
        m = _footprint_hits(
            means2d[g, 0],
            means2d[g, 1],
            conics[g, 0],
            conics[g, 1],
            conics[g, 2],
            cut[g],
            i0,
            i1,
            j0,
            j1,
            cx,
            cy,
            x0,
            tile,
            live,
            0,
            hit,
            sg,
            0,
        )
        if record:
            ent_lo[start + k] = pos
        for h in range(m):
            p = np.uintp(hit[np.uintp(h)])
            alpha = min(ALPHA_MAX, o * sg[np.uintp(h)])
            if alpha < ALPHA_MIN:
                continue
            next_T = T[p] * (1.0 - alpha)
            if next_T < T_MIN:
                live[p] = 0
                n_live -= 1
                continue
            w = dtype.type(alpha * T[p])  # in the features' precision: the channel loop vectorises
            for ch in range(Kp):
                acc[p, ch] += w * lf[kk, ch]
            T[p] = next_T
            last[p] = k + 1
            if record:
                rec_p[np.uintp(pos)] = p
                rec_g[np.uintp(pos)] = sg[np.uintp(h)]
                pos += 1
        if record:
            ent_hi[start + k] = pos
        if n_live == 0:  # every pixel of the tile has stopped
            break
    for j in range(min(tile, height - y0)):
        for i in range(min(tile, width - x0)):
            p = j * tile + i
            for ch in range(K):
                out_feat[y0 + j, x0 + i, ch] = acc[p, ch]
            out_alpha[y0 + j, x0 + i] = 1.0 - T[p]
            n_used[y0 + j, x0 + i] = last[p]


@numba.njit(cache=True)
def _box_areas(offsets, ids, box, tiles_x, tile):
    """Per tile, the sum of its list entries' footprint boxes clipped to it, in pixels: a
    bound on its contributions. Serial: a few clips per list entry, less than waking a
    second thread costs."""
    n_tiles = offsets.shape[0] - 1
    area = np.zeros(n_tiles, np.int64)
    for t in range(n_tiles):
        start, n, x0, y0 = _tile_at(t, offsets, tiles_x, tile)
        s = 0
        for k in range(n):
            i0, i1, j0, j1 = _clip(box, ids[start + k], x0, y0, tile)
            s += max(i1 - i0 + 1, 0) * max(j1 - j0 + 1, 0)
        area[t] = s
    return area


@numba.njit(parallel=True, cache=True, fastmath=True)
def _forward_tiles(
    means2d,
    conics,
    opacities,
    feats,
    offsets,
    ids,
    width,
    height,
    tiles_x,
    tile,
    cut,
    box,
    out_feat,
    out_alpha,
    n_used,
    record,
    base,
    ent_lo,
    ent_hi,
    rec_p,
    rec_g,
    tiles,
    bin_off,
):
    """``_forward``'s tiles, group b (``_balanced_bins``) on a thread of its own; tile t's
    contributions from position base[t] on."""
    for b in prange(bin_off.shape[0] - 1):
        for r in range(bin_off[b], bin_off[b + 1]):
            t = tiles[r]
            _forward_tile(
                t,
                means2d,
                conics,
                opacities,
                feats,
                offsets,
                ids,
                width,
                height,
                tiles_x,
                tile,
                cut,
                box,
                out_feat,
                out_alpha,
                n_used,
                record,
                base[t],
                ent_lo,
                ent_hi,
                rec_p,
                rec_g,
            )


@numba.njit(cache=True)
def _forward(means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, n_bins, record, cut, box):
    """``composite_forward`` with the Gaussians' ``footprint_boxes`` (cut, box) and the
    tiles in n_bins groups, one per thread; with ``record``, also the contributions
    (ent_lo, ent_hi, rec_p, rec_g), else empty arrays. Tile t's contributions start at
    the sum of the earlier tiles' box areas (``_box_areas``); a tile fills only the front
    of its stretch, and np.empty's pages that nothing writes take no memory. Not itself
    parallel: there numba makes each np.zeros and array expression a parallel region,
    and with passive waiting each wakes the other thread (eight wake-ups with
    ``_box_areas``' loop, ~0.2 ms a call on an episode's model, measured when written: git log); only the
    tiles' loop (``_forward_tiles``) is. The outputs and the entries' ranges are
    np.empty, and each tile writes all of its own on its thread (zeroed here on one
    thread, the 6 MB of features at 256^2 / 23 channels made the forward on two threads
    2-4% slower than before, measured when written: git log)."""
    K = feats.shape[1]
    dtype = feats.dtype
    out_feat = np.empty((height, width, K), dtype)
    out_alpha = np.empty((height, width), dtype)
    n_used = np.empty((height, width), np.int32)
    n_tiles = offsets.shape[0] - 1
    base = np.zeros(n_tiles + 1, np.int64)
    if record:
        base[1:] = np.cumsum(_box_areas(offsets, ids, box, tiles_x, tile))
    ent_lo = np.empty(ids.shape[0] if record else 0, np.int64)
    ent_hi = np.empty(ids.shape[0] if record else 0, np.int64)
    rec_p = np.empty(base[n_tiles], np.uint16)
    rec_g = np.empty(base[n_tiles], dtype)
    tiles, bin_off = _balanced_bins(offsets[1:] - offsets[:-1], n_bins)
    _forward_tiles(
        means2d,
        conics,
        opacities,
        feats,
        offsets,
        ids,
        width,
        height,
        tiles_x,
        tile,
        cut,
        box,
        out_feat,
        out_alpha,
        n_used,
        record,
        base,
        ent_lo,
        ent_hi,
        rec_p,
        rec_g,
        tiles,
        bin_off,
    )
    return out_feat, out_alpha, n_used, ent_lo, ent_hi, rec_p, rec_g


class Contributions(NamedTuple):
    """The (pixel, Gaussian) pairs that ``composite_forward`` composited, for its backward:
    list entry e (of ``ids``) contributed at rec_p[ent_lo[e]:ent_hi[e]] (pixels j * tile +
    i of its tile, in the order the forward took them) with falloffs exp(-sigma)
    rec_g[ent_lo[e]:ent_hi[e]] (the features' dtype). Recorded, the backward neither
    tests footprints nor evaluates exp again (about half its time, measured when written: git log)."""

    ent_lo: np.ndarray  # [n_isect] int64
    ent_hi: np.ndarray  # [n_isect] int64
    rec_p: np.ndarray  # [n_contrib + unused] uint16
    rec_g: np.ndarray  # [n_contrib + unused]


MAX_TILE = 256  # a contribution's pixel within its tile is a uint16


def composite_forward(
    means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, record=False, footprints=None
):
    """Alpha-composite features front to back.

    Args:
        means2d [N,2], conics [N,3], opacities [N], feats [N,K] (float32 or float64).
        offsets [n_tiles+1], ids [n_isect] from ``binning.bin_gaussians``.
        record: also return the contributions, which ``composite_backward`` and
            ``composite_fisher`` take instead of finding them again.
        footprints: ``footprint_boxes(means2d, conics, opacities, width, height)`` of these
            very arrays when the caller has it (the binning cut its lists to the boxes,
            ``TileBins.footprints``), or None to compute it here (~0.25 ms at 20k).

    Returns:
        out_feat [H,W,K] (sum of w_i f_i, no background), out_alpha [H,W] (1 - T_final),
        n_used [H,W] int32 (number of the tile's list entries up to and including the last
        contributor; 0 = none), and with ``record`` a ``Contributions``.
    """
    if tile > MAX_TILE:
        raise ValueError(
            f"tile_size={tile}: the CPU kernels take tiles of at most {MAX_TILE} px a side; use a smaller tile_size"
        )
    if footprints is None:
        cut, box = footprint_boxes(means2d, conics, opacities, width, height)
    else:
        cut, box = footprints
        n = means2d.shape[0]
        if cut.shape != (n,) or box.shape != (n, 4) or box.dtype != np.int64 or cut.dtype != means2d.dtype:
            raise ValueError(
                f"footprints: expected footprint_boxes' (cut [{n}] {means2d.dtype}, box [{n},4] int64) for these {n} "
                f"Gaussians, got cut {cut.shape} {cut.dtype}, box {box.shape} {box.dtype}"
            )
    out_f, out_a, n_used, lo, hi, rp, rg = _forward(
        means2d,
        conics,
        opacities,
        feats,
        offsets,
        ids,
        width,
        height,
        tiles_x,
        tile,
        numba.get_num_threads(),
        record,
        cut,
        box,
    )
    if record:
        return out_f, out_a, n_used, Contributions(lo, hi, rp, rg)
    return out_f, out_a, n_used


DEPTH_ALPHA_MIN = 1e-6  # below it a pixel's expected depth is 0 (no hit)


@numba.njit(cache=True)
def finish(out_feat, out_alpha, background, depth_channel):
    """In place, what ``rasterization`` makes of the composited channels: the first
    len(background) channels (colours) over ``background`` [D], out += (1 - alpha) bg; the
    channel ``depth_channel`` (-1: none) from sum w z to the expected depth,
    sum w z / alpha where alpha > DEPTH_ALPHA_MIN, else 0. out_feat [H,W,K], out_alpha [H,W]."""
    H, W = out_alpha.shape
    D = background.shape[0]
    for i in range(H):
        for j in range(W):
            a = out_alpha[i, j]
            for ch in range(D):
                out_feat[i, j, ch] += (1.0 - a) * background[ch]
            if depth_channel >= 0:
                out_feat[i, j, depth_channel] = out_feat[i, j, depth_channel] / a if a > DEPTH_ALPHA_MIN else 0.0


@numba.njit(cache=True)
def finish_backward(out_alpha, g_feat, g_alpha, depth, background, depth_channel):
    """The gradients with respect to ``finish``'s outputs (g_feat [H,W,K], g_alpha [H,W];
    depth [H,W] its expected depth, [0,0] without one) as gradients with respect to its
    inputs, the raw composited channels and alpha; returns (g_feat, g_alpha), new arrays."""
    H, W = out_alpha.shape
    D = background.shape[0]
    gf = g_feat.copy()
    ga = g_alpha.copy()
    for i in range(H):
        for j in range(W):
            a = out_alpha[i, j]
            s = ga[i, j]
            for ch in range(D):
                s -= g_feat[i, j, ch] * background[ch]
            if depth_channel >= 0:
                if a > DEPTH_ALPHA_MIN:
                    g = g_feat[i, j, depth_channel]
                    gf[i, j, depth_channel] = g / a
                    s -= g * depth[i, j] / a
                else:
                    gf[i, j, depth_channel] = 0.0
            ga[i, j] = s
    return gf, ga


@numba.njit(cache=True, inline="always")
def _add_outer(buf, row, v):
    """Sink of the Fisher diagonal: buf[row] += the upper triangle of v v^T (row-major)."""
    i = 0
    for a in range(v.shape[0]):
        va = v[a]
        for b in range(a, v.shape[0]):
            buf[row, i] += va * v[b]
            i += 1


@numba.njit(cache=True, fastmath=True)
def _backward_tile(
    t,
    means2d,
    conics,
    opacities,
    feats,
    offsets,
    ids,
    width,
    height,
    tiles_x,
    tile,
    out_alpha,
    n_used,
    g_feat,
    g_alpha,
    buf,
    rows,
    outer,
    ent_lo,
    ent_hi,
    rec_p,
    rec_g,
):
    """Tile t of ``_backward_tiles``: its rows of buf."""
    K = feats.shape[1]
    dtype = feats.dtype
    start, n, x0, y0 = _tile_at(t, offsets, tiles_x, tile)
    if n == 0:
        return
    # the tile's pixels, p = j * tile + i: transmittance (recovered back to front), the
    # features behind dotted with the pixel's incoming gradient (rec), the incoming gradients
    T = np.ones(tile * tile, dtype)
    T_final = np.ones(tile * tile, dtype)
    ga = np.zeros(tile * tile, dtype)
    last = np.zeros(tile * tile, np.int64)
    kmax = 0
    for j in range(min(tile, height - y0)):
        for i in range(min(tile, width - x0)):
            p = j * tile + i
            last[p] = n_used[y0 + j, x0 + i]
            T_final[p] = 1.0 - out_alpha[y0 + j, x0 + i]
            T[p] = T_final[p]
            ga[p] = g_alpha[y0 + j, x0 + i]
            kmax = max(kmax, last[p])
    if kmax == 0:
        return
    lf = _feature_rows(feats, kmax)
    _gather_features(feats, ids, start, 0, kmax, lf)
    Kp = lf.shape[1]
    rec = np.zeros(tile * tile, dtype)
    gpix = np.zeros((tile * tile, Kp), dtype)
    for j in range(min(tile, height - y0)):
        for i in range(min(tile, width - x0)):
            if last[j * tile + i] > 0:
                for ch in range(K):
                    gpix[j * tile + i, ch] = g_feat[y0 + j, x0 + i, ch]
    cx, cy = _centres(x0, y0, tile, dtype)
    px_c = np.empty(tile * tile, dtype)  # each pixel's centre, without dividing p by tile
    py_c = np.empty(tile * tile, dtype)
    for j in range(tile):
        for i in range(tile):
            px_c[j * tile + i] = cx[i]
            py_c[j * tile + i] = cy[j]
    # the pairs' arithmetic in the features' precision, as gsplat's backward: with float64
    # constants numba took alpha, 1 / (1 - alpha) and the gradients to float64 (the
    # backward 1.09-1.12x faster at 4 channels, 0.96-1.08x at 23, measured when written: git log)
    zero = np.zeros(1, dtype)[0]
    one = dtype.type(1.0)
    half = dtype.type(0.5)
    amax = dtype.type(ALPHA_MAX)
    v = np.zeros(6 + K, dtype)  # outer: one pair's gradient
    vf = np.zeros(Kp, dtype)  # the features' part of the sum of v over the tile's pixels
    for k in range(kmax - 1, -1, -1):
        h0 = ent_lo[start + k]
        h1 = ent_hi[start + k]
        if h1 == h0:
            continue
        g = ids[start + k]
        row = rows[start + k]
        mx = means2d[g, 0]
        my = means2d[g, 1]
        a = conics[g, 0]
        b = conics[g, 1]
        c = conics[g, 2]
        o = opacities[g]
        # the geometric part of the sum of v, in registers
        s0 = zero
        s1 = s0
        s2 = s0
        s3 = s0
        s4 = s0
        s5 = s0
        vf[:] = 0.0
        for h in range(h0, h1):  # the pairs the forward composited, in its order
            p = rec_p[h]
            G = rec_g[h]
            raw = o * G
            alpha = min(amax, raw)
            inv = one / (one - alpha)
            Tp = T[p] * inv
            T[p] = Tp
            w = alpha * Tp
            # dC/dalpha = T (f_k - r) . g with r = sum over the Gaussians behind k of f_j
            # alpha_j prod(1 - alpha) [K], which follows r <- r + alpha (f_k - r): since g is
            # the pixel's own, rec[p] carries r . g, a scalar, and the channel loop only dots
            # f_k with g and sums the features' gradient over the tile, in the features'
            # precision so that it vectorises (no K-wide r to load and store per pair:
            # the backward 1.10-1.13x at 128^2 / 20k, measured when written: git log)
            fg = zero
            w_c = dtype.type(w)
            for ch in range(Kp):
                gc = gpix[p, ch]
                fg += lf[k, ch] * gc
                vf[ch] += w_c * gc
            fr = fg - rec[p]
            rec[p] += alpha * fr
            d_alpha = fr * Tp + ga[p] * T_final[p] * inv
            dx = mx - px_c[p]
            dy = my - py_c[p]
            if raw > amax:  # clamped: alpha does not depend on the geometry
                d_sigma = zero
                d_op = zero
            else:
                d_sigma = -raw * d_alpha
                d_op = G * d_alpha
            v0 = d_sigma * (a * dx + b * dy)
            v1 = d_sigma * (c * dy + b * dx)
            v2 = d_sigma * half * dx * dx
            v3 = d_sigma * dx * dy
            v4 = d_sigma * half * dy * dy
            v5 = d_op
            if outer:
                v[0] = v0
                v[1] = v1
                v[2] = v2
                v[3] = v3
                v[4] = v4
                v[5] = v5
                for ch in range(K):
                    v[6 + ch] = w * gpix[p, ch]
                _add_outer(buf, row, v)
            else:
                s0 += v0
                s1 += v1
                s2 += v2
                s3 += v3
                s4 += v4
                s5 += v5
        if not outer:
            buf[row, 0] += s0
            buf[row, 1] += s1
            buf[row, 2] += s2
            buf[row, 3] += s3
            buf[row, 4] += s4
            buf[row, 5] += s5
            for ch in range(K):
                buf[row, 6 + ch] += vf[ch]


@numba.njit(parallel=True, cache=True, fastmath=True)
def _backward_tiles(
    means2d,
    conics,
    opacities,
    feats,
    offsets,
    ids,
    width,
    height,
    tiles_x,
    tile,
    out_alpha,
    n_used,
    g_feat,
    g_alpha,
    buf,
    rows,
    outer,
    n_bins,
    ent_lo,
    ent_hi,
    rec_p,
    rec_g,
):
    """Walk each tile's Gaussians back to front from its pixels' last contributor; for each
    (pixel, Gaussian) pair, the gradient v = d(pixel . g)/d(mean x, mean y, conic a, b, c,
    opacity, feats) [6+K]. Row ``rows[start + k]`` of ``buf`` (``_buffer_rows``, for the
    pair's entry in the intersection list) gets the sum of v over the tile's pixels, or
    when ``outer`` the sum of the upper triangles of v v^T (``_add_outer``). A flag, not
    a function argument: numba keys a function-typed argument by the function's address,
    so every new process missed the cache, compiled again and could fail to save it
    ("underlying object has vanished")."""
    tiles, bin_off = _balanced_bins(_tile_work(n_used, offsets, tiles_x, tile), n_bins)
    for b in prange(bin_off.shape[0] - 1):
        for r in range(bin_off[b], bin_off[b + 1]):
            _backward_tile(
                tiles[r],
                means2d,
                conics,
                opacities,
                feats,
                offsets,
                ids,
                width,
                height,
                tiles_x,
                tile,
                out_alpha,
                n_used,
                g_feat,
                g_alpha,
                buf,
                rows,
                outer,
                ent_lo,
                ent_hi,
                rec_p,
                rec_g,
            )


@numba.njit(cache=True)
def _buffer_rows(ids, ent_lo, ent_hi):
    """Per list entry, its row of the backward's buffer (rows [n_isect], -1 for an entry
    that composited no pair), and per row its Gaussian (gid [n_rows]), in list order.
    Only entries with pairs get a row: at 128^2 / 20k 30% of them (66% on an episode's
    sphere), so the buffer (7 MB there, 104 MB for the Fisher diagonal's outer products),
    its zeroing and page faults and the serial reduction shrink alike (the backward
    1.05x on one thread and 1.06-1.08x on two there, measured when written: git log). The reduction's
    order over a Gaussian's rows is the list's, as before: the same bits."""
    rows = np.full(ids.shape[0], -1, np.int64)
    gid = np.empty(ids.shape[0], np.int64)
    n = 0
    for e in range(ids.shape[0]):
        if ent_hi[e] > ent_lo[e]:
            rows[e] = n
            gid[n] = ids[e]
            n += 1
    return rows, gid[:n]


@numba.njit(cache=True)
def _reduce(ids, buf, n_gauss):
    out = np.zeros((n_gauss, buf.shape[1]), buf.dtype)
    for r in range(ids.shape[0]):
        g = ids[r]
        for j in range(buf.shape[1]):
            out[g, j] += buf[r, j]
    return out


def _per_gaussian(
    means2d,
    conics,
    opacities,
    feats,
    offsets,
    ids,
    width,
    height,
    tiles_x,
    tile,
    out_alpha,
    n_used,
    g_feat,
    g_alpha,
    contribs,
    n_cols,
    outer,
):
    """``_backward_tiles``' sums ([n_cols] a row: v, or with ``outer`` the upper triangle of
    v v^T) reduced per Gaussian: [N, n_cols]. ``contribs`` None: the forward's pairs are
    recorded again first."""
    if contribs is None:
        contribs = composite_forward(
            means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, record=True
        )[3]
    rows, gid = _buffer_rows(ids, contribs.ent_lo, contribs.ent_hi)
    buf = np.zeros((gid.shape[0], n_cols), feats.dtype)
    _backward_tiles(
        means2d,
        conics,
        opacities,
        feats,
        offsets,
        ids,
        width,
        height,
        tiles_x,
        tile,
        out_alpha,
        n_used,
        g_feat,
        g_alpha,
        buf,
        rows,
        outer,
        numba.get_num_threads(),
        *contribs,
    )
    return _reduce(gid, buf, means2d.shape[0])


def composite_backward(
    means2d,
    conics,
    opacities,
    feats,
    offsets,
    ids,
    width,
    height,
    tiles_x,
    tile,
    out_alpha,
    n_used,
    g_feat,
    g_alpha,
    contribs=None,
):
    """Gradients of ``composite_forward`` outputs.

    Args: as ``composite_forward`` plus its outputs ``out_alpha, n_used`` and the incoming
    gradients ``g_feat`` [H,W,K], ``g_alpha`` [H,W]; ``contribs``, the forward's
    ``Contributions`` (``record=True``), or None to record them here (a forward pass more).

    Returns:
        (g_means2d [N,2], g_conics [N,3], g_opacities [N], g_feats [N,K]).
    """
    red = _per_gaussian(
        means2d,
        conics,
        opacities,
        feats,
        offsets,
        ids,
        width,
        height,
        tiles_x,
        tile,
        out_alpha,
        n_used,
        g_feat,
        g_alpha,
        contribs,
        6 + feats.shape[1],
        False,
    )
    return red[:, 0:2], red[:, 2:5], red[:, 5], red[:, 6:]


def composite_fisher(
    means2d,
    conics,
    opacities,
    feats,
    offsets,
    ids,
    width,
    height,
    tiles_x,
    tile,
    out_alpha,
    n_used,
    g_feat,
    g_alpha,
    contribs=None,
):
    """Per Gaussian, the sum over pixels of the outer products of the per-pixel gradients.

    Where ``composite_backward`` returns sum_p v_p for each Gaussian, with v_p [6+K] the
    gradient of pixel p's contraction with the incoming gradients (``g_feat`` [H,W,K],
    ``g_alpha`` [H,W]) w.r.t. the Gaussian's (mean x, mean y, conic a, b, c, opacity,
    feats), this returns sum_p v_p v_p^T: with J the Jacobian of those inputs w.r.t. any
    per-Gaussian parameter theta, diag(J^T M J) is sum_p (d pixel_p / d theta)^2, the
    squared per-pixel gradients that FisherRF accumulates (``fisher.py``).

    Returns:
        M [N, 6+K, 6+K], symmetric, in the dtype of ``feats``.
    """
    D = 6 + feats.shape[1]
    upper = _per_gaussian(
        means2d,
        conics,
        opacities,
        feats,
        offsets,
        ids,
        width,
        height,
        tiles_x,
        tile,
        out_alpha,
        n_used,
        g_feat,
        g_alpha,
        contribs,
        D * (D + 1) // 2,
        True,
    )
    iu, ju = np.triu_indices(D)
    M = np.zeros((means2d.shape[0], D, D), feats.dtype)
    M[:, iu, ju] = upper
    M[:, ju, iu] = upper
    return M
