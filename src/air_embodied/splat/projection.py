"""EWA projection of 3D Gaussians to screen space (differentiable, pure torch).

Numerics follow 3DGS / gsplat: a 0.3 px low-pass (``eps2d``) added to the 2D covariance,
the Jacobian evaluated at a view-frustum-clamped point, and per-axis screen extents
(gsplat >= 1.5 style rectangles).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


def camera_centre(viewmat: Tensor) -> Tensor:
    """The camera centre [...,3] (world) of rigid world-to-camera transforms [...,4,4]:
    -R^T t (half the time of ``torch.linalg.inv(viewmat)[:3, 3]``, 37 against 70 us here)."""
    return -(viewmat[..., :3, :3].transpose(-1, -2) @ viewmat[..., :3, 3:])[..., 0]


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """[N,4] quaternions (w,x,y,z; normalised here) -> [N,3,3] rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def flat_normals(rotmats: Tensor, scales: Tensor, R: Tensor, points_cam: Tensor) -> Tensor:
    """Camera-frame normals of flattened Gaussians (PGSR): the rotation column of the
    smallest scale, turned by the world-to-camera rotation ``R`` [3,3] and flipped to face
    the camera. rotmats [N,3,3], scales [N,3], points_cam [N,3] -> [N,3] unit vectors."""
    idx = scales.detach().argmin(dim=-1)
    n_world = torch.gather(rotmats, 2, idx[:, None, None].expand(-1, 3, 1)).squeeze(-1)
    n_cam = n_world @ R.T
    facing = (n_cam * points_cam).sum(-1, keepdim=True) > 0
    return torch.where(facing, -n_cam, n_cam)


@dataclass
class Projected:
    """Per-Gaussian screen-space quantities for one camera (N Gaussians).

    means2d: [N,2] pixel coordinates (pixel centres at u+0.5).
    conics: [N,3] inverse 2D covariance (a, b, c) of [[a,b],[b,c]], 1/px^2.
    depths: [N] camera-frame z, metres.
    radii: [N,2] int half-extent (x, y) in pixels of the screen-space bounding box;
        (0, 0) = culled (behind camera, outside the image, degenerate or non-finite).
    normals: [N,3] camera-frame unit normal of the flattened Gaussian (axis of the
        smallest scale), flipped to face the camera.
    points_cam: [N,3] camera-frame centres, metres.
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    normals: Tensor
    points_cam: Tensor


def project(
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
    """Project N Gaussians into one pinhole camera.

    Args:
        means: [N,3] world-frame centres (m). rotmats: [N,3,3] world-frame rotations.
        scales: [N,3] standard deviations (m). finite: [N] bool, False for Gaussians with
            any non-finite parameter (their inputs must already be replaced by safe values).
        viewmat: [4,4] world-to-camera (OpenCV). K: [3,3] intrinsics.
    """
    R = viewmat[:3, :3]
    t = viewmat[:3, 3]
    p = means @ R.T + t
    x, y, z = p.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    in_depth = (z > near_plane) & (z < far_plane) & finite
    zs = torch.where(in_depth, z, torch.ones_like(z))  # safe divisor for culled ones

    # Screen covariance J (R rot diag(s)) (...)^T, written without batched 3x3 matmuls
    # (slow on CPU): W = R @ rot_n for all n as one matrix product.
    N = means.shape[0]
    Wm = (R @ rotmats.permute(1, 0, 2).reshape(3, N * 3)).reshape(3, N, 3).permute(1, 0, 2)
    M = Wm * scales[:, None, :]

    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    lim_xp = (width - cx) / fx + 0.3 * tan_x
    lim_xn = cx / fx + 0.3 * tan_x
    lim_yp = (height - cy) / fy + 0.3 * tan_y
    lim_yn = cy / fy + 0.3 * tan_y
    tx = zs * torch.minimum(torch.maximum(x / zs, -lim_xn), lim_xp)
    ty = zs * torch.minimum(torch.maximum(y / zs, -lim_yn), lim_yp)
    # rows of J M, with J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]]
    inv_z = 1.0 / zs
    T0 = (fx * inv_z)[:, None] * M[:, 0, :] - (fx * tx * inv_z * inv_z)[:, None] * M[:, 2, :]
    T1 = (fy * inv_z)[:, None] * M[:, 1, :] - (fy * ty * inv_z * inv_z)[:, None] * M[:, 2, :]
    a = (T0 * T0).sum(-1) + eps2d
    b = (T0 * T1).sum(-1)
    c = (T1 * T1).sum(-1) + eps2d
    det = a * c - b * b
    ok = in_depth & (det > 0)
    det_s = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], dim=-1)

    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)

    with torch.no_grad():
        # Per-axis extent of the Mahalanobis-3.33 ellipse: beyond it alpha <= o e^(-3.33^2/2)
        # = o e^-5.544 <= 0.00391 < 1/255 = 0.00392 for any opacity o <= 1 (e^-5.5 would not
        # do: 0.00409), so this cull removes nothing the compositing would keep.
        rx = torch.ceil(3.33 * torch.sqrt(a.clamp_min(0)))
        ry = torch.ceil(3.33 * torch.sqrt(c.clamp_min(0)))
        mx, my = means2d[:, 0], means2d[:, 1]
        on_screen = (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        keep = (
            ok
            & on_screen
            & torch.isfinite(rx)
            & torch.isfinite(ry)
            & torch.isfinite(means2d).all(-1)
            & torch.isfinite(conics).all(-1)
        )
        radii = torch.where(keep[:, None], torch.stack([rx, ry], -1), torch.zeros_like(means2d)).to(torch.int32)

    n_cam = flat_normals(rotmats, scales, R, p)

    return Projected(means2d=means2d, conics=conics, depths=z, radii=radii, normals=n_cam, points_cam=p)
