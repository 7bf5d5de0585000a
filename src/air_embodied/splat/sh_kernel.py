"""Spherical harmonics compiled with numba (CPU): ``sh.eval_sh`` and its analytic backward.

The same real SH basis (3DGS's, degree <= 3) as ``sh.py``, as one pass over the Gaussians
instead of ~30 small torch ops and their autograd graph. With u = d / max(|d|, 1e-12)
the unit viewing direction and B_k(u) the basis, colour_n = sum_k B_k(u_n) c_nk; the
backward gives the coefficients B_k(u) g_n and the direction (I - u u^T) J^T w / |d|,
with w_k = c_nk . g_n and J the basis' derivative in u (written out below, per basis).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import prange
from torch import Tensor

from .sh import C0, C1, C2, C3, num_sh_bases
from .threads import MIN_PARALLEL_GAUSSIANS, serial_below

CHUNK = 512  # Gaussians per parallel work item (scratch arrays allocated once per item)


@numba.njit(cache=True, inline="always")
def _unit(dirs, n):
    """(x, y, z) of direction n normalised, and the length it was divided by."""
    raw = np.sqrt(dirs[n, 0] ** 2 + dirs[n, 1] ** 2 + dirs[n, 2] ** 2)
    nrm = max(raw, 1e-12)
    return dirs[n, 0] / nrm, dirs[n, 1] / nrm, dirs[n, 2] / nrm, raw, nrm


@numba.njit(cache=True, inline="always")
def _bases(nb, x, y, z, B):
    """B[:nb] = the first nb basis functions at the unit direction (x, y, z)."""
    # the squares up front: assigned inside a branch, numba 0.68 read some of them as 0
    # after inlining (degree 3 came out wrong; the test against sh.py caught it)
    xx, yy, zz = x * x, y * y, z * z
    B[0] = C0
    if nb > 1:
        B[1], B[2], B[3] = -C1 * y, C1 * z, -C1 * x
    if nb > 4:
        B[4] = C2[0] * x * y
        B[5] = C2[1] * y * z
        B[6] = C2[2] * (2.0 * zz - xx - yy)
        B[7] = C2[3] * x * z
        B[8] = C2[4] * (xx - yy)
    if nb > 9:
        B[9] = C3[0] * y * (3 * xx - yy)
        B[10] = C3[1] * x * y * z
        B[11] = C3[2] * y * (4 * zz - xx - yy)
        B[12] = C3[3] * z * (2 * zz - 3 * xx - 3 * yy)
        B[13] = C3[4] * x * (4 * zz - xx - yy)
        B[14] = C3[5] * z * (xx - yy)
        B[15] = C3[6] * x * (xx - 3 * yy)


@numba.njit(cache=True, inline="always")
def _basis_vjp(nb, x, y, z, w):
    """sum_k w[k] dB_k/d(x, y, z) for the first nb bases (unit direction)."""
    xx, yy, zz = x * x, y * y, z * z
    gx = gy = gz = 0.0
    if nb > 1:
        gy -= C1 * w[1]
        gz += C1 * w[2]
        gx -= C1 * w[3]
    if nb > 4:
        gx += C2[0] * y * w[4]
        gy += C2[0] * x * w[4]
        gy += C2[1] * z * w[5]
        gz += C2[1] * y * w[5]
        gx -= 2 * C2[2] * x * w[6]
        gy -= 2 * C2[2] * y * w[6]
        gz += 4 * C2[2] * z * w[6]
        gx += C2[3] * z * w[7]
        gz += C2[3] * x * w[7]
        gx += 2 * C2[4] * x * w[8]
        gy -= 2 * C2[4] * y * w[8]
    if nb > 9:
        gx += C3[0] * 6 * x * y * w[9]
        gy += C3[0] * (3 * xx - 3 * yy) * w[9]
        gx += C3[1] * y * z * w[10]
        gy += C3[1] * x * z * w[10]
        gz += C3[1] * x * y * w[10]
        gx -= C3[2] * 2 * x * y * w[11]
        gy += C3[2] * (4 * zz - xx - 3 * yy) * w[11]
        gz += C3[2] * 8 * y * z * w[11]
        gx -= C3[3] * 6 * x * z * w[12]
        gy -= C3[3] * 6 * y * z * w[12]
        gz += C3[3] * (6 * zz - 3 * xx - 3 * yy) * w[12]
        gx += C3[4] * (4 * zz - 3 * xx - yy) * w[13]
        gy -= C3[4] * 2 * x * y * w[13]
        gz += C3[4] * 8 * x * z * w[13]
        gx += C3[5] * 2 * x * z * w[14]
        gy -= C3[5] * 2 * y * z * w[14]
        gz += C3[5] * (xx - yy) * w[14]
        gx += C3[6] * (3 * xx - 3 * yy) * w[15]
        gy -= C3[6] * 6 * x * y * w[15]
    return gx, gy, gz


@numba.njit(parallel=True, cache=True)
def sh_forward(nb, coeffs, dirs):
    """coeffs [N,K,D] (K >= nb), dirs [N,3] -> [N,D] = sum_{k < nb} B_k(u) coeffs[:, k]."""
    N, _, D = coeffs.shape
    out = np.empty((N, D), coeffs.dtype)  # zeroed in the loop: np.zeros would be a parallel region of its own
    for ch in prange((N + CHUNK - 1) // CHUNK):
        B = np.empty(16)
        for n in range(ch * CHUNK, min(N, (ch + 1) * CHUNK)):
            x, y, z, _, _ = _unit(dirs, n)
            _bases(nb, x, y, z, B)
            for d in range(D):
                out[n, d] = 0.0
            for k in range(nb):
                for d in range(D):
                    out[n, d] += B[k] * coeffs[n, k, d]
    return out


@numba.njit(parallel=True, cache=True)
def sh_backward(nb, coeffs, dirs, g):
    """Gradients (coeffs [N,K,D], zero beyond the first nb bases; dirs [N,3]) from that of
    the output g [N,D]."""
    N, K, D = coeffs.shape
    g_coeffs = np.empty((N, K, D), coeffs.dtype)  # zeroed in the loop, as sh_forward's output
    g_dirs = np.empty((N, 3), coeffs.dtype)
    for ch in prange((N + CHUNK - 1) // CHUNK):
        B = np.empty(16)
        w = np.empty(16)
        for n in range(ch * CHUNK, min(N, (ch + 1) * CHUNK)):
            for k in range(nb, K):
                for d in range(D):
                    g_coeffs[n, k, d] = 0.0
            g_dirs[n, 0], g_dirs[n, 1], g_dirs[n, 2] = 0.0, 0.0, 0.0
            x, y, z, raw, nrm = _unit(dirs, n)
            _bases(nb, x, y, z, B)
            for k in range(nb):
                w[k] = 0.0
                for d in range(D):
                    g_coeffs[n, k, d] = B[k] * g[n, d]
                    w[k] += coeffs[n, k, d] * g[n, d]
            if nb == 1:
                continue
            gx, gy, gz = _basis_vjp(nb, x, y, z, w)
            if raw > 1e-12:  # through u = d / |d|: (I - u u^T) g_u / |d|
                dot = x * gx + y * gy + z * gz
                gx, gy, gz = gx - x * dot, gy - y * dot, gz - z * dot
            g_dirs[n, 0], g_dirs[n, 1], g_dirs[n, 2] = gx / nrm, gy / nrm, gz / nrm
    return g_coeffs, g_dirs


class _SH(torch.autograd.Function):
    @staticmethod
    def forward(ctx, nb: int, coeffs, dirs):
        c = np.ascontiguousarray(coeffs.detach().numpy())
        d = np.ascontiguousarray(dirs.detach().numpy(), dtype=c.dtype)
        ctx.saved = (nb, c, d)
        with serial_below(c.shape[0], MIN_PARALLEL_GAUSSIANS):
            return torch.from_numpy(sh_forward(nb, c, d))

    @staticmethod
    def backward(ctx, g):
        nb, c, d = ctx.saved
        with serial_below(c.shape[0], MIN_PARALLEL_GAUSSIANS):
            gc, gd = sh_backward(nb, c, d, np.ascontiguousarray(g.numpy(), dtype=c.dtype))
        return None, torch.from_numpy(gc), torch.from_numpy(gd)


def eval_sh(degree: int, coeffs: Tensor, dirs: Tensor) -> Tensor:
    """``sh.eval_sh`` compiled, for CPU tensors: coeffs [N,K,D] (K >= (degree+1)^2),
    dirs [N,3] world-frame viewing directions (need not be normalised) -> [N,D] raw SH
    value."""
    nb = num_sh_bases(degree)
    if coeffs.ndim != 3 or coeffs.shape[1] < nb or dirs.shape != (coeffs.shape[0], 3):
        raise ValueError(
            f"SH degree {degree}: coeffs must be [N,K>={nb},D] and dirs [N,3], got {tuple(coeffs.shape)} and "
            f"{tuple(dirs.shape)}"
        )
    return _SH.apply(nb, coeffs, dirs)
