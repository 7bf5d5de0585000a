"""Stage II, viewpoint synthesis in free space (paper eqs. 8-11, and eq. 1's path cost).

For a target direction u (object frame) and every option position p (``option_points``:
the map's voxel centres by default):

    W_Phi(p)  = 1 if p lies in the option set (the viewing shell, within cone_deg of u,
                the camera above the table, more than repeat_m from every view
                taken), else 0                                              (eq. 8)
    W_kappa(p) = exp(-lambda_kappa (kappa_p - kappa_r)^2), kappa_p = |p - c|   (eq. 9)
    W_varkappa(p) = exp(-lambda_m (min(d_p, kappa_m) - kappa_m)^2),           (eq. 10)
                d_p = distance to the nearest view taken, planned or failed
    phi(p) = phi_Omega(p) W_Phi(p) W_kappa(p) W_varkappa(p)                  (eq. 11)
    score(p) = phi(p) - lambda zeta(p), zeta = joint-space distance (rad) from
                the arm's current joints to the view (inf: unreachable)       (eq. 1)

Eq. 10 in the paper reuses kappa_p; we read it as the density term its text describes, a
penalty on closeness to views already taken (d_p), saturating at kappa_m. The camera at
p looks at the object's centre (up: the world's up), so the target region faces it.
A view taken again from where one was taken adds nothing, and W_varkappa alone does not
stop it when the cone holds no other reachable voxel (the map's voxels are 5 cm): a
region whose Omega a view cannot lower would be viewed from the same spot until the
budget ends, so the option set leaves out voxels within ``repeat_m`` of a taken view and
the cone widens instead.
The option set is IK-checked best phi first, ``shortlist`` voxels at a time, until a chunk
holds a reachable view (at most ``max_ik_checks``; a high-Omega voxel low beside the
table is often out of the arm's reach); batches are picked greedily (each pick counts as
taken for the next).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry import fibonacci_sphere, look_at
from .config import ViewConfig
from .mapping import MapState
from .view_value import ViewValue


def w_kappa(kappa_p: np.ndarray, kappa_r: float, lam: float) -> np.ndarray:
    """Eq. 9: the distance weight."""
    return np.exp(-lam * (np.asarray(kappa_p) - kappa_r) ** 2)


def w_density(d_near: np.ndarray, kappa_m: float, lam: float) -> np.ndarray:
    """Eq. 10 as a closeness penalty: 1 at or beyond ``kappa_m`` from every taken view,
    exp(-lam kappa_m^2) on top of one."""
    return np.exp(-lam * (np.minimum(np.asarray(d_near), kappa_m) - kappa_m) ** 2)


def nearest_distance(points: np.ndarray, others: np.ndarray) -> np.ndarray:
    """[N] distance (m) from each of ``points`` [N,3] to the nearest of ``others`` [K,3]
    (inf when there are none)."""
    others = np.asarray(others, float).reshape(-1, 3)
    if not len(others):
        return np.full(len(points), np.inf)
    return np.linalg.norm(points[:, None] - others[None], axis=2).min(1)


class PathCosts:
    """eq. 1's zeta of camera poses, each (start, option) asked once. ``cost`` (world poses
    [N,4,4], start world pose [4,4] or None: from where the arm is -> [N], inf: no way
    there; None: 0 everywhere) is asked in one batch for the options not asked before from
    that start: ``World.motion_time`` (s), or ``joint_distances``' joint distance (rad)."""

    def __init__(
        self, cost: Callable[[np.ndarray, np.ndarray | None], np.ndarray] | None, T_world_object: np.ndarray
    ) -> None:
        self.cost, self.T = cost, T_world_object
        self.known: dict[tuple[int, int], float] = {}

    def __call__(self, keys: np.ndarray, poses: np.ndarray, start: tuple[int, np.ndarray] | None = None) -> np.ndarray:
        """zeta [n] of options ``keys`` [n] (ints naming them) with object-frame camera poses
        ``poses`` [n,4,4], from ``start`` = (its key, its object-frame pose [4,4]) or from
        where the arm is."""
        s = -1 if start is None else int(start[0])
        new = [k for k, j in enumerate(keys) if (s, int(j)) not in self.known]
        if new:
            z = (
                self.cost(np.einsum("ij,njk->nik", self.T, poses[new]), None if start is None else self.T @ start[1])
                if self.cost is not None
                else np.zeros(len(new))
            )
            self.known.update(((s, int(keys[k])), float(v)) for k, v in zip(new, z))
        return np.array([self.known[(s, int(j))] for j in keys])


def joint_distances(joint_distance: Callable[[np.ndarray], np.ndarray] | None, T_world_object: np.ndarray) -> PathCosts:
    """``PathCosts`` of the joint distance (world poses [N,4,4] -> [N] rad from the arm's
    joints, inf: unreachable; None: 0 everywhere): the joints do not move within one
    synthesis, so it is asked from where the arm is only."""
    return PathCosts(None if joint_distance is None else lambda poses, _start: joint_distance(poses), T_world_object)


