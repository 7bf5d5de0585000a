"""Compiled SSIM (numba, CPU): the mean SSIM of two images and its gradient to the first,
in one call.

The same quantity as ``losses._SSIM`` (3DGS's SSIM: a Gaussian window applied as two
zero-padded 1D passes, C1 = 0.01^2, C2 = 0.03^2, mean over pixels and channels), without
torch's per-op overhead: at 128^2 the torch version is ~30 small ops and four grouped
convolutions, a third of a training iteration (BENCHMARKS.md). With the moments
mu_x = B x, e_xx = B x^2, e_xy = B xy (B the blur, symmetric, so its own adjoint) and
s = A1 A2 / (D1 D2) per pixel, dS/dx = B(G_mu) + 2x B(G_xx) + y B(G_xy), G_* being the
derivatives of s / n with respect to each moment.

Row sums are added in a fixed order, so value and gradient do not depend on the thread
count.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import prange

C1, C2 = 0.01**2, 0.03**2


@numba.njit(parallel=True, cache=True, fastmath=True)
def _blur(src, g):
    """Zero-padded separable blur of every plane of ``src`` [M,H,W] by the odd-length
    window ``g`` [k] (rows, then columns); returns [M,H,W]."""
    M, H, W = src.shape
    k = g.shape[0]
    r = k // 2
    out = np.empty_like(src)
    for m in prange(M):
        pad = np.zeros(W + 2 * r, src.dtype)
        acc = np.empty(W, src.dtype)
        tmp = np.empty((H, W), src.dtype)
        for i in range(H):
            pad[r:r + W] = src[m, i]
            acc[:] = 0.0
            for t in range(k):
                gt = g[t]
                for j in range(W):
                    acc[j] += gt * pad[j + t]
            tmp[i] = acc
        for i in range(H):
            acc[:] = 0.0
            for t in range(max(0, r - i), min(k, H + r - i)):
                gt = g[t]
                for j in range(W):
                    acc[j] += gt * tmp[i + t - r, j]
            out[m, i] = acc
    return out


@numba.njit(cache=True, inline="always")
def _factors(mx, my, exx, eyy, exy):
    """A1, A2, D1, D2 of one pixel from its five blurred moments, in float64."""
    mx, my, exx, eyy, exy = np.float64(mx), np.float64(my), np.float64(exx), np.float64(eyy), np.float64(exy)
    return 2 * mx * my + C1, 2 * (exy - mx * my) + C2, mx * mx + my * my + C1, (exx - mx * mx) + (eyy - my * my) + C2


@numba.njit(parallel=True, cache=True, fastmath=True)
def ssim_value_grad(x, y, g, want_grad):
    """Mean SSIM of x against y, both [B,H,W,C] in [0,1], window ``g`` [k] (normalised
    1D Gaussian, odd k); returns (value as float64, dS/dx [B,H,W,C] or an empty array when
    ``want_grad`` is False). The blurs in the inputs' dtype (``g`` in the same dtype), the
    per-pixel SSIM terms and the mean in float64. Loops run over whole rows of planes
    (element-wise indexing of the [B,H,W,C] inputs was 10x slower)."""
    B, H, W, C = x.shape
    P = B * C  # planes, p = b C + c
    dt = x.dtype
    maps = np.empty((5 * P, H, W), dt)  # x, y, x^2, y^2, xy
    for pi in prange(P * H):
        p, i = pi // H, pi % H
        xr, yr = x[p // C, i, :, p % C], y[p // C, i, :, p % C]
        m0, m1, m2, m3, m4 = maps[p, i], maps[P + p, i], maps[2 * P + p, i], maps[3 * P + p, i], maps[4 * P + p, i]
        for j in range(W):
            xv, yv = xr[j], yr[j]
            m0[j] = xv
            m1[j] = yv
            m2[j] = xv * xv
            m3[j] = yv * yv
            m4[j] = xv * yv
    mom = _blur(maps, g)
    n = P * H * W
    inv_n = 1.0 / n
    rows = np.zeros(P * H)
    gm = np.empty((3 * P if want_grad else 0, H, W), dt)  # dS/d(mu_x), dS/d(e_xx), dS/d(e_xy)
    for pi in prange(P * H):
        p, i = pi // H, pi % H
        mx, my, exx, eyy, exy = mom[p, i], mom[P + p, i], mom[2 * P + p, i], mom[3 * P + p, i], mom[4 * P + p, i]
        s_row = 0.0
        if want_grad:
            g0, g1, g2 = gm[p, i], gm[P + p, i], gm[2 * P + p, i]
            for j in range(W):
                a1, a2, d1, d2 = _factors(mx[j], my[j], exx[j], eyy[j], exy[j])
                inv = 1.0 / (d1 * d2)  # one division: ds/dD1 = -s / D1 = -s D2 inv
                s = a1 * a2 * inv
                s_row += s
                ds_a1, ds_a2 = a2 * inv, a1 * inv
                ds_d1, ds_d2 = -s * d2 * inv, -s * d1 * inv
                g0[j] = inv_n * (2 * my[j] * (ds_a1 - ds_a2) + 2 * mx[j] * (ds_d1 - ds_d2))
                g1[j] = inv_n * ds_d2
                g2[j] = inv_n * 2 * ds_a2
        else:
            for j in range(W):
                a1, a2, d1, d2 = _factors(mx[j], my[j], exx[j], eyy[j], exy[j])
                s_row += a1 * a2 / (d1 * d2)
        rows[pi] = s_row
    value = 0.0
    for q in range(P * H):  # a fixed order, whatever the threads
        value += rows[q]
    value *= inv_n
    grad = np.empty_like(x) if want_grad else np.empty((0, 0, 0, 0), dt)
    if want_grad:
        bg = _blur(gm, g)
        for pi in prange(P * H):
            p, i = pi // H, pi % H
            b, c = p // C, p % C
            xr, yr, out = x[b, i, :, c], y[b, i, :, c], grad[b, i, :, c]
            b0, b1, b2 = bg[p, i], bg[P + p, i], bg[2 * P + p, i]
            for j in range(W):
                out[j] = b0[j] + 2 * xr[j] * b1[j] + yr[j] * b2[j]
    return value, grad
