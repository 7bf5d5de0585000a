"""Compiled per-pixel alpha compositing (forward and backward), numba, CPU.

One thread per 16x16 tile (``prange``); each tile first gathers its Gaussians into
contiguous local arrays (features padded to whole 8-lane vectors), then culls them again
per 4x4 block of pixels (``_block_lists``): a block keeps the Gaussians whose cutoff
ellipse (alpha >= 1/255) has a bounding box, widened by a pixel, that reaches one of its
pixel centres, copied contiguously in the tile's depth order. Per pixel, the Mahalanobis
term of its block's Gaussians is one vectorised pass (``_mahalanobis``), those within
their cutoff are compacted without branches (``_within_cutoff``), and only those are
composited. The culling is conservative and the per-pixel test exact, so the result is
the tile-wide walk's, to float rounding.

The backward pass writes each tile's gradient into its own rows of a per-intersection
buffer, reduced afterwards in a fixed order, so results are bit-identical run to run
whatever the thread count. The backward walk adds up each (pixel, Gaussian) gradient:
its sum for training (``composite_backward``), the sum of its outer products for the
Fisher diagonal (``composite_fisher``).

Numerics (gsplat): sigma = 0.5(a dx^2 + c dy^2) + b dx dy, alpha = min(0.999,
o exp(-sigma)), Gaussians with alpha < 1/255 are skipped, and a pixel stops before the
Gaussian that would take its transmittance below 1e-4. Pixel centres are (px + 0.5,
py + 0.5) in the features' precision.
"""

from __future__ import annotations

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
def _seven(n, like):
    """Seven empty [n] arrays of ``like``'s dtype: mean x, y; conic a, b, c; opacity; cutoff."""
    d = like.dtype
    return np.empty(n, d), np.empty(n, d), np.empty(n, d), np.empty(n, d), np.empty(n, d), np.empty(n, d), np.empty(n, d)


@numba.njit(cache=True, inline="always")
def _gather_tile(means2d, conics, opacities, feats, ids, start, n):
    """Copy a tile's n Gaussians (list entries start..start+n) into contiguous arrays:
    mean x, y; conic a, b, c; opacity; sigma cutoff; features [n,Kp] (K, zero-padded to a
    multiple of 8)."""
    K = feats.shape[1]
    Kp = (K + 7) // 8 * 8
    lx, ly, la, lb, lc, lo, ls = _seven(n, feats)
    lf = np.zeros((n, Kp), feats.dtype)
    for k in range(n):
        g = ids[start + k]
        ls[k] = _sigma_cutoff(opacities[g])
        lx[k] = means2d[g, 0]
        ly[k] = means2d[g, 1]
        la[k] = conics[g, 0]
        lb[k] = conics[g, 1]
        lc[k] = conics[g, 2]
        lo[k] = opacities[g]
        for ch in range(K):
            lf[k, ch] = feats[g, ch]
    return lx, ly, la, lb, lc, lo, ls, lf


BLOCK = 4  # pixels: a tile's Gaussians are culled again per BLOCK x BLOCK block of pixels


@numba.njit(cache=True, inline="always")
def _span(m, r, origin, size):
    """Tile-local pixel indices [lo, hi] whose centres origin + i + 0.5 lie within m +- r."""
    lo = max(0, int(np.ceil(m - r - origin - 0.5)))
    hi = min(size - 1, int(np.floor(m + r - origin - 0.5)))
    return lo, hi