def option_set(
    points: np.ndarray, center: np.ndarray, direction: np.ndarray, cone_deg: float, r_lo: float, r_hi: float
) -> np.ndarray:
    """Eq. 8's W_Phi as a mask [N]: within the distance band and the cone about ``direction``."""
    rel = points - center
    r = np.linalg.norm(rel, axis=1)
    cos = (rel @ direction) / np.maximum(r, 1e-9)
    return (r >= r_lo) & (r <= r_hi) & (cos >= math.cos(math.radians(cone_deg)))


def option_points(
    voxel_centers: np.ndarray, center: np.ndarray, distance: float, r_band: tuple[float, float], cfg: ViewConfig
) -> np.ndarray:
    """[P,3] the positions the option set is drawn from (object frame, m), by
    ``cfg.options``: the map's ``voxel_centers`` [V,3] as they are, or directions
    ``cfg.sphere_deg`` apart on spheres about ``center`` of radius ``distance`` plus each
    of ``cfg.sphere_radii``, clipped to ``r_band`` (the same radius once)."""
    if cfg.options == "voxels":
        return voxel_centers
    if cfg.options != "sphere":
        raise ValueError(
            f"free-space synthesis takes ViewConfig.options 'voxels' or 'sphere', got {cfg.options!r} "
            "(the candidates are picked by pick_candidates)"
        )
    n = max(12, round(4 * math.pi / math.radians(cfg.sphere_deg) ** 2))
    dirs = fibonacci_sphere(n, 1.0, np.zeros(3))
    radii = np.unique(np.clip(distance + np.asarray(cfg.sphere_radii, float), *r_band))
    return (np.asarray(center, float) + radii[:, None, None] * dirs[None]).reshape(-1, 3)


@dataclass
class Viewpoint:
    """c2w [4,4] object frame; target: the region's name; terms: phi_Omega, W_kappa,
    W_varkappa, zeta (rad), score."""

    c2w: np.ndarray
    target: str
    terms: dict


