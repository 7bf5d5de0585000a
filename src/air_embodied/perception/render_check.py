"""Checking a registration against the model: render the model at a hypothesised pose into
the views the camera just took and compare with what it saw.

ICP's fitness compares points with points; it cannot tell apart the poses of a shape that
looks the same after a half-turn (a flattened bottle, a box), and a fit that converged on a
fraction of the object can still score well on that fraction. The splat model knows the
texture and the silhouette: rendered at the right pose into a new view it covers the
observed object pixels with the right depth and the right pattern; at a wrong one it does
not. The check is a pure function of captures and a renderer, so it knows nothing of how
the model is stored (``render`` is any ``c2w -> (rgb, depth, alpha)``).

One number, ``score``: the share of the object's pixels (observed mask united with the
rendered silhouette, over all views) where the model's depth agrees with the measured one
*and* the colour agrees up to shading (``colour_match``: the world's lights are fixed, so a
face that turned is lit differently but keeps its chromaticity) *and*, where both images
are textured, the local pattern agrees (zero-mean normalised cross-correlation in a small
window, which no brightness gain changes). docs/perception.md states the thresholds and
how they were measured.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy.ndimage import uniform_filter
from scipy.spatial.transform import Rotation

from ..geometry import principal_axes, rotation_about
from .object import RGBD
from .registration import Fit, ICPConfig, RegistrationResult, colour_match

Renderer = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""(c2w [4,4] (OpenCV, the model's frame), R_world [3,3] (the object-to-world rotation of the
pose the model is rendered in, for a model with world shading; others ignore it)) -> (rgb
[H,W,3] in [0,1], depth [H,W] m, alpha [H,W])."""


@dataclass(frozen=True)
class RenderCheckConfig:
    """depth_tol: m (or ``depth_rel`` of the measured depth, whichever is larger) within
    which the model's expected depth agrees with the camera's; alpha_min: rendered opacity
    above which a pixel is inside the model's silhouette; colour_tol / chroma_tol /
    shading_ratio: as ``ICPConfig`` (colour up to shading); ncc_window: side of the
    cross-correlation window, px; texture_std: local grey standard deviation above which a
    window counts as textured (in both images) and its pattern is compared; ncc_min: the
    correlation a textured pixel needs."""

    depth_tol: float = 0.006
    depth_rel: float = 0.02
    alpha_min: float = 0.5
    colour_tol: float = 0.08
    chroma_tol: float = 0.03
    shading_ratio: float = 2.0
    ncc_window: int = 5
    texture_std: float = 0.03
    ncc_min: float = 0.3


@dataclass
class RenderAgreement:
    """How well the model rendered at one pose explains the captures (all shares over the
    union of observed and rendered object pixels, summed over the views): score (depth,
    colour and pattern agree), depth_share (depth agrees), silhouette_iou, colour_share
    (colour agrees, among the depth-agreeing pixels), ncc (mean cross-correlation over the
    textured depth-agreeing pixels; None: none textured), pixels (the union's size)."""

    score: float
    depth_share: float
    silhouette_iou: float
    colour_share: float
    ncc: float | None
    pixels: int

    def summary(self) -> dict:
        return asdict(self)


def _colour_match(a: np.ndarray, b: np.ndarray, cfg: RenderCheckConfig) -> np.ndarray:
    return colour_match(
        a, b, ICPConfig(colour_tol=cfg.colour_tol, chroma_tol=cfg.chroma_tol, shading_ratio=cfg.shading_ratio)
    )


