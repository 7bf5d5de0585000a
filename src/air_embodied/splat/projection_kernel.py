"""EWA projection compiled with numba: forward and its analytic backward (CPU).

The same numerics as ``projection.project`` (the pure-torch version, kept as the
reference and for the ``torch`` backend), as one pass over the Gaussians instead of ~60
small torch ops and their autograd graph. ``ProjectFn`` is the autograd Function:
inputs means [N,3], rotmats [N,3,3], scales [N,3] (and the camera); differentiable outputs
means2d [N,2], conics [N,3], depths [N] and the flattened Gaussians' normals [N,3];
radii [N,2] int32 and camera-frame points [N,3] carry no gradient. ``quat_to_rotmat``
is the rotations' compiled counterpart (quaternions normalised, analytic backward).

Backward, per Gaussian (p = R m + t, z_s = z or 1 when culled by depth, M = R rot diag(s),
T_0 = (fx/z_s) M_0 - (fx t_x / z_s^2) M_2, T_1 likewise, a = |T_0|^2 + eps, b = T_0.T_1,
c = |T_1|^2 + eps, conic = (c, -b, a) / det): the conic's gradient to (a, b, c), to T_0 and
T_1, to M (hence scales and rotmats) and to the clamped point (t_x, t_y, z_s), then the
means2d and depth terms; the gradient of p goes to the means through R^T.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import prange
from torch import Tensor

from .projection import Projected
from .threads import MIN_PARALLEL_GAUSSIANS, serial_below


@numba.njit(cache=True, inline="always")
def _clamp(v, lo, hi):
    return min(max(v, lo), hi)


@numba.njit(cache=True, inline="always")
def _frustum_limits(fx, fy, cx, cy, width, height):
    """Tangents at which the Jacobian's point is clamped: 1.3x the field of view per side
    (3DGS / gsplat): +x, -x, +y, -y."""
    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    return (
        (width - cx) / fx + 0.3 * tan_x,
        cx / fx + 0.3 * tan_x,
        (height - cy) / fy + 0.3 * tan_y,
        cy / fy + 0.3 * tan_y,
    )


@numba.njit(cache=True, inline="always")
def _to_camera(means, i, R, t, near, far, finite):
    """Gaussian i's camera-frame centre (x, y, z), whether it is inside the depth range,
    and z_s: its z, or 1 for one culled by depth (a safe divisor, as the torch version)."""
    x = R[0, 0] * means[i, 0] + R[0, 1] * means[i, 1] + R[0, 2] * means[i, 2] + t[0]
    y = R[1, 0] * means[i, 0] + R[1, 1] * means[i, 1] + R[1, 2] * means[i, 2] + t[1]
    z = R[2, 0] * means[i, 0] + R[2, 1] * means[i, 1] + R[2, 2] * means[i, 2] + t[2]
    in_depth = z > near and z < far and finite
    return x, y, z, in_depth, (z if in_depth else 1.0)


@numba.njit(cache=True, inline="always")
def _jacobian(x, y, zs, fx, fy, lim_xp, lim_xn, lim_yp, lim_yn):
    """The EWA Jacobian at the frustum-clamped point: 1/z_s, the clamped t_x, t_y, the
    entries J = [[a0, 0, -b0], [0, a1, -b1]] (a0 = fx/z_s, b0 = fx t_x/z_s^2, ...) and
    whether x and y were clamped."""
    inv_z = 1.0 / zs
    rx = x * inv_z
    ry = y * inv_z
    tx = zs * _clamp(rx, -lim_xn, lim_xp)
    ty = zs * _clamp(ry, -lim_yn, lim_yp)
    return (
        inv_z,
        tx,
        ty,
        fx * inv_z,
        fx * tx * inv_z * inv_z,
        fy * inv_z,
        fy * ty * inv_z * inv_z,
        rx < -lim_xn or rx > lim_xp,
        ry < -lim_yn or ry > lim_yp,
    )


@numba.njit(cache=True, inline="always")
def _rot_column(R, rotmats, i, k):
    """Column k of R rot_i (Gaussian i's axis k in the camera frame)."""
    return (
        R[0, 0] * rotmats[i, 0, k] + R[0, 1] * rotmats[i, 1, k] + R[0, 2] * rotmats[i, 2, k],
        R[1, 0] * rotmats[i, 0, k] + R[1, 1] * rotmats[i, 1, k] + R[1, 2] * rotmats[i, 2, k],
        R[2, 0] * rotmats[i, 0, k] + R[2, 1] * rotmats[i, 1, k] + R[2, 2] * rotmats[i, 2, k],
    )


@numba.njit(cache=True, inline="always")
def _normal(R, rotmats, scales, i, x, y, z):
    """Gaussian i's flattened normal (``projection.flat_normals``) as (k, sign, n0, n1, n2):
    k its smallest scale's axis (the first of equal ones, as torch.argmin), n column k of
    R rot_i, sign -1 where n faces away from the camera (n . p > 0 at the camera-frame
    centre p = (x, y, z)); the normal is sign * n."""
    k = 0
    for j in (1, 2):
        if scales[i, j] < scales[i, k]:
            k = j
    n0, n1, n2 = _rot_column(R, rotmats, i, k)
    return k, (-1.0 if n0 * x + n1 * y + n2 * z > 0.0 else 1.0), n0, n1, n2


@numba.njit(parallel=True, cache=True)
def project_forward(means, rotmats, scales, finite, R, t, fx, fy, cx, cy, width, height, near, far, eps2d):
    """means [N,3], rotmats [N,3,3], scales [N,3], finite [N] bool, R [3,3], t [3] ->
    means2d [N,2], conics [N,3], depths [N], radii [N,2] int32, points_cam [N,3],
    normals [N,3] (``projection.flat_normals``)."""
    N = means.shape[0]
    dtype = means.dtype
    means2d = np.empty((N, 2), dtype)
    conics = np.empty((N, 3), dtype)
    depths = np.empty(N, dtype)
    radii = np.empty((N, 2), np.int32)  # np.zeros here would be a parallel region of its own
    pts = np.empty((N, 3), dtype)
    normals = np.empty((N, 3), dtype)
    lim_xp, lim_xn, lim_yp, lim_yn = _frustum_limits(fx, fy, cx, cy, width, height)
    for i in prange(N):
        x, y, z, in_depth, zs = _to_camera(means, i, R, t, near, far, finite[i])
        pts[i, 0], pts[i, 1], pts[i, 2] = x, y, z
        depths[i] = z
        _, sign, n0, n1, n2 = _normal(R, rotmats, scales, i, x, y, z)
        normals[i, 0], normals[i, 1], normals[i, 2] = sign * n0, sign * n1, sign * n2
        inv_z, tx, ty, a0, b0, a1, b1, _, _ = _jacobian(x, y, zs, fx, fy, lim_xp, lim_xn, lim_yp, lim_yn)
        a = eps2d
        b = 0.0
        c = eps2d
        for k in range(3):  # column k of M = R rot_i diag(s)
            w0, w1, w2 = _rot_column(R, rotmats, i, k)
            m0 = w0 * scales[i, k]
            m1 = w1 * scales[i, k]
            m2 = w2 * scales[i, k]
            T0 = a0 * m0 - b0 * m2
            T1 = a1 * m1 - b1 * m2
            a += T0 * T0
            b += T0 * T1
            c += T1 * T1
        det = a * c - b * b
        ok = in_depth and det > 0.0
        ds = det if ok else 1.0
        conics[i, 0] = c / ds
        conics[i, 1] = -b / ds
        conics[i, 2] = a / ds
        u = fx * x * inv_z + cx
        v = fy * y * inv_z + cy
        means2d[i, 0] = u
        means2d[i, 1] = v
        # the per-axis extent of the Mahalanobis-3.33 ellipse (see projection.project)
        rx = np.ceil(3.33 * np.sqrt(max(a, 0.0)))
        ry = np.ceil(3.33 * np.sqrt(max(c, 0.0)))
        on_screen = u + rx > 0 and u - rx < width and v + ry > 0 and v - ry < height
        fin = (
            np.isfinite(rx)
            and np.isfinite(ry)
            and np.isfinite(u)
            and np.isfinite(v)
            and np.isfinite(conics[i, 0])
            and np.isfinite(conics[i, 1])
            and np.isfinite(conics[i, 2])
        )
        if ok and on_screen and fin:
            radii[i, 0] = np.int32(rx)
            radii[i, 1] = np.int32(ry)
        else:
            radii[i, 0] = 0
            radii[i, 1] = 0
    return means2d, conics, depths, radii, pts, normals


@numba.njit(parallel=True, cache=True)
def project_backward(
    means,
    rotmats,
    scales,
    finite,
    R,
    t,
    fx,
    fy,
    cx,
    cy,
    width,
    height,
    near,
    far,
    eps2d,
    g_means2d,
    g_conics,
    g_depths,
    g_normals,
):
    """Gradients of the means [N,3], rotmats [N,3,3] and scales [N,3] from those of
    means2d [N,2], conics [N,3], depths [N] and normals [N,3] (the normals' axis and
    sign are choices, without a gradient, as in the torch version)."""
    N = means.shape[0]
    dtype = means.dtype
    # every entry is written below; np.zeros would add a parallel region each
    g_means = np.empty((N, 3), dtype)
    g_rot = np.empty((N, 3, 3), dtype)
    g_scales = np.empty((N, 3), dtype)
    lim_xp, lim_xn, lim_yp, lim_yn = _frustum_limits(fx, fy, cx, cy, width, height)
    for i in prange(N):
        x, y, z, in_depth, zs = _to_camera(means, i, R, t, near, far, finite[i])
        inv_z, tx, ty, a0, b0, a1, b1, cl_x, cl_y = _jacobian(x, y, zs, fx, fy, lim_xp, lim_xn, lim_yp, lim_yn)
        M = np.empty((3, 3), dtype)  # M[r, k]
        W = np.empty((3, 3), dtype)  # R rot_i
        for k in range(3):
            W[0, k], W[1, k], W[2, k] = _rot_column(R, rotmats, i, k)
            for r in range(3):
                M[r, k] = W[r, k] * scales[i, k]
        T0 = np.empty(3, dtype)
        T1 = np.empty(3, dtype)
        a = eps2d
        b = 0.0
        c = eps2d
        for k in range(3):
            T0[k] = a0 * M[0, k] - b0 * M[2, k]
            T1[k] = a1 * M[1, k] - b1 * M[2, k]
            a += T0[k] * T0[k]
            b += T0[k] * T1[k]
            c += T1[k] * T1[k]
        det = a * c - b * b
        ok = in_depth and det > 0.0
        gA, gB, gC = g_conics[i, 0], g_conics[i, 1], g_conics[i, 2]
        if ok:  # conic = (c, -b, a) / det
            d2 = det * det
            ga = (-c * c * gA + b * c * gB - b * b * gC) / d2
            gb = (2.0 * b * c * gA - (det + 2.0 * b * b) * gB + 2.0 * a * b * gC) / d2
            gc = (-b * b * gA + a * b * gB - a * a * gC) / d2
        else:  # conic = (c, -b, a)
            ga, gb, gc = gC, -gB, gA
        g_a0 = 0.0
        g_b0 = 0.0
        g_a1 = 0.0
        g_b1 = 0.0
        for k in range(3):
            gT0 = 2.0 * ga * T0[k] + gb * T1[k]
            gT1 = 2.0 * gc * T1[k] + gb * T0[k]
            gM0 = a0 * gT0
            gM1 = a1 * gT1
            gM2 = -b0 * gT0 - b1 * gT1
            g_a0 += gT0 * M[0, k]
            g_b0 -= gT0 * M[2, k]
            g_a1 += gT1 * M[1, k]
            g_b1 -= gT1 * M[2, k]
            s = scales[i, k]
            g_scales[i, k] = gM0 * W[0, k] + gM1 * W[1, k] + gM2 * W[2, k]
            # W = R rot_i: d rot_i[j, k] = sum_r R[r, j] dW[r, k], with dW = dM s
            for j in range(3):
                g_rot[i, j, k] = (R[0, j] * gM0 + R[1, j] * gM1 + R[2, j] * gM2) * s
        # normal = sign R rot_i[:, k*]: d rot_i[j, k*] += sign sum_r R[r, j] g_normal[r]
        ks, sign, _, _, _ = _normal(R, rotmats, scales, i, x, y, z)
        for j in range(3):
            g_rot[i, j, ks] += sign * (
                R[0, j] * g_normals[i, 0] + R[1, j] * g_normals[i, 1] + R[2, j] * g_normals[i, 2]
            )
        # the Jacobian's entries to the clamped point and depth
        g_tx = g_b0 * fx * inv_z * inv_z
        g_ty = g_b1 * fy * inv_z * inv_z
        g_zs = (
            -g_a0 * fx * inv_z * inv_z
            - 2.0 * g_b0 * fx * tx * inv_z * inv_z * inv_z
            - g_a1 * fy * inv_z * inv_z
            - 2.0 * g_b1 * fy * ty * inv_z * inv_z * inv_z
        )
        gx = 0.0
        gy = 0.0
        if cl_x:  # t_x = z_s * limit
            g_zs += g_tx * tx * inv_z
        else:  # t_x = x
            gx += g_tx
        if cl_y:
            g_zs += g_ty * ty * inv_z
        else:
            gy += g_ty
        # means2d = (fx x / z_s + cx, fy y / z_s + cy)
        gu, gv = g_means2d[i, 0], g_means2d[i, 1]
        gx += gu * fx * inv_z
        gy += gv * fy * inv_z
        g_zs -= (gu * fx * x + gv * fy * y) * inv_z * inv_z
        gz = g_depths[i] + (g_zs if in_depth else 0.0)
        for j in range(3):
            g_means[i, j] = R[0, j] * gx + R[1, j] * gy + R[2, j] * gz
    return g_means, g_rot, g_scales


class ProjectFn(torch.autograd.Function):
    """Autograd wrapper of the compiled projection (one camera, CPU tensors)."""

    @staticmethod
    def forward(
        ctx, means, rotmats, scales, finite, viewmat, K, width: int, height: int, near: float, far: float, eps2d: float
    ):
        arrs = [np.ascontiguousarray(x.detach().numpy()) for x in (means, rotmats, scales)]
        fin = np.ascontiguousarray(finite.numpy())
        R = np.ascontiguousarray(viewmat[:3, :3].detach().numpy().astype(arrs[0].dtype))
        t = np.ascontiguousarray(viewmat[:3, 3].detach().numpy().astype(arrs[0].dtype))
        Kn = K.detach().double().numpy()
        cam = (
            float(Kn[0, 0]),
            float(Kn[1, 1]),
            float(Kn[0, 2]),
            float(Kn[1, 2]),
            float(width),
            float(height),
            float(near),
            float(far),
            float(eps2d),
        )
        with serial_below(arrs[0].shape[0], MIN_PARALLEL_GAUSSIANS):
            m2d, con, dep, radii, pts, nrm = project_forward(*arrs, fin, R, t, *cam)
        ctx.saved = (arrs, fin, R, t, cam)
        out = (
            torch.from_numpy(m2d),
            torch.from_numpy(con),
            torch.from_numpy(dep),
            torch.from_numpy(radii),
            torch.from_numpy(pts),
            torch.from_numpy(nrm),
        )
        ctx.mark_non_differentiable(out[3], out[4])
        return out

    @staticmethod
    def backward(ctx, g_m2d, g_con, g_dep, _g_radii, _g_pts, g_nrm):
        arrs, fin, R, t, cam = ctx.saved
        dt = arrs[0].dtype
        N = arrs[0].shape[0]
        g = [
            np.zeros(s, dt) if x is None else np.ascontiguousarray(x.numpy(), dtype=dt)
            for x, s in ((g_m2d, (N, 2)), (g_con, (N, 3)), (g_dep, (N,)), (g_nrm, (N, 3)))
        ]
        with serial_below(N, MIN_PARALLEL_GAUSSIANS):
            gm, gr, gs = project_backward(*arrs, fin, R, t, *cam, *g)
        return (
            torch.from_numpy(gm),
            torch.from_numpy(gr),
            torch.from_numpy(gs),
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
        )


def project_compiled(
    means: Tensor,
    rotmats: Tensor,
    scales: Tensor,
    finite: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    eps2d: float,
) -> Projected:
    """``projection.project`` through the compiled kernels (same arguments and result);
    the camera (viewmat, K) gets no gradient."""
    m2d, conics, depths, radii, pts, normals = ProjectFn.apply(
        means, rotmats, scales, finite, viewmat, K, width, height, near_plane, far_plane, eps2d
    )
    return Projected(means2d=m2d, conics=conics, depths=depths, radii=radii, normals=normals, points_cam=pts)


@numba.njit(cache=True)
def _rotmats_forward(q):
    """[N,4] quaternions (w, x, y, z) -> [N,3,3], normalised by max(|q|, 1e-12). Serial:
    a few microseconds per thousand, less than waking a second thread."""
    N = q.shape[0]
    out = np.empty((N, 3, 3), q.dtype)
    for i in range(N):
        nrm = max(np.sqrt(q[i, 0] ** 2 + q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2), 1e-12)
        w, x, y, z = q[i, 0] / nrm, q[i, 1] / nrm, q[i, 2] / nrm, q[i, 3] / nrm
        out[i, 0, 0], out[i, 0, 1], out[i, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        out[i, 1, 0], out[i, 1, 1], out[i, 1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        out[i, 2, 0], out[i, 2, 1], out[i, 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return out


@numba.njit(cache=True)
def _rotmats_backward(q, g):
    """Gradient [N,4] of the quaternions from that of the rotations g [N,3,3]: through
    R(u) at the unit quaternion u = q / |q| (dR/du written out), then the normalisation,
    (g_u - u (u . g_u)) / |q| (below the clamp, g_u / 1e-12)."""
    N = q.shape[0]
    out = np.empty((N, 4), q.dtype)
    for i in range(N):
        raw = np.sqrt(q[i, 0] ** 2 + q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2)
        nrm = max(raw, 1e-12)
        w, x, y, z = q[i, 0] / nrm, q[i, 1] / nrm, q[i, 2] / nrm, q[i, 3] / nrm
        G = g[i]
        gw = 2 * (-z * G[0, 1] + y * G[0, 2] + z * G[1, 0] - x * G[1, 2] - y * G[2, 0] + x * G[2, 1])
        gx = 2 * (
            y * G[0, 1]
            + z * G[0, 2]
            + y * G[1, 0]
            - 2 * x * G[1, 1]
            - w * G[1, 2]
            + z * G[2, 0]
            + w * G[2, 1]
            - 2 * x * G[2, 2]
        )
        gy = 2 * (
            -2 * y * G[0, 0]
            + x * G[0, 1]
            + w * G[0, 2]
            + x * G[1, 0]
            + z * G[1, 2]
            - w * G[2, 0]
            + z * G[2, 1]
            - 2 * y * G[2, 2]
        )
        gz = 2 * (
            -2 * z * G[0, 0]
            - w * G[0, 1]
            + x * G[0, 2]
            + w * G[1, 0]
            - 2 * z * G[1, 1]
            + y * G[1, 2]
            + x * G[2, 0]
            + y * G[2, 1]
        )
        if raw > 1e-12:
            d = w * gw + x * gx + y * gy + z * gz
            gw, gx, gy, gz = gw - w * d, gx - x * d, gy - y * d, gz - z * d
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = gw / nrm, gx / nrm, gy / nrm, gz / nrm
    return out


class _QuatToRotmat(torch.autograd.Function):
    @staticmethod
    def forward(ctx, quats):
        q = np.ascontiguousarray(quats.detach().numpy())
        ctx.q = q
        return torch.from_numpy(_rotmats_forward(q))

    @staticmethod
    def backward(ctx, g):
        return torch.from_numpy(_rotmats_backward(ctx.q, np.ascontiguousarray(g.numpy(), dtype=ctx.q.dtype)))


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """``projection.quat_to_rotmat`` compiled, for CPU tensors: [N,4] quaternions
    (w, x, y, z; normalised here) -> [N,3,3] rotation matrices."""
    return _QuatToRotmat.apply(quats)
