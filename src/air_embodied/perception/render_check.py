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

from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
from scipy.ndimage import uniform_filter

from .object import RGBD
from .registration import Fit, ICPConfig, RegistrationResult, colour_match

Renderer = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""c2w [4,4] (OpenCV, the model's frame) -> (rgb [H,W,3] in [0,1], depth [H,W] m, alpha [H,W])."""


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
    return colour_match(a, b, ICPConfig(colour_tol=cfg.colour_tol, chroma_tol=cfg.chroma_tol, shading_ratio=cfg.shading_ratio))


def local_ncc(a: np.ndarray, b: np.ndarray, weight: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def render_agreement(frames: list[RGBD], T: np.ndarray, render: Renderer, cfg: RenderCheckConfig | None = None) -> RenderAgreement:
    """Render the model at the pose T [4,4] (maps the frames' frame, e.g. the world, onto
    the model's frame: a camera at c2w sits at ``T @ c2w`` in the model) into every frame
    and compare with the capture over the object's pixels (``RenderAgreement``)."""
    cfg = cfg or RenderCheckConfig()
    union = agree = depth_ok_n = inter = colour_n = 0
    ncc_sum, ncc_n = 0.0, 0
    for f in frames:
        rgb, depth, alpha = render(np.asarray(T, np.float64) @ f.c2w)
        obs = np.asarray(f.mask, bool) & (f.depth > 0)
        ren = (alpha > cfg.alpha_min) & (depth > 0)
        both = obs & ren
        u = int((obs | ren).sum())
        if u == 0:
            continue
        union += u
        inter += int(both.sum())
        tol = np.maximum(cfg.depth_tol, cfg.depth_rel * f.depth)
        dok = both & (np.abs(depth - f.depth) < tol)
        depth_ok_n += int(dok.sum())
        col = np.zeros_like(dok)
        col[dok] = _colour_match(np.asarray(f.rgb, np.float64)[dok], np.asarray(rgb, np.float64)[dok], cfg)
        colour_n += int(col.sum())
        ga, gb = np.asarray(f.rgb, np.float64).mean(-1), np.asarray(rgb, np.float64).mean(-1)
        ncc, sa, sb = local_ncc(ga, gb, dok, cfg.ncc_window)
        textured = dok & (sa > cfg.texture_std) & (sb > cfg.texture_std)
        pattern = ~textured | (ncc > cfg.ncc_min)
        agree += int((col & pattern).sum())
        ncc_sum += float(ncc[textured].sum())
        ncc_n += int(textured.sum())
    if union == 0:
        return RenderAgreement(0.0, 0.0, 0.0, 0.0, None, 0)
    return RenderAgreement(
        score=agree / union, depth_share=depth_ok_n / union, silhouette_iou=inter / union, colour_share=colour_n / max(depth_ok_n, 1),
        ncc=ncc_sum / ncc_n if ncc_n else None, pixels=union,
    )


@dataclass(frozen=True)
class AcceptPolicy:
    """When a registration is trusted enough to merge the new views into the model:
    ``min_score`` (the chosen fit's ``RenderAgreement.score``), ``min_margin`` (its lead
    over the best fit at another pose: a near-tie between two poses is a guess) and
    ``min_fitness`` (ICP's fitness of the chosen fit). Values measured:
    docs/perception.md."""

    min_score: float = 0.5
    min_margin: float = 0.05
    min_fitness: float = 0.3


@dataclass
class Verdict:
    """The render check of a registration: accepted or not and why, the chosen
    alternative (index into ``RegistrationResult.alternatives`` as registered), its score
    and lead, and every alternative's ``RenderAgreement`` (in the registration's order)."""

    accepted: bool
    reason: str
    chosen: int
    score: float
    margin: float
    fitness: float
    agreements: list[RenderAgreement]

    def summary(self) -> dict:
        return {**{k: v for k, v in asdict(self).items() if k != "agreements"}, "agreements": [a.summary() for a in self.agreements]}


def judge(plausible: list[bool], fitness: list[float], agreements: list[RenderAgreement], policy: AcceptPolicy | None = None) -> Verdict:
    """The verdict on a registration's alternatives (as many of each argument): the best is
    the highest ``score`` among those that agree with the motion's prior (all, if none
    does); its lead is over the best other alternative *of the same standing* (a pose the
    prior rules out, a box stood on its head after a fall along the push, is no rival)."""
    policy = policy or AcceptPolicy()
    order = sorted(range(len(agreements)), key=lambda i: (not plausible[i], -agreements[i].score, i))
    best = order[0]
    score = agreements[best].score
    rivals = [agreements[i].score for i in order[1:] if plausible[i] == plausible[best]]
    runner = max(rivals, default=0.0)
    margin = score - runner
    why = []
    if fitness[best] < policy.min_fitness:
        why.append(f"ICP fitness {fitness[best]:.2f} < {policy.min_fitness:.2f}")
    if score < policy.min_score:
        why.append(f"the model rendered at the fit explains {score:.0%} of the object's pixels < {policy.min_score:.0%}")
    if rivals and margin < policy.min_margin:
        why.append(f"another pose explains nearly as much ({runner:.0%} against {score:.0%}; lead {margin:.2f} < {policy.min_margin:.2f})")
    ok = not why
    reason = f"render check {score:.0%} (lead {margin:.2f}), fitness {fitness[best]:.2f}" if ok else "; ".join(why)
    return Verdict(ok, reason, best, score, margin, fitness[best], agreements)


def check_registration(reg: RegistrationResult, frames: list[RGBD], render: Renderer, policy: AcceptPolicy | None = None, cfg: RenderCheckConfig | None = None) -> tuple[RegistrationResult, Verdict]:
    """Render the model at each of ``reg``'s alternatives into ``frames``, rank them and
    decide whether the best is trusted (``judge``). Returns the registration with the
    chosen fit (``RegistrationResult.choose``) and the ``Verdict``."""
    alts = reg.alternatives or [Fit(reg.T, reg.fitness, reg.geometric_fitness, reg.rmse, reg.colour_error, reg.hypothesis, True)]
    agreements = [render_agreement(frames, a.T, render, cfg) for a in alts]
    v = judge([a.plausible for a in alts], [a.fitness for a in alts], agreements, policy)
    return (reg.choose(v.chosen) if reg.alternatives else reg), v