@numba.njit(cache=True)
def _block_lists(lx, ly, la, lb, lc, lo, ls, x0, y0, tile, block):
    """Per block of a tile, its Gaussians (tile list order) whose cutoff ellipse
    sigma <= ls can reach one of its pixel centres: the ellipse's bounding box, widened by a
    pixel (a conic that is not positive definite reaches every block). CSR: block b holds
    entries boff[b]..boff[b+1] of the block-local copies (x, y, a, b, c, opacity, cutoff,
    tile index), each contiguous so that the per-pixel pass vectorises."""
    nbx = (tile + block - 1) // block
    n = lx.shape[0]
    b0 = np.empty((n, 4), np.int64)  # block columns b0[:, 0]..b0[:, 1], rows b0[:, 2]..b0[:, 3]
    b0[:, 0::2] = 1
    b0[:, 1::2] = 0  # empty ranges unless set below
    counts = np.zeros(nbx * nbx + 1, np.int64)
    for k in range(n):
        cut = np.float64(ls[k])
        if cut < 0.0:  # zero opacity: never composited
            continue
        a = np.float64(la[k])
        b = np.float64(lb[k])
        c = np.float64(lc[k])
        det = a * c - b * b
        if a > 0.0 and c > 0.0 and det > 0.0:
            rx = np.sqrt(2.0 * cut * c / det) + 1.0
            ry = np.sqrt(2.0 * cut * a / det) + 1.0
            i0, i1 = _span(np.float64(lx[k]), rx, x0, tile)
            j0, j1 = _span(np.float64(ly[k]), ry, y0, tile)
            if i0 > i1 or j0 > j1:
                continue
            b0[k, 0] = i0 // block
            b0[k, 1] = i1 // block
            b0[k, 2] = j0 // block
            b0[k, 3] = j1 // block
        else:
            b0[k, 0] = 0
            b0[k, 1] = nbx - 1
            b0[k, 2] = 0
            b0[k, 3] = nbx - 1
        for by in range(b0[k, 2], b0[k, 3] + 1):
            for bx in range(b0[k, 0], b0[k, 1] + 1):
                counts[by * nbx + bx + 1] += 1
    boff = np.cumsum(counts)
    total = boff[-1]
    fill = boff[:-1].copy()
    bx_, by_, ba, bb, bc, bo, bs = _seven(total, lx)
    bk = np.empty(total, np.int64)
    for k in range(n):
        for by in range(b0[k, 2], b0[k, 3] + 1):
            for bx in range(b0[k, 0], b0[k, 1] + 1):
                q = by * nbx + bx
                e = fill[q]
                fill[q] = e + 1
                bx_[e] = lx[k]
                by_[e] = ly[k]
                ba[e] = la[k]
                bb[e] = lb[k]
                bc[e] = lc[k]
                bo[e] = lo[k]
                bs[e] = ls[k]
                bk[e] = k
    return boff, bx_, by_, ba, bb, bc, bo, bs, bk


@numba.njit(cache=True, fastmath=True, inline="never")
def _mahalanobis(x, y, a, b, c, fx, fy, out):
    """out[j] = sigma of Gaussian j (mean x, y; conic a, b, c) at the pixel centre (fx, fy).
    A function of its own on contiguous slices: inlined into the tile loop, LLVM did not
    vectorise it (5x slower)."""
    for j in range(x.shape[0]):
        dx = x[j] - fx
        dy = y[j] - fy
        out[j] = 0.5 * (a[j] * dx * dx + c[j] * dy * dy) + b[j] * dx * dy


@numba.njit(cache=True, inline="always")
def _within_cutoff(sig, cutoff, hit):
    """Indices j with 0 <= sig[j] <= cutoff[j] into hit[:m], in order; returns m. Branch-free:
    about a tenth of a tile's pairs pass, in no predictable pattern."""
    m = 0
    for j in range(sig.shape[0]):
        s = sig[j]
        hit[m] = j
        m += (s >= 0.0) & (s <= cutoff[j])
    return m


@numba.njit(cache=True, inline="always")
def _pixel_hits(blocks, q, limit, fx, fy, sig, hit):
    """For the pixel at (fx, fy) in block q of ``blocks`` (``_block_lists``' output): the
    Mahalanobis terms of the block's Gaussians with tile index < ``limit`` into sig, the
    indices of those within their cutoff into hit[:m]; returns (e0, m), e0 the block's
    first entry (hit indices are relative to it)."""
    boff, bx_, by_, ba, bb, bc, bo, bs, bk = blocks
    e0 = boff[q]
    m_all = boff[q + 1] - e0
    while m_all > 0 and bk[e0 + m_all - 1] >= limit:  # the list is in tile order
        m_all -= 1
    _mahalanobis(bx_[e0:e0 + m_all], by_[e0:e0 + m_all], ba[e0:e0 + m_all], bb[e0:e0 + m_all], bc[e0:e0 + m_all], fx, fy, sig)
    return e0, _within_cutoff(sig[:m_all], bs[e0:e0 + m_all], hit)