def synthesize_views(
    state: MapState,
    targets: list[tuple[str, np.ndarray]],
    n_views: int,
    distance: float,
    taken: np.ndarray,
    T_world_object: np.ndarray,
    joint_distance: Callable[[np.ndarray], np.ndarray] | None,
    table_z: float,
    cfg: ViewConfig,
    r_band: tuple[float, float],
    blocked: np.ndarray | None = None,
    value: ViewValue | None = None,
) -> tuple[list[Viewpoint], list[str]]:
    """Up to ``n_views`` viewpoints for ``targets`` [(name, unit direction)] taken in turn.

    taken [T,3]: camera positions already used, planned or failed (object frame).
    blocked [B,3]: camera positions (object frame) the motion planner turned down from
    the arm's current joints; a voxel within 1 mm of one is not an option (IK can find a
    configuration for a view whose every path collides: asked again, it would fail again).
    value: a measure (``view_value``) that picks among a chunk's reachable voxels in
    place of phi_Omega (score = value / the chunk's largest x W_kappa x W_varkappa - lambda
    zeta); None: phi itself.
    Returns the viewpoints and notes on targets that got none.
    """
    points = option_points(state.map.centers(), state.center, distance, r_band, cfg)
    phi_omega = state.map.read("omega", points)
    up = T_world_object[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    z_world = points @ T_world_object[2, :3] + T_world_object[2, 3]
    above = z_world > table_z + cfg.min_camera_z
    kappa_p = np.linalg.norm(points - state.center, axis=1)
    wk = w_kappa(kappa_p, distance, cfg.lambda_kappa)
    taken = np.asarray(taken, float).reshape(-1, 3)
    if blocked is not None and len(blocked):
        above &= nearest_distance(points, blocked) > 1e-3
    out: list[Viewpoint] = []
    notes: list[str] = []
    zeta_of = joint_distances(joint_distance, T_world_object)

    for i in range(n_views):
        name, u = targets[i % len(targets)]
        picked = None
        d_near = nearest_distance(points, taken)
        fresh = d_near > cfg.repeat_m if cfg.repeat_m > 0 else np.ones(len(points), bool)
        for cone in (cfg.cone_deg, *cfg.cone_wide_deg):
            W_phi = option_set(points, state.center, u, cone, *r_band) & above & fresh
            if not W_phi.any():
                continue
            wm = w_density(d_near, cfg.kappa_m, cfg.lambda_m)
            phi = np.where(W_phi, phi_omega * wk * wm, -np.inf)
            # ties in phi (a flat map) go to the option closest to the direction
            align = (points - state.center) @ u / np.maximum(kappa_p, 1e-9)
            ranked = np.lexsort((-align, -phi))[: min(cfg.max_ik_checks, int(W_phi.sum()))]
            for lo in range(0, len(ranked), cfg.shortlist):  # best phi first, until a chunk holds a reachable one
                order = ranked[lo : lo + cfg.shortlist]
                poses = np.stack([look_at(points[j], state.center, up=up) for j in order])
                zeta = zeta_of(order, poses)
                score = phi[order] - cfg.path_lambda * zeta
                if np.isfinite(score).any():
                    rel = None
                    if value is not None:
                        ok = np.isfinite(score)
                        v = np.zeros(len(order))
                        v[ok] = value(poses[ok], np.stack([p.c2w for p in out]) if out else np.zeros((0, 4, 4)))
                        rel = v / max(float(v.max()), 1e-30)
                        score = np.where(ok, rel * wk[order] * wm[order] - cfg.path_lambda * zeta, -np.inf)
                    b = int(np.argmax(np.where(np.isfinite(score), score, -np.inf)))
                    j = order[b]
                    terms = (
                        {}
                        if rel is None
                        else {"measure": cfg.measure, "value": float(v[b]), "value_rel": float(rel[b])}
                    )
                    picked = Viewpoint(
                        poses[b],
                        name,
                        {
                            "phi_omega": float(phi_omega[j]),
                            "w_kappa": float(wk[j]),
                            "w_varkappa": float(wm[j]),
                            "zeta_rad": float(zeta[b]),
                            "score": float(score[b]),
                            "cone_deg": cone,
                            "kappa_p": float(kappa_p[j]),
                            **terms,
                        },
                    )
                    break
            if picked is not None:
                break
        if picked is None:
            fresh_note = f" that is not a view taken (within {1000 * cfg.repeat_m:.0f} mm)" if cfg.repeat_m > 0 else ""
            notes.append(
                f"no reachable viewpoint toward {name} within {max(cfg.cone_wide_deg, default=cfg.cone_deg):.0f} deg"
                + fresh_note
            )
            continue
        out.append(picked)
        taken = np.concatenate([taken, picked.c2w[None, :3, 3]])
    return out, notes


def pick_candidates(
    poses: np.ndarray,
    available: np.ndarray,
    n_views: int,
    taken: np.ndarray,
    T_world_object: np.ndarray,
    joint_distance: Callable[[np.ndarray], np.ndarray] | None,
    cfg: ViewConfig,
    value: ViewValue | None = None,
    phi_omega: np.ndarray | None = None,
    motion_time: Callable[[np.ndarray, np.ndarray | None], np.ndarray] | None = None,
) -> list[tuple[int, Viewpoint]]:
    """Up to ``n_views`` of the candidate views ``poses`` [M,4,4] (camera-to-world, object
    frame) whose ``available`` [M] is set, picked greedily (each pick counts as planned for
    the next), as (candidate index, viewpoint).

    Each pick: v = value(available poses, planned) (None: ``phi_omega`` [M], the map's
    Omega at the candidates, times W_varkappa against ``taken`` [T,3] and the picks), over
    its largest; the path cost is asked ``cfg.shortlist`` candidates at a time, best v
    first (each candidate once per start), and the pick is the best v minus the path cost
    of the first chunk that holds a reachable one (eq. 1). The path cost: with
    ``motion_time`` (``World.motion_time``), ``cfg.time_lambda`` per second of the robot's
    planned motion, from the previous pick for the later picks; otherwise
    ``cfg.candidate_lambda`` per rad of ``joint_distance`` from where the arm is.
    """
    avail = np.flatnonzero(available)
    taken = np.asarray(taken, float).reshape(-1, 3)
    by_time = motion_time is not None
    zeta_of = PathCosts(motion_time, T_world_object) if by_time else joint_distances(joint_distance, T_world_object)
    lam = cfg.time_lambda if by_time else cfg.candidate_lambda
    out: list[tuple[int, Viewpoint]] = []
    for _ in range(min(n_views, len(avail))):
        planned = np.stack([v.c2w for _, v in out]) if out else np.zeros((0, 4, 4))
        if value is not None:
            v = np.asarray(value(poses[avail], planned), float)
        else:
            d = nearest_distance(poses[avail, :3, 3], np.concatenate([taken, planned[:, :3, 3]]))
            v = np.asarray(phi_omega, float)[avail] * w_density(d, cfg.kappa_m, cfg.lambda_m)
        rel = v / max(float(v.max()), 1e-30)
        order = np.argsort(-rel, kind="stable")
        pick = None
        start = (out[-1][0], out[-1][1].c2w) if by_time and out else None  # the motion from the previous pick
        for lo in range(0, len(order), cfg.shortlist):  # best first, until a chunk holds a reachable one
            top = order[lo : lo + cfg.shortlist]
            zeta = zeta_of(avail[top], poses[avail[top]], start)
            ok = np.isfinite(zeta)  # inf: unreachable
            if ok.any():
                score = np.where(ok, rel[top] - lam * np.where(ok, zeta, 0.0), -np.inf)
                b = int(np.argmax(score))
                pick = (int(top[b]), float(zeta[b]), float(score[b]))
                break
        if pick is None:
            break
        j, z, sc = pick
        k = int(avail[j])
        cost = {"motion_s": z} if by_time else {"zeta_rad": z}
        terms = {"value": float(v[j]), "value_rel": float(rel[j]), **cost, "score": sc, "candidate": k}
        out.append((k, Viewpoint(poses[k], "candidates", terms)))
        avail = avail[avail != k]
    return out
