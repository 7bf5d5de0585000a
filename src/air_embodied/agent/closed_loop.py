"""Stage III, closed-loop checks: compare what an action achieved with what was desired.

A view (object frame throughout):
    1. the pose the robot reports (forward kinematics and its hand-eye calibration) against
       the desired one;
    2. the captured object mask against the model's render at the desired pose: centroid
       offset (px) and area ratio;
    3. the captured depth aligned to the model's surface by point-to-plane ICP (the model's
       surface: the back-projected depth of the views it was trained on). ICP's motion T maps
       the capture onto the model, so the camera truly was at A = T @ reported.
ICP is trusted with enough points, enough of them within ``inlier_m`` of the model, and
only along the motions the seen surface constrains (``constrained_motion``): a surface of
revolution seen from one side does not fix a turn about its axis nor a slide along it,
and point-to-plane ICP drifts along such directions to wherever the model's noise pulls
it (without a hand-eye error in the world, Table I's corrections had a 90th percentile of
46 mm on `large_marker` before this, 0.9 mm after; `cup`'s handle keeps its fit from
looking degenerate, and it still slides: docs/agent.md, Stage III); the drift is
dropped, and the arm's own reading stands there. Its camera-frame correction
E_i = reported^-1 A of every view is collected: one view's ICP is noisy (~1 mm,
measured: git log), but a hand-eye calibration error is the same in every view, so its
mean estimates the hand-eye offset once the mean is clearly non-zero
(``offset_estimate``); the views are trained with reported x mean(E) with
``LoopConfig.train_offset`` (off by default: ``training_offset``), with the reported
pose (exact forward kinematics) otherwise. If A is off the desired pose D by more than
the tolerance, a corrective move is commanded: with the execution error E = C^-1 A of the command C, the
new command C' = D E^-1 puts the camera at D if E repeats (a hand-eye offset or a sag
does, nearly). At most ``max_moves`` of them.

A manipulation: the observed outcome (tilt, displacement) against the expected one; a
knock-over that did not topple is re-planned once (``reasoner``, rule 1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import backproject, inverse, make_pose, pose_error, so3_exp, so3_log
from ..perception import RGBD, estimate_normals, icp_point_to_plane, observed_points, voxel_downsample
from ..planners.base import ViewCheck
from .config import LoopConfig


@dataclass
class ModelSurface:
    """The model's surface points [N,3] (object frame) with normals and a KD-tree."""

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree

    @classmethod
    def from_views(cls, frames: list[RGBD], voxel: float = 0.002) -> ModelSurface:
        p, _ = observed_points(frames)
        p = voxel_downsample(p, voxel)[0]
        tree = cKDTree(p)
        return cls(p, estimate_normals(p, tree=tree), tree)