@numba.njit(parallel=True, cache=True, fastmath=True)
def composite_forward(means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile):
    """Alpha-composite features front to back.

    Args:
        means2d [N,2], conics [N,3], opacities [N], feats [N,K] (float32 or float64).
        offsets [n_tiles+1], ids [n_isect] from ``binning.bin_gaussians``.

    Returns:
        out_feat [H,W,K] (sum of w_i f_i, no background), out_alpha [H,W] (1 - T_final),
        n_used [H,W] int32 (number of the tile's list entries up to and including the last
        contributor; 0 = none).
    """
    K = feats.shape[1]
    dtype = feats.dtype
    out_feat = np.zeros((height, width, K), dtype)
    out_alpha = np.zeros((height, width), dtype)
    n_used = np.zeros((height, width), np.int32)
    n_tiles = offsets.shape[0] - 1
    for t in prange(n_tiles):
        start = offsets[t]
        n = offsets[t + 1] - start
        if n == 0:
            continue
        ty = t // tiles_x
        tx = t - ty * tiles_x
        lx, ly, la, lb, lc, lo, ls, lf = _gather_tile(means2d, conics, opacities, feats, ids, start, n)
        blocks = _block_lists(lx, ly, la, lb, lc, lo, ls, tx * tile, ty * tile, tile, BLOCK)
        bo, bk = blocks[6], blocks[8]
        nbx = (tile + BLOCK - 1) // BLOCK
        Kp = lf.shape[1]
        acc = np.zeros(Kp, dtype)
        sig = np.empty(n, dtype)
        hit = np.empty(n + 1, np.int64)
        cxy = np.empty(2, dtype)  # the pixel centre, rounded to the features' precision
        for py in range(ty * tile, min((ty + 1) * tile, height)):
            cxy[1] = py + 0.5
            fy = cxy[1]
            for px in range(tx * tile, min((tx + 1) * tile, width)):
                cxy[0] = px + 0.5
                fx = cxy[0]
                q = ((py - ty * tile) // BLOCK) * nbx + (px - tx * tile) // BLOCK
                e0, m = _pixel_hits(blocks, q, n, fx, fy, sig, hit)
                T = 1.0
                last = 0
                for ch in range(Kp):
                    acc[ch] = 0.0
                for i in range(m):
                    j = hit[i]
                    sigma = sig[j]
                    alpha = min(ALPHA_MAX, bo[e0 + j] * np.exp(-sigma))
                    if alpha < ALPHA_MIN:
                        continue
                    next_T = T * (1.0 - alpha)
                    if next_T < T_MIN:
                        break
                    w = alpha * T
                    k = bk[e0 + j]
                    for ch in range(Kp):
                        acc[ch] += w * lf[k, ch]
                    T = next_T
                    last = k + 1
                for ch in range(K):
                    out_feat[py, px, ch] = acc[ch]
                out_alpha[py, px] = 1.0 - T
                n_used[py, px] = last
    return out_feat, out_alpha, n_used


@numba.njit(cache=True, inline="always")
def _add_row(buf, row, v):
    """Sink of the gradient: buf[row] += v."""
    for j in range(v.shape[0]):
        buf[row, j] += v[j]


@numba.njit(cache=True, inline="always")
def _add_outer(buf, row, v):
    """Sink of the Fisher diagonal: buf[row] += the upper triangle of v v^T (row-major)."""
    i = 0
    for a in range(v.shape[0]):
        va = v[a]
        for b in range(a, v.shape[0]):
            buf[row, i] += va * v[b]
            i += 1


@numba.njit(parallel=True, cache=True, fastmath=True)
def _backward_tiles(means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, out_alpha, n_used, g_feat, g_alpha, buf, outer):
    """Walk every pixel's contributors back to front; add each (pixel, Gaussian) pair's
    gradient v = d(pixel . g)/d(mean x, mean y, conic a, b, c, opacity, feats) [6+K] to
    row ``row`` of ``buf`` (the pair's entry in the intersection list): v itself
    (``_add_row``), or the upper triangle of v v^T when ``outer`` (``_add_outer``). A flag,
    not a function argument: numba keys a function-typed argument by the function's
    address, so every new process missed the cache, compiled again and could fail to save
    it ("underlying object has vanished")."""
    K = feats.shape[1]
    dtype = feats.dtype
    n_tiles = offsets.shape[0] - 1
    for t in prange(n_tiles):
        start = offsets[t]
        n = offsets[t + 1] - start
        if n == 0:
            continue
        ty = t // tiles_x
        tx = t - ty * tiles_x
        lx, ly, la, lb, lc, lo, ls, lf = _gather_tile(means2d, conics, opacities, feats, ids, start, n)
        blocks = _block_lists(lx, ly, la, lb, lc, lo, ls, tx * tile, ty * tile, tile, BLOCK)
        bk = blocks[8]
        nbx = (tile + BLOCK - 1) // BLOCK
        Kp = lf.shape[1]
        rec = np.zeros(Kp, dtype)
        gpix = np.zeros(Kp, dtype)
        sig = np.empty(n, dtype)
        hit = np.empty(n + 1, np.int64)
        v = np.zeros(6 + K, dtype)
        cxy = np.empty(2, dtype)  # the pixel centre, rounded to the features' precision
        for py in range(ty * tile, min((ty + 1) * tile, height)):
            cxy[1] = py + 0.5
            fy = cxy[1]
            for px in range(tx * tile, min((tx + 1) * tile, width)):
                last = n_used[py, px]
                if last == 0:
                    continue
                cxy[0] = px + 0.5
                fx = cxy[0]
                T_final = 1.0 - out_alpha[py, px]
                T = T_final
                ga_out = g_alpha[py, px]
                for ch in range(K):
                    rec[ch] = 0.0
                    gpix[ch] = g_feat[py, px, ch]
                q = ((py - ty * tile) // BLOCK) * nbx + (px - tx * tile) // BLOCK
                e0, m = _pixel_hits(blocks, q, last, fx, fy, sig, hit)  # up to the last contributor
                for i in range(m - 1, -1, -1):
                    j = hit[i]
                    k = bk[e0 + j]
                    sigma = sig[j]
                    G = np.exp(-sigma)
                    raw = lo[k] * G
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    T = T / (1.0 - alpha)
                    w = alpha * T
                    dx = lx[k] - fx
                    dy = ly[k] - fy
                    d_alpha = 0.0
                    # one pass: colour gradient, dC/dalpha (uses the Gaussians behind k) and
                    # the update of rec = sum over Gaussians behind of f_j alpha_j prod(1 - alpha)
                    for ch in range(Kp):
                        gc = gpix[ch]
                        f = lf[k, ch]
                        d_alpha += (f - rec[ch]) * gc
                        rec[ch] = alpha * f + (1.0 - alpha) * rec[ch]
                    for ch in range(K):
                        v[6 + ch] = w * gpix[ch]
                    d_alpha = d_alpha * T + ga_out * T_final / (1.0 - alpha)
                    if raw > ALPHA_MAX:  # clamped: alpha does not depend on the geometry
                        for j2 in range(6):
                            v[j2] = 0.0
                    else:
                        d_sigma = -raw * d_alpha
                        v[0] = d_sigma * (la[k] * dx + lb[k] * dy)
                        v[1] = d_sigma * (lc[k] * dy + lb[k] * dx)
                        v[2] = d_sigma * 0.5 * dx * dx
                        v[3] = d_sigma * dx * dy
                        v[4] = d_sigma * 0.5 * dy * dy
                        v[5] = G * d_alpha
                    if outer:
                        _add_outer(buf, start + k, v)
                    else:
                        _add_row(buf, start + k, v)


@numba.njit(cache=True)
def _reduce(ids, buf, n_gauss):
    out = np.zeros((n_gauss, buf.shape[1]), buf.dtype)
    for r in range(ids.shape[0]):
        g = ids[r]
        for j in range(buf.shape[1]):
            out[g, j] += buf[r, j]
    return out


def composite_backward(means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, out_alpha, n_used, g_feat, g_alpha):
    """Gradients of ``composite_forward`` outputs.

    Args: as ``composite_forward`` plus its outputs ``out_alpha, n_used`` and the incoming
    gradients ``g_feat`` [H,W,K], ``g_alpha`` [H,W].

    Returns:
        (g_means2d [N,2], g_conics [N,3], g_opacities [N], g_feats [N,K]).
    """
    K = feats.shape[1]
    buf = np.zeros((ids.shape[0], 6 + K), feats.dtype)
    _backward_tiles(means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, out_alpha, n_used, g_feat, g_alpha, buf, False)
    red = _reduce(ids, buf, means2d.shape[0])
    return red[:, 0:2], red[:, 2:5], red[:, 5], red[:, 6:]


def composite_fisher(means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, out_alpha, n_used, g_feat, g_alpha):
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
    buf = np.zeros((ids.shape[0], D * (D + 1) // 2), feats.dtype)
    _backward_tiles(means2d, conics, opacities, feats, offsets, ids, width, height, tiles_x, tile, out_alpha, n_used, g_feat, g_alpha, buf, True)
    upper = _reduce(ids, buf, means2d.shape[0])
    iu, ju = np.triu_indices(D)
    M = np.zeros((means2d.shape[0], D, D), feats.dtype)
    M[:, iu, ju] = upper
    M[:, ju, iu] = upper
    return M