def local_ncc(
    a: np.ndarray, b: np.ndarray, weight: np.ndarray, window: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted local statistics of two grey images a, b [H,W] over ``window``-px squares
    where ``weight`` [H,W] bool holds: (ncc [H,W], std_a [H,W], std_b [H,W]); 0 where the
    window holds fewer than a quarter of its pixels."""
    w = weight.astype(np.float64)
    n = uniform_filter(w, window, mode="constant")
    ok = n > 0.25
    safe = np.where(ok, n, 1.0)
    mean = lambda x: uniform_filter(w * x, window, mode="constant") / safe
    ma, mb = mean(a), mean(b)
    va = np.maximum(mean(a * a) - ma**2, 0.0)
    vb = np.maximum(mean(b * b) - mb**2, 0.0)
    cov = mean(a * b) - ma * mb
    ncc = np.where(ok, cov / np.sqrt(va * vb + 1e-12), 0.0)
    return ncc, np.where(ok, np.sqrt(va), 0.0), np.where(ok, np.sqrt(vb), 0.0)


@dataclass
class PoseMaps:
    """One frame as the model rendered at one pose predicts it, pixel by pixel (all
    [H,W]): ``silhouette`` (rendered opacity above ``alpha_min``), ``depth`` (m, rendered),
    ``rgb`` ([H,W,3], rendered) and ``explained`` (the prediction agrees with the capture:
    the object is rendered and seen with depth, colour and pattern agreeing, or it is
    neither rendered nor seen)."""

    silhouette: np.ndarray
    depth: np.ndarray
    rgb: np.ndarray
    explained: np.ndarray


def _frame(
    f: RGBD, T: np.ndarray, R_world: np.ndarray, render: Renderer, cfg: RenderCheckConfig
) -> tuple[PoseMaps, dict[str, float]]:
    """``PoseMaps`` of frame ``f`` at the pose T [4,4] (frames -> model) and its counts
    toward ``RenderAgreement`` (union, inter, depth_ok, colour, agree, ncc_sum, ncc_n)."""
    rgb, depth, alpha = render(T @ f.c2w, R_world)
    obs = np.asarray(f.mask, bool) & (f.depth > 0)
    ren = (alpha > cfg.alpha_min) & (depth > 0)
    both = obs & ren
    tol = np.maximum(cfg.depth_tol, cfg.depth_rel * f.depth)
    dok = both & (np.abs(depth - f.depth) < tol)
    seen, model = np.asarray(f.rgb, np.float64), np.asarray(rgb, np.float64)
    col = np.zeros_like(dok)
    col[dok] = _colour_match(seen[dok], model[dok], cfg)
    ncc, sa, sb = local_ncc(seen.mean(-1), model.mean(-1), dok, cfg.ncc_window)
    textured = dok & (sa > cfg.texture_std) & (sb > cfg.texture_std)
    good = col & (~textured | (ncc > cfg.ncc_min))
    counts = {
        "union": int((obs | ren).sum()),
        "inter": int(both.sum()),
        "depth_ok": int(dok.sum()),
        "colour": int(col.sum()),
        "agree": int(good.sum()),
        "ncc_sum": float(ncc[textured].sum()),
        "ncc_n": int(textured.sum()),
    }
    return PoseMaps(ren, depth, model, good | (~obs & ~ren & (f.depth > 0))), counts


def pose_maps(
    frames: list[RGBD], T: np.ndarray, render: Renderer, cfg: RenderCheckConfig | None = None
) -> tuple[RenderAgreement, list[PoseMaps]]:
    """``render_agreement`` and, for each frame, its ``PoseMaps`` (for ``contrast``)."""
    cfg = cfg or RenderCheckConfig()
    T = np.asarray(T, np.float64)
    R_world = T[:3, :3].T
    total: dict[str, float] = {}
    maps = []
    for f in frames:
        m, counts = _frame(f, T, R_world, render, cfg)
        maps.append(m)
        if counts["union"]:
            for k, v in counts.items():
                total[k] = total.get(k, 0) + v
    union = int(total.get("union", 0))
    if union == 0:
        return RenderAgreement(0.0, 0.0, 0.0, 0.0, None, 0), maps
    agreement = RenderAgreement(
        score=total["agree"] / union,
        depth_share=total["depth_ok"] / union,
        silhouette_iou=total["inter"] / union,
        colour_share=total["colour"] / max(total["depth_ok"], 1),
        ncc=total["ncc_sum"] / total["ncc_n"] if total["ncc_n"] else None,
        pixels=union,
    )
    return agreement, maps


def render_agreement(
    frames: list[RGBD], T: np.ndarray, render: Renderer, cfg: RenderCheckConfig | None = None
) -> RenderAgreement:
    """Render the model at the pose T [4,4] (maps the frames' frame, e.g. the world, onto
    the model's frame: a camera at c2w sits at ``T @ c2w`` in the model) into every frame
    and compare with the capture over the object's pixels (``RenderAgreement``). The model
    is shaded as the world's lights would light it at that pose (object-to-world rotation
    T's inverse, the frames being world ones)."""
    return pose_maps(frames, T, render, cfg)[0]


@dataclass(frozen=True)
class Contrast:
    """Two poses compared where they predict differently: ``share`` (of the pixels either
    pose renders as the object, over all frames, where the two predictions differ) and
    ``explained`` (the share of those pixels the first pose explains; 0 when there are
    none) and ``lead`` (that share minus the second pose's, in [-1, 1])."""

    share: float
    explained: float
    lead: float


def contrast(
    a: list[PoseMaps], b: list[PoseMaps], frames: list[RGBD], cfg: RenderCheckConfig | None = None
) -> Contrast:
    """Where the model at pose a and at pose b (``PoseMaps`` of the same ``frames``) predict
    differently: one renders the object and the other not, or both do and their depths
    are apart by more than the depth tolerance or their colours do not match up to
    shading; pixels without a measured depth are left out. The whole-image score of a
    pose is dominated by the pixels every nearby pose explains alike (the round body of a
    mug turned about its axis); only the pixels where the poses differ (its handle) can
    tell them apart."""
    cfg = cfg or RenderCheckConfig()
    differ_n = either_n = first = second = 0
    for f, pa, pb in zip(frames, a, b):
        either = pa.silhouette | pb.silhouette
        both = pa.silhouette & pb.silhouette
        tol = np.maximum(cfg.depth_tol, cfg.depth_rel * np.maximum(pa.depth, pb.depth))
        differ = pa.silhouette != pb.silhouette
        differ |= both & (np.abs(pa.depth - pb.depth) > tol)
        alike = both & ~differ
        alike[alike] = _colour_match(pa.rgb[alike], pb.rgb[alike], cfg)
        differ |= both & ~alike
        differ &= f.depth > 0
        either_n += int(either.sum())
        differ_n += int(differ.sum())
        first += int(pa.explained[differ].sum())
        second += int(pb.explained[differ].sum())
    if differ_n == 0:
        return Contrast(0.0, 0.0, 0.0)
    return Contrast(differ_n / max(either_n, 1), first / differ_n, (first - second) / differ_n)


@dataclass(frozen=True)
class AcceptPolicy:
    """When a registration is trusted enough to merge the new views into the model:
    ``min_score`` (the chosen fit's ``RenderAgreement.score``), ``min_margin`` (its lead
    over the best fit at another pose: a near-tie between two poses is a guess),
    ``min_contrast`` (when the fits are judged by ``contrast`` too: a fit within
    ``min_margin`` of the best is told apart from it where the two predict differently,
    by at least this lead) and ``min_fitness`` (ICP's fitness of the chosen fit). Values
    measured: docs/perception.md."""

    min_score: float = 0.55
    min_margin: float = 0.1
    min_contrast: float = 0.2
    min_fitness: float = 0.3


@dataclass
class Verdict:
    """The render check of a registration: accepted or not and why, the chosen
    alternative (an index into the alternatives judged; 0 once ``check_registration`` has
    put the chosen first), its score and lead, every alternative's ``RenderAgreement`` in
    that order, ``tie`` (refused only because another pose explains nearly as much) and,
    when the fits were judged by ``contrast``, the chosen one's with each fit within the
    margin (``{"rival": index, "share", "explained", "lead"}``)."""

    accepted: bool
    reason: str
    chosen: int
    score: float
    margin: float
    fitness: float
    agreements: list[RenderAgreement]
    time_s: float = 0.0  # the check's own time (renders and refinement)
    # class defaults, so that verdicts journalled before these fields load
    tie: bool = False
    contrasts: tuple[dict, ...] = ()

    def summary(self) -> dict:
        return {
            **{k: v for k, v in asdict(self).items() if k not in ("agreements", "contrasts")},
            "contrasts": [dict(c) for c in self.contrasts],
            "agreements": [a.summary() for a in self.agreements],
        }


def _told_apart(
    group: list[int], contrasts: Callable[[int, int], Contrast], min_contrast: float
) -> tuple[int | None, list[dict]]:
    """The fit of ``group`` (indices, best score first) that every other one loses to by
    at least ``min_contrast`` where the two predict differently (at most one can: the
    lead is antisymmetric), or None; and the contrasts of the fit returned (else of the
    first) with the others."""
    first: list[dict] = []
    for i in group:
        looked = []
        for j in group:
            if j == i:
                continue
            c = contrasts(i, j)
            looked.append({"rival": j, "share": c.share, "explained": c.explained, "lead": c.lead})
            if c.lead < min_contrast:
                break
        else:
            return i, looked
        first = first or looked
    return None, first


def judge(
    plausible: list[bool],
    fitness: list[float],
    agreements: list[RenderAgreement],
    policy: AcceptPolicy | None = None,
    contrasts: Callable[[int, int], Contrast] | None = None,
) -> Verdict:
    """The verdict on a registration's alternatives (as many of each argument): the best is
    the highest ``score`` among those that agree with the motion's prior (all, if none
    does); its lead is over the best other alternative *of the same standing* (a pose the
    prior rules out, a box stood on its head after a fall along the push, is no rival).

    ``contrasts(i, j)`` (the ``contrast`` of alternatives i and j; None: the scores alone
    decide) settles a near-tie: of the fits within ``min_margin`` of the best (same
    standing), the one that leads every other by ``min_contrast`` where the two predict
    differently is chosen; if none does, the fit is still a guess. Only ask it when the
    alternatives include the poses the shape confuses (``ICPConfig.partner_turns_deg``):
    a fit that beats every pose offered can still be wrong if the right one was not."""
    policy = policy or AcceptPolicy()
    order = sorted(range(len(agreements)), key=lambda i: (not plausible[i], -agreements[i].score, i))
    best = order[0]
    same = [i for i in order[1:] if plausible[i] == plausible[best]]
    close = [i for i in same if agreements[best].score - agreements[i].score < policy.min_margin]
    looked: list[dict] = []
    settled = False
    if close and contrasts is not None:
        winner, looked = _told_apart([best, *close], contrasts, policy.min_contrast)
        if winner is not None:
            best, settled = winner, True
            same = [i for i in order if i != best and plausible[i] == plausible[best]]
    score = agreements[best].score
    runner = max((agreements[i].score for i in same), default=0.0)
    margin = score - runner
    why = []
    if fitness[best] < policy.min_fitness:
        why.append(f"ICP fitness {fitness[best]:.2f} < {policy.min_fitness:.2f}")
    if score < policy.min_score:
        why.append(
            f"the model rendered at the fit explains {score:.0%} of the object's pixels < {policy.min_score:.0%}"
        )
    tie = bool(close) and not settled
    if tie:
        told = (
            ""
            if contrasts is None
            else f"; where they differ it leads by {min(c['lead'] for c in looked):+.2f} < {policy.min_contrast:.2f}"
        )
        why.append(
            f"another pose explains nearly as much ({runner:.0%} against {score:.0%}; lead {margin:.2f} < "
            f"{policy.min_margin:.2f}{told})"
        )
    ok = not why
    reason = f"render check {score:.0%} (lead {margin:.2f}), fitness {fitness[best]:.2f}" if ok else "; ".join(why)
    if ok and settled:
        reason += (
            f"; the {len(looked)} pose(s) within {policy.min_margin:.2f} told apart where they differ "
            f"(lead >= {min(c['lead'] for c in looked):+.2f})"
        )
    return Verdict(
        ok, reason, best, score, margin, fitness[best], agreements, tie=tie and len(why) == 1, contrasts=tuple(looked)
    )


def tie_axis(reg: RegistrationResult, verdict: Verdict, policy: AcceptPolicy | None = None) -> np.ndarray | None:
    """The axis [3] (unit, the model's frame) of the turn from ``reg``'s chosen fit to the
    best other fit of the same standing within ``min_margin`` of it (``verdict`` from
    ``check_registration``, so in ``reg``'s order, chosen first): the axis about which the
    shape confuses its poses, e.g. a mug's own. None without such a fit."""
    policy = policy or AcceptPolicy()
    alts, ags = reg.alternatives, verdict.agreements
    if len(alts) < 2 or len(ags) != len(alts):
        return None
    close = [
        j
        for j in range(1, len(alts))
        if alts[j].plausible == alts[0].plausible and ags[0].score - ags[j].score < policy.min_margin
    ]
    if not close:
        return None
    j = max(close, key=lambda k: ags[k].score)
    # model -> model: where fit j places the model, as the chosen fit sees it
    rotvec = Rotation.from_matrix(alts[0].T[:3, :3] @ alts[j].T[:3, :3].T).as_rotvec()
    n = float(np.linalg.norm(rotvec))
    return rotvec / n if n > 1e-9 else None


def _circle(xy: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle through 2D points [n,2] (Kasa's algebraic fit): (centre [2],
    radius, coefficient of variation of the points' distances from the centre)."""
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(A, (xy**2).sum(1), rcond=None)
    centre = sol[:2]
    r = np.linalg.norm(xy - centre, axis=1)
    R = float(r.mean())
    return centre, R, float(r.std() / max(R, 1e-9))


def revolution_axis(points: np.ndarray, max_cv: float = 0.05, slices: int = 8) -> tuple[np.ndarray, np.ndarray] | None:
    """(axis direction [3] unit, a point on it [3]), model frame, about which ``points``
    [N,3] are nearly a body of revolution, or None. Each principal axis is tried: in each
    of ``slices`` slices along it a circle is fitted to the points as seen along the axis,
    and the body is round about it if the median coefficient of variation of the points'
    distances from the circles' centres is below ``max_cv`` (measured on observed clouds
    at 64 px: 1% for `can`, 13% for `tall_box`). The roundest axis wins. An observed
    cloud covers one side more than the other, so its centroid is off the axis: the
    circles' centres locate it."""
    c, vec = principal_axes(points)
    q = points - c
    best = None
    for k in range(3):
        a, u, v = vec[:, k], vec[:, (k + 1) % 3], vec[:, (k + 2) % 3]
        t = q @ a
        edges = np.quantile(t, np.linspace(0, 1, slices + 1))
        fits = [
            _circle(np.column_stack([q[m] @ u, q[m] @ v]))
            for lo, hi in zip(edges[:-1], edges[1:])
            if (m := (t >= lo) & (t <= hi)).sum() >= 20
        ]
        if not fits:
            continue
        cv = float(np.median([f[2] for f in fits]))
        if cv < max_cv and (best is None or cv < best[0]):
            centre = np.median([f[0] for f in fits], axis=0)
            best = (cv, a, c + centre[0] * u + centre[1] * v)
    return None if best is None else (best[1], best[2])


def refine_by_render(
    frames: list[RGBD],
    T: np.ndarray,
    start: RenderAgreement,
    render: Renderer,
    model_points: np.ndarray,
    steps_deg=(16.0, 8.0, 4.0, 2.0),
    min_gain: float = 0.03,
    cfg: RenderCheckConfig | None = None,
) -> tuple[np.ndarray, RenderAgreement]:
    """The roll that geometry leaves free, found by texture: for a model that is nearly a
    body of revolution (``revolution_axis``: a can, a bottle, a tube lying on the table),
    turn the fit T [4,4] (frames -> model) about that axis
    while the model rendered at it explains more of the frames (coordinate ascent with the
    steps ``steps_deg``, both ways). ICP keeps such a roll wherever its start put it (the
    hypotheses are 30 deg apart). Other shapes are returned as they are: their rotation
    is fixed by geometry, and the render score, computed on a model still blurred where it
    saw little, would pull them off by degrees (measured at 64 px: 0.2 -> 3.8 deg on
    ``tall_box``). A turn is kept only if it gains ``min_gain`` in score over ``start``
    (T's own ``RenderAgreement``). Returns the refined T and its ``RenderAgreement``."""
    found = revolution_axis(model_points)
    if found is None:
        return np.asarray(T, np.float64), start
    axis, c = found
    best, score = np.asarray(T, np.float64), start
    for step in steps_deg:
        improved = True
        while improved:
            improved = False
            for sign in (1.0, -1.0):
                cand = rotation_about(axis, sign * math.radians(step), c) @ best
                a = render_agreement(frames, cand, render, cfg)
                if a.score > score.score + 1e-4:
                    best, score, improved = cand, a, True
    if score.score < start.score + min_gain:
        return np.asarray(T, np.float64), start
    return best, score


def check_registration(
    reg: RegistrationResult,
    frames: list[RGBD],
    render: Renderer,
    policy: AcceptPolicy | None = None,
    cfg: RenderCheckConfig | None = None,
    model_points: np.ndarray | None = None,
    by_contrast: bool = False,
) -> tuple[RegistrationResult, Verdict]:
    """Render the model at each of ``reg``'s alternatives into ``frames``, rank them, refine
    the best by rendering (``refine_by_render``, given the model's points) and decide
    whether it is trusted (``judge``; ``by_contrast``: a near-tie is settled by
    ``contrast``, for alternatives that include the shape's confusable turns). Returns the
    registration with the chosen fit (``RegistrationResult.choose``) and the ``Verdict``."""
    t0 = time.perf_counter()
    alts = list(reg.alternatives) or [Fit(**{k: getattr(reg, k) for k in Fit.__dataclass_fields__})]
    scored = [pose_maps(frames, a.T, render, cfg) for a in alts]
    agreements = [a for a, _ in scored]
    maps = [m for _, m in scored]
    compare = (lambda i, j: contrast(maps[i], maps[j], frames, cfg)) if by_contrast else None
    v = judge([a.plausible for a in alts], [a.fitness for a in alts], agreements, policy, compare)
    if model_points is not None and len(model_points) >= 3:
        T, _ = refine_by_render(frames, alts[v.chosen].T, agreements[v.chosen], render, model_points, cfg=cfg)
        if not np.array_equal(T, alts[v.chosen].T):
            agreements[v.chosen], maps[v.chosen] = pose_maps(frames, T, render, cfg)
        alts[v.chosen] = replace(alts[v.chosen], T=T)
        v = judge([a.plausible for a in alts], [a.fitness for a in alts], agreements, policy, compare)
    reg = replace(reg, alternatives=alts).choose(v.chosen)
    # the verdict in the order of the returned registration's alternatives (chosen first)
    order = [v.chosen] + [i for i in range(len(alts)) if i != v.chosen]
    where = {i: k for k, i in enumerate(order)}
    return reg, replace(
        v,
        chosen=0,
        agreements=[agreements[i] for i in order],
        contrasts=tuple({**c, "rival": where[c["rival"]]} for c in v.contrasts),
        time_s=time.perf_counter() - t0,
    )