def mask_stats(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """(centroid [2] px (u, v), area px) of a mask."""
    v, u = np.nonzero(mask)
    if len(u) == 0:
        return np.array([np.nan, np.nan]), 0
    return np.array([u.mean() + 0.5, v.mean() + 0.5]), int(len(u))


def constrained_motion(
    T: np.ndarray, points: np.ndarray, normals: np.ndarray, min_ratio: float
) -> tuple[np.ndarray, int]:
    """The rigid motion ``T`` [4,4] of ``points`` [N,3] restricted to the directions a
    point-to-plane fit of them constrains, and how many of the 6 it leaves out.

    ``normals`` [N,3]: the surface's normals where the moved points meet it. A small motion
    (rotation vector w about the points' centroid c, translation v) moves the residuals by
    a_i . [w L, v] with a_i = [(p_i - c) x n_i / L, n_i] and L the points' RMS distance
    from c (so that both halves are in metres); the directions of the 6x6 information
    matrix sum a_i a_i^T whose eigenvalue is below ``min_ratio`` of the largest barely
    change the fit (for a cylinder: the turn about its axis and the slide along it; for a
    sphere: every turn; for a plane: both slides and the turn in it), so T's component
    along them is dropped. 0 keeps T as it is."""
    if min_ratio <= 0 or len(points) < 6:
        return T, 0
    c = points.mean(0)
    r = points - c
    L = max(float(np.sqrt((r**2).sum(1).mean())), 1e-9)
    a = np.concatenate([np.cross(r, normals) / L, normals], 1)
    w, V = np.linalg.eigh(a.T @ a / len(a))
    keep = V[:, w >= min_ratio * w[-1]]
    if keep.shape[1] == 6:
        return T, 0
    x = np.concatenate([so3_log(T[:3, :3]) * L, T[:3, :3] @ c + T[:3, 3] - c])
    x = keep @ (keep.T @ x)
    R = so3_exp(x[:3] / L)
    return make_pose(R, c + x[3:] - R @ c), 6 - keep.shape[1]


def align_capture(capture: RGBD, surface: ModelSurface, cfg: LoopConfig) -> tuple[np.ndarray | None, float, int, int]:
    """ICP of the capture's object points (at its reported pose) to the model surface:
    (T [4,4] or None when untrusted, restricted to the motions the surface constrains
    (``constrained_motion``), fitness, points, the motions left out)."""
    src = backproject(capture.depth, capture.K, capture.c2w, capture.mask & (capture.depth > 0))
    if len(src) < cfg.min_points or len(surface.points) < cfg.min_points:
        return None, 0.0, len(src), 0
    if len(src) > 3000:
        src = src[np.linspace(0, len(src) - 1, 3000).astype(int)]
    T = icp_point_to_plane(
        src, surface.points, surface.normals, np.eye(4), cfg.icp_iters, cfg.icp_max_dist, tree=surface.tree
    )
    d, j = surface.tree.query(src @ T[:3, :3].T + T[:3, 3])
    fit = float((d < cfg.inlier_m).mean())
    if fit < cfg.min_fitness:
        return None, fit, len(src), 0
    T, dropped = constrained_motion(T, src, surface.normals[j], cfg.constrained_ratio)
    return T, fit, len(src), dropped


def offset_estimate(corrections: list[np.ndarray], cfg: LoopConfig) -> np.ndarray | None:
    """The persistent camera-frame offset [4,4] from per-view corrections (6-vectors:
    translation m, rotation vector rad), or None while it is not clearly there: at least
    ``offset_min_views`` of them, and the mean translation (rotation) above
    ``offset_min_m`` (``offset_min_deg``) and ``offset_z`` standard errors."""
    if len(corrections) < cfg.offset_min_views:
        return None
    x = np.asarray(corrections, float)
    mean, se = x.mean(0), x.std(0, ddof=1) / np.sqrt(len(x))
    t, r = np.linalg.norm(mean[:3]), np.linalg.norm(mean[3:])
    clear_t = t > cfg.offset_min_m and t > cfg.offset_z * np.linalg.norm(se[:3])
    clear_r = r > np.radians(cfg.offset_min_deg) and r > cfg.offset_z * np.linalg.norm(se[3:])
    return make_pose(so3_exp(mean[3:]), mean[:3]) if clear_t or clear_r else None


def training_offset(corrections: list[np.ndarray], cfg: LoopConfig) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(the offset [4,4] to train the next view with, or None: the reported pose; the
    estimate ``offset_estimate`` makes, or None): the estimate is used only with
    ``cfg.train_offset``."""
    est = offset_estimate(corrections, cfg)
    return (est if cfg.train_offset else None), est


def check_view(
    desired: np.ndarray,
    commanded: np.ndarray,
    capture: RGBD,
    surface: ModelSurface,
    render_alpha: Callable[[np.ndarray], np.ndarray],
    moves_done: int,
    cfg: LoopConfig,
    offset: np.ndarray | None = None,
) -> ViewCheck:
    """Compare a capture with the desired view (module docstring). Poses [4,4] object
    frame: ``desired`` D, ``commanded`` C (the last command), ``capture.c2w`` the reported
    pose; render_alpha(c2w) -> [H,W] the model's alpha at the capture's resolution;
    offset: the estimated hand-eye offset (camera frame) to train with, or None."""
    rep = capture.c2w
    e_t, e_r = pose_error(rep, desired)
    rec = {"reported_error_m": e_t, "reported_error_deg": float(np.degrees(e_r)), "moves_done": moves_done}
    c_cap, a_cap = mask_stats(capture.mask)
    c_mod, a_mod = mask_stats(render_alpha(desired) > 0.5)
    rec.update(
        mask_centroid_offset_px=float(np.linalg.norm(c_cap - c_mod)) if a_cap and a_mod else None,
        mask_area_ratio=a_cap / a_mod if a_mod else None,
    )
    train = None if offset is None else rep @ offset
    T, fit, n, dropped = align_capture(capture, surface, cfg)
    rec.update(
        icp_fitness=fit,
        icp_points=n,
        icp_unconstrained=dropped,
        trained_with="reported" if offset is None else "reported x estimated hand-eye offset",
    )
    if T is None:
        rec["verdict"] = "not verifiable (too little of the capture matches the model)"
        return ViewCheck(c2w_train=train, record=rec)
    A = T @ rep
    Ec = inverse(rep) @ A
    t, r = pose_error(A, desired)
    rec.update(
        estimated_error_m=t,
        estimated_error_deg=float(np.degrees(r)),
        camera_correction=[*Ec[:3, 3].tolist(), *so3_log(Ec[:3, :3]).tolist()],
    )
    if (t > cfg.tol_m or np.degrees(r) > cfg.tol_deg) and moves_done < cfg.max_moves:
        E = inverse(commanded) @ A
        rec["verdict"] = f"off by {t * 1000:.1f} mm / {np.degrees(r):.2f} deg: corrective move {moves_done + 1}"
        return ViewCheck(move=desired @ inverse(E), c2w_train=train, record=rec, aligned=A)
    rec["verdict"] = (
        "within tolerance"
        if t <= cfg.tol_m and np.degrees(r) <= cfg.tol_deg
        else "out of tolerance, no corrective move left"
    )
    return ViewCheck(c2w_train=train, record=rec, aligned=A)
