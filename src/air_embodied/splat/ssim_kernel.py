"""Compiled SSIM (numba, CPU): the mean SSIM of two images and its gradient to the first,
in one call.

The same quantity as ``losses._SSIM`` (3DGS's SSIM: a Gaussian window applied as two
zero-padded 1D passes, C1 = 0.01^2, C2 = 0.03^2, mean over pixels and channels), without
torch's per-op overhead: at 128^2 the torch version is ~30 small ops and four grouped
convolutions, a third of a training iteration (measured when written: git log). With the moments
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

from .threads import MIN_PARALLEL_PIXELS, serial_below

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
            pad[r : r + W] = src[m, i]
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


@numba.njit(cache=True)
def _differing_box(x, y):
    """The rows i0:i1 and columns j0:j1 (half-open) that hold every pixel where x and y
    [B,H,W,C] differ, in any image or channel; i0 == i1 when they are equal."""
    B, H, W, C = x.shape
    i0, i1, j0, j1 = H, 0, W, 0
    for b in range(B):
        for i in range(H):
            lo = W
            hi = 0
            for j in range(W):
                d = False
                for c in range(C):
                    d |= x[b, i, j, c] != y[b, i, j, c]
                if d:
                    lo = min(lo, j)
                    hi = j + 1
            if hi > 0:
                i0 = min(i0, i)
                i1 = max(i1, i + 1)
                j0 = min(j0, lo)
                j1 = max(j1, hi)
    if i1 == 0:
        return 0, 0, 0, 0
    return i0, i1, j0, j1


def ssim_value_grad(x, y, g, want_grad):
    """Mean SSIM of x against y, both [B,H,W,C] in [0,1], window ``g`` [k] (normalised
    1D Gaussian, odd k); returns (value as float64, dS/dx [B,H,W,C] or an empty array when
    ``want_grad`` is False).

    Computed on the crop of the pixels where x and y differ, widened by twice the
    window's radius r (and clipped to the image), which is the same number to rounding: a
    pixel whose window holds no differing pixel has SSIM exactly 1 (x = y bit for bit
    there, so A1 = D1 and A2 = D2) and no gradient (s = 1 is its maximum); the pixels
    within r of a differing one see windows that lie inside the crop (or past the image's
    edge, zero-padded as before), and no gradient reaches a pixel farther than 2r from
    one. In training that is the object's neighbourhood: outside the mask the target is
    the background, and so is the render where no Gaussian reaches."""
    B, H, W, C = x.shape
    r = g.shape[0] // 2
    i0, i1, j0, j1 = _differing_box(x, y)
    if i0 == i1:
        return 1.0, (np.zeros(x.shape, x.dtype) if want_grad else np.empty((0, 0, 0, 0), x.dtype))
    i0, i1, j0, j1 = max(i0 - 2 * r, 0), min(i1 + 2 * r, H), max(j0 - 2 * r, 0), min(j1 + 2 * r, W)
    n, n_crop = B * H * W * C, B * (i1 - i0) * (j1 - j0) * C
    xc = np.ascontiguousarray(x[:, i0:i1, j0:j1])
    yc = np.ascontiguousarray(y[:, i0:i1, j0:j1])
    with serial_below(n_crop, MIN_PARALLEL_PIXELS):
        s_sum, grad_c = _ssim_sum(xc, yc, g, want_grad, 1.0 / n)
    value = (s_sum + (n - n_crop)) / n
    if n_crop == n or not want_grad:
        return value, grad_c
    grad = np.zeros(x.shape, x.dtype)
    grad[:, i0:i1, j0:j1] = grad_c
    return value, grad


@numba.njit(parallel=True, cache=True, fastmath=True)
def _ssim_sum(x, y, g, want_grad, inv_n):
    """The sum of the SSIM map of x against y [B,H,W,C] (float64), and inv_n times its
    gradient to x [B,H,W,C] (an empty array when ``want_grad`` is False). The blurs in
    the inputs' dtype (``g`` in the same dtype), the per-pixel SSIM terms and the sum in
    float64. Loops run over whole rows of planes (element-wise indexing of the [B,H,W,C]
    inputs was 10x slower)."""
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
    rows = np.empty(P * H)  # each written below (np.zeros would be a parallel region of its own)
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
