"""Rigid registration of new views to the model: point-to-plane ICP from several rotation
hypotheses, the best kept by a stated criterion.

After a manipulation the object may have turned by any amount (a knock-over is about a
quarter turn about a horizontal axis, then some spin on the table), so ICP, which only
converges from within some tens of degrees, is started from a family of orientations and
the fits are compared. Why our own scipy implementation and not Open3D: see
docs/perception.md (measured with ``benchmarks/registration.py``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import axis_angle, make_pose, principal_axes, rotation_about, rotation_angle, so3_exp


@dataclass(frozen=True)
class ICPConfig:
    """Distances in metres.

    coarse_points / coarse_iters: every hypothesis is first fitted on this many source
    points; the ``refine`` best are refitted on all points for ``iters`` iterations.
    max_dist_start -> max_dist_end: correspondence cut-off, shrinking geometrically over the
    iterations (trims the parts of the new views that the model has never seen).
    inlier_dist: a source point within this of the model is a geometric match; None: 1.5x
    the model's median point spacing (at least 2 mm).
    colour_tol: a geometric match whose mean absolute RGB difference from its model point
    is below this also matches in colour. So does one whose chromaticity (rgb / (r+g+b))
    differs by less than ``chroma_tol`` (mean absolute) with a brightness ratio within
    ``shading_ratio``: lights are fixed in the world, so a face that turned is shaded by a
    different factor but keeps its chromaticity under white light (measured:
    docs/perception.md; a half-turn of ``tall_box`` won on RGB alone). The selection
    criterion is the share of source points that match both ways (``fitness``): geometry
    alone cannot tell apart the symmetric poses of a box or a can, and parts the model has
    not yet seen match nothing in any pose. symmetry_partners: also refit the best fit
    turned by each of ``partner_turns_deg`` about each of ``partner_axes`` (model frame,
    through the model's centroid; None: its principal axes; ``axis_turns``), by default
    half a turn about each principal axis, so that the pose a near-symmetric shape
    confuses with it is among the alternatives (a finer set about one axis finds the roll
    of a mug whose only asymmetry is its handle: ``episode.manipulation``'s second look).
    normal_deg: with oriented normals on both sides (``register``'s ``src_normals`` and
    ``tgt_normals``), a source point corresponds to a model point only if their normals are
    within this angle: the outside of a cup's bottom, never seen before it turned, would
    otherwise be pulled onto the inside of its floor, one wall's thickness away, and slide
    the whole fit along the cup's axis (measured: docs/perception.md).
    """

    coarse_points: int = 800
    coarse_iters: int = 15
    refine: int = 4
    iters: int = 40
    max_dist_start: float = 0.03
    max_dist_end: float = 0.004
    inlier_dist: float | None = None
    colour_tol: float = 0.08
    chroma_tol: float = 0.02
    shading_ratio: float = 2.0
    normal_k: int = 12
    symmetry_partners: bool = True
    partner_turns_deg: tuple[float, ...] = (180.0,)
    partner_axes: tuple[tuple[float, float, float], ...] | None = None
    normal_deg: float = 60.0


@dataclass
class Fit:
    """One refined ICP fit. T [4,4] maps source points onto the target (model) frame.
    fitness: share of source points within ``inlier_dist`` of the model that match its
    colour (``colour_match``); geometric_fitness: share within ``inlier_dist``; rmse (m) and
    colour_error (median absolute RGB difference) over those; hypothesis: index of the
    start it came from; plausible: whether it agrees with the motion's prior."""

    T: np.ndarray
    fitness: float
    geometric_fitness: float
    rmse: float
    colour_error: float
    hypothesis: int
    plausible: bool

    def summary(self) -> dict:
        return {**asdict(self), "T": self.T.tolist()}


@dataclass
class RegistrationResult(Fit):
    """The chosen fit (``Fit``'s fields; fitness is the criterion that picked it among
    ``n_hypotheses`` starts) and how the choice was made: runner_up_fitness, the best fit at
    another pose (how clear the choice was); alternatives, every refined fit at a distinct
    pose, best first (the first is this one), for a check that can tell them apart better
    (``render_check``)."""

    n_hypotheses: int
    inlier_dist: float
    time_s: float
    runner_up_fitness: float
    alternatives: list[Fit] = field(default_factory=list)

    def summary(self) -> dict:
        d = super().summary()
        d["alternatives"] = [a.summary() for a in self.alternatives]
        return d

    def choose(self, i: int) -> RegistrationResult:
        """This registration with ``alternatives[i]`` as the chosen fit (the others, in
        their order, as its alternatives); the runner-up fitness is then the best other
        pose's."""
        a = self.alternatives[i]
        rest = [b for j, b in enumerate(self.alternatives) if j != i]
        others = [b.fitness for b in rest if not _same_pose(b.T, a.T)]
        return replace(
            self,
            **{k: getattr(a, k) for k in Fit.__dataclass_fields__},
            runner_up_fitness=max(others, default=0.0),
            alternatives=[a, *rest],
        )


def estimate_normals(points: np.ndarray, k: int = 12, tree: cKDTree | None = None) -> np.ndarray:
    """Unit normals [N,3] from the smallest principal axis of each point's k neighbours
    (unoriented: point-to-plane residuals do not need a sign)."""
    tree = tree or cKDTree(points)
    k = min(k, len(points))
    _, idx = tree.query(points, k=k)
    nb = points[idx] - points[idx].mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vec = np.linalg.eigh(cov)
    return vec[:, :, 0]


def oriented_normals(points: np.ndarray, eyes: np.ndarray, k: int = 12, tree: cKDTree | None = None) -> np.ndarray:
    """Unit normals [N,3] of ``points`` [N,3] (``estimate_normals``) turned towards the
    camera centre ``eyes`` [N,3] each point was seen from: a surface is seen from its
    outside, so they point out of the object."""
    n = estimate_normals(points, k, tree)
    n[np.einsum("ij,ij->i", eyes - points, n) < 0] *= -1.0
    return n


def _compatible(
    src_normals: np.ndarray, tgt_normals: np.ndarray, R: np.ndarray, j: np.ndarray, min_cos: float
) -> np.ndarray:
    """[n] bool: do the source normals [n,3], turned by R [3,3], face the same way (within
    ``min_cos``) as the target normals they correspond to (rows ``j``)?"""
    return np.einsum("ij,ij->i", src_normals @ R.T, tgt_normals[j]) > min_cos


def icp_point_to_plane(
    src: np.ndarray,
    tgt: np.ndarray,
    tgt_normals: np.ndarray,
    T0: np.ndarray,
    iters: int,
    max_dist: tuple[float, float],
    tree: cKDTree | None = None,
    src_normals: np.ndarray | None = None,
    min_cos: float = 0.5,
) -> np.ndarray:
    """Point-to-plane ICP (Gauss-Newton on sum ((R p + t - q) . n)^2 over correspondences
    closer than the cut-off). With ``src_normals`` [n,3] (oriented, as ``tgt_normals``
    then are), a correspondence also needs the two normals within ``min_cos`` (cosine).
    Returns the refined T [4,4] (source -> target)."""
    tree = tree or cKDTree(tgt)
    T = T0.copy()
    for it in range(iters):
        cut = max_dist[0] * (max_dist[1] / max_dist[0]) ** (it / max(iters - 1, 1))
        p = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, distance_upper_bound=cut)
        ok = np.isfinite(d)
        if src_normals is not None:
            ok[ok] &= _compatible(src_normals[ok], tgt_normals, T[:3, :3], j[ok], min_cos)
        if ok.sum() < 6:
            break
        p, q, n = p[ok], tgt[j[ok]], tgt_normals[j[ok]]
        r = np.einsum("ij,ij->i", p - q, n)
        J = np.concatenate([np.cross(p, n), n], 1)  # d r / d (w, t) for a left update
        x = np.linalg.lstsq(J.T @ J + 1e-9 * np.eye(6), -J.T @ r, rcond=None)[0]
        dT = make_pose(so3_exp(x[:3]), x[3:])
        T = dT @ T
        if np.linalg.norm(x) < 1e-7:
            break
    return T


def topple_hypotheses(n_azimuth: int = 8, n_roll: int = 12) -> np.ndarray:
    """Rotations [M,3,3] (source -> target, z up) that cover the ways a rigid object can come
    to rest after a push or a knock-over: upright or upside down with any spin about the
    vertical (``n_azimuth`` steps), and lying on a side (a quarter turn about a horizontal
    axis) with the fall direction at ``n_azimuth`` azimuths and ``n_roll`` rolls about the
    object's own axis. The identity comes first.

    The roll is stepped finely (30°) because ICP corrects the roll of a nearly
    revolution-symmetric body lying down only from a close start (its geometry barely
    changes as it rolls), and the colour criterion can only pick among the starts: with 4
    rolls a fallen `glue_2` registered 29 mm / 24° off (measured; "Registration
    engines")."""
    az = [2 * math.pi * i / n_azimuth for i in range(n_azimuth)]
    out = [axis_angle((0, 0, 1), a) for a in az]
    out += [axis_angle((0, 0, 1), a) @ axis_angle((1, 0, 0), math.pi) for a in az]
    for a in az:
        for r in range(n_roll):
            # object z axis turned to horizontal (towards azimuth a), rolled about itself
            out.append(
                axis_angle((0, 0, 1), a)
                @ axis_angle((0, 1, 0), math.pi / 2)
                @ axis_angle((0, 0, 1), 2 * math.pi * r / n_roll)
            )
    # a motion maps model (target) points to the new (source) ones: the registration
    # rotation source -> target is its inverse
    return np.stack([R.T for R in out])


def axis_turns(points: np.ndarray, angles_deg=(180.0,), axes=None) -> list[np.ndarray]:
    """[4,4] turns by each of ``angles_deg`` about each of ``axes`` (directions [3], the
    frame of ``points``; None: the principal axes of ``points`` [N,3]) through the
    points' centroid, axis by axis, each angle in turn. Half-turns about the principal
    axes (the default) are the symmetries of a box, and of a cylinder or a flattened
    bottle up to a spin about its axis."""
    c, principal = principal_axes(points)
    dirs = [principal[:, k] for k in range(3)] if axes is None else [np.asarray(a, np.float64) for a in axes]
    return [rotation_about(d, math.radians(a), c) for d in dirs for a in angles_deg]


def colour_match(a: np.ndarray, b: np.ndarray, cfg: ICPConfig) -> np.ndarray:
    """[N] bool: do colours a [N,3] and b [N,3] (0..1) match, by RGB or up to shading
    (``ICPConfig``)?"""
    match = np.abs(a - b).mean(1) < cfg.colour_tol
    # (dark colours have noisy chromaticity, but within the ratio they match by RGB anyway)
    sa, sb = np.maximum(a.sum(1), 1e-9), np.maximum(b.sum(1), 1e-9)
    chroma = np.abs(a / sa[:, None] - b / sb[:, None]).mean(1)
    return match | ((chroma < cfg.chroma_tol) & (np.maximum(sa / sb, sb / sa) <= cfg.shading_ratio))


def _score(
    src: np.ndarray,
    src_col: np.ndarray,
    tgt_col: np.ndarray,
    tree: cKDTree,
    T: np.ndarray,
    inlier: float,
    cfg: ICPConfig,
    normals: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, float, float, float]:
    """(fitness, geometric fitness, rmse m, median RGB error) of the fit T; with oriented
    ``normals`` (source [n,3], target [M,3]) a match also needs them to agree."""
    p = src @ T[:3, :3].T + T[:3, 3]
    d, j = tree.query(p, distance_upper_bound=inlier)
    ok = np.isfinite(d)
    if normals is not None:
        ok[ok] &= _compatible(normals[0][ok], normals[1], T[:3, :3], j[ok], math.cos(math.radians(cfg.normal_deg)))
    if not ok.any():
        return 0.0, 0.0, float("inf"), 1.0
    a, b = src_col[ok], tgt_col[j[ok]]
    return (
        float(colour_match(a, b, cfg).sum() / len(src)),
        float(ok.mean()),
        float(np.sqrt(np.mean(d[ok] ** 2))),
        float(np.median(np.abs(a - b).mean(1))),
    )


def _scipy_icp(tgt: np.ndarray, normals: np.ndarray, tree: cKDTree, min_cos: float = 0.5) -> ICP:
    return lambda src, T0, iters, cut, src_normals=None: icp_point_to_plane(
        src, tgt, normals, T0, iters, cut, tree, src_normals, min_cos
    )


def _same_pose(A: np.ndarray, B: np.ndarray) -> bool:
    """Within 5 degrees and 5 mm: fits from different starts that reached one pose."""
    return rotation_angle(A[:3, :3], B[:3, :3]) < math.radians(5) and float(np.linalg.norm(A[:3, 3] - B[:3, 3])) < 0.005


def _plausible(
    T: np.ndarray, expected_up: np.ndarray | None, max_deg: float, expected_rotation: np.ndarray | None = None
) -> bool:
    """Whether the fit puts the model's up axis (z) within ``max_deg`` of ``expected_up``
    (source frame: T maps source to model, so that axis is T's third row) and, when
    ``expected_rotation`` [3,3] (source to model) is given, turns by less than ``max_deg``
    away from it."""
    if expected_rotation is not None and rotation_angle(T[:3, :3], expected_rotation) > math.radians(max_deg):
        return False
    if expected_up is None:
        return True
    u = T[2, :3] / np.linalg.norm(T[2, :3])
    e = np.asarray(expected_up, dtype=np.float64)
    return float(u @ e / np.linalg.norm(e)) >= math.cos(math.radians(max_deg))


ICP = Callable[..., np.ndarray]
"""An ICP engine: (source points [n,3], start T [4,4], iterations, (first, last) cut-off m
[, source normals [n,3], oriented, given only when ``register`` has them]) -> T."""


def _search(src, src_col, tgt, tgt_col, tree, hyps, fit, pairs, normals, inlier, cfg, seed, plausible) -> list[tuple]:
    """``register``'s search: every hypothesis fitted coarsely on a subsample, the
    ``cfg.refine`` best distinct ones refitted on all points; [(hypothesis, T, *score)]."""
    rng = np.random.default_rng(seed)
    pick = rng.permutation(len(src))[: cfg.coarse_points]
    sub, sub_col = src[pick], src_col[pick]
    sub_pairs = None if pairs is None else (pairs[0][pick], normals)
    # the engine gets source normals only when they are oriented (other engines take none)
    n_sub = {} if pairs is None else {"src_normals": pairs[0][pick]}
    n_all = {} if pairs is None else {"src_normals": pairs[0]}
    cs, ct = src.mean(0), tgt.mean(0)
    coarse = []
    for h, R in enumerate(hyps):
        T = fit(sub, make_pose(R, ct - R @ cs), cfg.coarse_iters, (cfg.max_dist_start, cfg.max_dist_end * 2), **n_sub)
        coarse.append((-_score(sub, sub_col, tgt_col, tree, T, inlier * 2, cfg, sub_pairs)[0], h, T))
    coarse.sort(key=lambda x: (not plausible(x[2]), x[0], x[1]))
    distinct: list[tuple[float, int, np.ndarray]] = []  # hypotheses that converged to the same pose count once
    for c in coarse:
        if not any(_same_pose(c[2], d[2]) for d in distinct):
            distinct.append(c)
        if len(distinct) == cfg.refine:
            break
    best = []
    for _, h, T in distinct:
        T = fit(src, T, cfg.iters, (cfg.max_dist_start / 3, cfg.max_dist_end), **n_all)
        best.append((h, T, *_score(src, src_col, tgt_col, tree, T, inlier, cfg, pairs)))
    return best


def register(
    src: np.ndarray,
    src_col: np.ndarray,
    tgt: np.ndarray,
    tgt_col: np.ndarray,
    hypotheses: np.ndarray | None = None,
    cfg: ICPConfig | None = None,
    seed: int = 0,
    expected_up: np.ndarray | None = None,
    prior_deg: float = 60.0,
    icp: Callable[..., ICP] | None = None,
    expected_rotation: np.ndarray | None = None,
    src_normals: np.ndarray | None = None,
    tgt_normals: np.ndarray | None = None,
    roll_free: bool = False,
    start: RegistrationResult | None = None,
) -> RegistrationResult:
    """Register source points [N,3] (new views, e.g. world frame) with colours [N,3] to the
    target model points [M,3] with colours [M,3].

    Each rotation hypothesis R is applied about the source centroid and the centroids are
    aligned; point-to-plane ICP refines it (coarse on a subsample, the ``refine`` best
    distinct fits again on all points); the fit with the highest ``fitness`` (geometry and
    colour both match) wins, so that symmetric poses are told apart by texture.

    ``expected_up``: where the robot expects the model's up axis to point now (source
    frame; after a knock-over, along the push). Fits within ``prior_deg`` of it are
    preferred, at both stages; if none is, all compete. This settles the half-turn
    ambiguity of objects whose texture does not (a bottle that fell away from the pusher
    cannot have its top towards it). ``expected_rotation`` [3,3] (source to model): the
    whole rotation the motion should have left, when the robot knows it (an object it
    carried in its hand and turned); it joins the hypotheses and, like ``expected_up``,
    makes fits within ``prior_deg`` of it preferred. ``roll_free``: the object may have
    turned about its up axis since the motion left it (a reorientation lets go of it on
    the table, and a round body laid on its side rolls: Table I's `blue_cup` ended 35 deg
    and more from the planned rotation with its axis within 8 deg of the planned one), so
    ``expected_rotation`` only joins the hypotheses and the fits are judged by
    ``expected_up`` alone.

    ``src_normals`` [N,3] and ``tgt_normals`` [M,3]: oriented normals (``oriented_normals``)
    of both clouds; with them a correspondence and a match need the normals to agree
    (``ICPConfig.normal_deg``). Without them normals are estimated, unoriented, and only
    distance and colour count.

    ``icp(tgt, tgt_normals, tree)`` builds the ICP engine for a model (default: our
    point-to-plane ``icp_point_to_plane``); ``benchmarks/registration.py`` swaps in
    Open3D's to compare engines under the same hypotheses and selection.

    ``start``: a registration of the same points to go on from: its fits are kept (scored
    again) instead of searching the hypotheses, and only the partners of its chosen fit
    (the first) are fitted (a second look with other ``partner_turns_deg``).
    """
    cfg = cfg or ICPConfig()
    t0 = time.perf_counter()
    if len(src) < 20 or len(tgt) < 20:
        raise ValueError(
            f"registration needs at least 20 points on each side, got {len(src)} new and {len(tgt)} model points"
        )
    hyps = topple_hypotheses() if hypotheses is None else np.asarray(hypotheses)
    if expected_rotation is not None:
        hyps = np.concatenate([np.asarray(expected_rotation, dtype=np.float64)[None], hyps])
    plausible = lambda T: _plausible(T, expected_up, prior_deg, None if roll_free else expected_rotation)
    tree = cKDTree(tgt)
    oriented = src_normals is not None and tgt_normals is not None
    normals = np.asarray(tgt_normals, np.float64) if oriented else estimate_normals(tgt, cfg.normal_k, tree)
    pairs = (np.asarray(src_normals, np.float64), normals) if oriented else None
    if cfg.inlier_dist is None:
        spacing = float(np.median(tree.query(tgt[:: max(1, len(tgt) // 2000)], k=2)[0][:, 1]))
        inlier = max(1.5 * spacing, 0.002)
    else:
        inlier = cfg.inlier_dist
    min_cos = math.cos(math.radians(cfg.normal_deg))
    fit = icp(tgt, normals, tree) if icp is not None else _scipy_icp(tgt, normals, tree, min_cos)
    n_all = {} if pairs is None else {"src_normals": pairs[0]}
    if start is None:
        best = _search(src, src_col, tgt, tgt_col, tree, hyps, fit, pairs, normals, inlier, cfg, seed, plausible)
    else:
        best = [
            (f.hypothesis, f.T, *_score(src, src_col, tgt_col, tree, f.T, inlier, cfg, pairs))
            for f in start.alternatives
        ]
    rank = lambda x: (not plausible(x[1]), -x[2], x[0])  # prior first, then fitness
    if cfg.symmetry_partners and best:
        # turns of the best fit (the one ``start`` chose, if given): the poses a
        # near-symmetric shape cannot tell from it, which only appearance can (``render_check``)
        top = min(best, key=rank) if start is None else best[0]
        for F in axis_turns(tgt, cfg.partner_turns_deg, cfg.partner_axes):
            T = fit(src, F @ top[1], cfg.iters, (cfg.max_dist_start / 3, cfg.max_dist_end), **n_all)
            best.append((top[0], T, *_score(src, src_col, tgt_col, tree, T, inlier, cfg, pairs)))
    best.sort(key=rank)
    alternatives: list[Fit] = []  # refits from different starts may meet at one pose: keep each pose once
    for h, T, f, geo, rmse, col in best:
        if not any(_same_pose(T, a.T) for a in alternatives):
            alternatives.append(Fit(T, f, geo, rmse, col, int(h), plausible(T)))
    a = alternatives[0]
    return RegistrationResult(
        **{k: getattr(a, k) for k in Fit.__dataclass_fields__},
        n_hypotheses=len(hyps) if start is None else start.n_hypotheses,
        inlier_dist=inlier,
        time_s=time.perf_counter() - t0,
        runner_up_fitness=float(alternatives[1].fitness) if len(alternatives) > 1 else 0.0,
        alternatives=alternatives,
    )
