"""Whether acting on the object pays: the surface the episode is expected to have seen by
its end under each option, from the perceived box, the views taken and the views the
robot can take (paper §IV-B's decision between views and a manipulation, as a number).

Everything is in the object frame. The perceived oriented box is sampled on its faces
(points spread by area, with outward normals). A point counts as seen by a camera whose
direction from it is within ``grazing_deg`` of its normal: the box is convex, so nothing
else occludes it, and the face resting on the table faces no camera. A point seen k times
is worth ``1 - exp(-k / saturation)`` (a second view of it adds less than the first); the
*coverage* is the weighted mean of that over the box, in [0, 1], each point weighing its
area, ``unseen_weight`` times more where no view has seen it yet.

The options, each the coverage expected once the views left are spent:

- ``views``: every view left taken greedily (the view adding most coverage, then the next)
  among the reachable map samples;
- a manipulation ``now``: the object turned as the manipulation turns it (a knock-over
  tips it 90 deg toward a footprint axis; a reorientation turns it 90 deg either way or
  180 deg), the re-perception views (one from above, the rest on a 40 deg ring) and the
  views left after them greedy, all in the turned pose; with probability ``1 - p`` it
  fails, where ``p = success[kind] x readiness`` and readiness is the coverage (at
  ``ready_saturation``) of the faces the re-perception views will see that were in view
  before: what the registration has to go on. A failure keeps its views with chance
  ``kept[kind]`` (the grasp slipped and the object stayed, or it moved and was
  registered: the re-perception views are then taken where it stands, and the views left
  after them greedy) and otherwise loses them (a registration never trusted: nothing
  after the manipulation is merged);
- a manipulation ``later``: one more batch of views first, then the same.

A manipulation is chosen when its ``now`` beats ``views`` by ``margin`` and is not beaten
by its ``later`` (waiting a batch pays when the sides that will stay in view are not known
yet). The turn that gains most is assumed: the synthesis of the manipulation looks for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..geometry import axis_angle
from .config import GainConfig


@dataclass
class Surface:
    """Box surface samples (object frame): points [N,3], normals [N,3], weights [N] (sum 1)."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray


def box_surface(pose: np.ndarray, extents: np.ndarray, n: int) -> Surface:
    """About ``n`` points on the faces of the box ``pose`` [4,4] (its centre and axes,
    object frame) with side lengths ``extents`` [3] (m), a grid on each face with a number
    of points proportional to its area; each point weighs its share of the box's area."""
    e = np.maximum(np.asarray(extents, float), 1e-6)
    R, t = np.asarray(pose)[:3, :3], np.asarray(pose)[:3, 3]
    area = 2 * (e[0] * e[1] + e[1] * e[2] + e[0] * e[2])
    pts, nrm, w = [], [], []
    for ax in range(3):
        a, b = [i for i in range(3) if i != ax]
        fa = e[a] * e[b]
        k = math.sqrt(n * fa / area)  # points a side of each of the two faces
        ka = max(1, round(k * math.sqrt(e[a] / e[b])))
        kb = max(1, round(k * math.sqrt(e[b] / e[a])))
        u = (np.arange(ka) + 0.5) / ka - 0.5
        v = (np.arange(kb) + 0.5) / kb - 0.5
        uu, vv = (g.ravel() for g in np.meshgrid(u, v, indexing="ij"))
        for sign in (1.0, -1.0):
            local = np.zeros((len(uu), 3))
            local[:, a], local[:, b], local[:, ax] = uu * e[a], vv * e[b], sign * e[ax] / 2
            normal = np.zeros(3)
            normal[ax] = sign
            pts.append(local @ R.T + t)
            nrm.append(np.tile(R @ normal, (len(uu), 1)))
            w.append(np.full(len(uu), fa / area / len(uu)))
    return Surface(np.concatenate(pts), np.concatenate(nrm), np.concatenate(w))


def seen_surface(
    box_pose: np.ndarray, extents: np.ndarray, taken: np.ndarray, cfg: GainConfig
) -> tuple[Surface, np.ndarray]:
    """The box's surface samples (``box_surface``) with the weights the coverage uses (a
    point no view in ``taken`` [T,3] sees weighs ``unseen_weight`` times its area, sum 1)
    and how many of those views see each point [N]."""
    s = box_surface(box_pose, extents, cfg.n_points)
    counts = visibility(s, np.asarray(taken, float).reshape(-1, 3), cfg.grazing_deg).sum(0).astype(float)
    w = s.weights * np.where(counts == 0, cfg.unseen_weight, 1.0)
    return Surface(s.points, s.normals, w / w.sum()), counts


def visibility(s: Surface, cams: np.ndarray, grazing_deg: float) -> np.ndarray:
    """[C,N] bool: camera positions ``cams`` [C,3] that see each point."""
    cams = np.asarray(cams, float).reshape(-1, 3)
    d = cams[:, None, :] - s.points[None]
    cos = np.einsum("cnk,nk->cn", d, s.normals) / np.maximum(np.linalg.norm(d, axis=2), 1e-12)
    return cos >= math.cos(math.radians(grazing_deg))


def coverage(s: Surface, counts: np.ndarray, saturation: float) -> float:
    """The area-weighted mean of 1 - exp(-k / saturation) over the points seen k times."""
    return float(s.weights @ (1.0 - np.exp(-np.asarray(counts, float) / saturation)))


def greedy(s: Surface, counts: np.ndarray, vis: np.ndarray, n: int, saturation: float) -> np.ndarray:
    """The counts after ``n`` views picked one at a time among the candidates whose
    visibility is ``vis`` [C,N], each the one that adds most coverage (a candidate may be
    picked again: its second view is worth less)."""
    counts = np.asarray(counts, float).copy()
    if len(vis) == 0:
        return counts
    for _ in range(n):
        counts = counts + vis[int(np.argmax(added_coverage(s, counts, vis, saturation)))]
    return counts


def added_coverage(s: Surface, counts: np.ndarray, vis: np.ndarray, saturation: float) -> np.ndarray:
    """[C] the coverage each candidate with visibility ``vis`` [C,N] adds to points seen
    ``counts`` [N] times."""
    return (
        vis * (s.weights * (np.exp(-np.asarray(counts, float) / saturation) * (1 - np.exp(-1.0 / saturation))))
    ).sum(1)


def turns(kind: str, box_pose: np.ndarray, up: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The turns a manipulation of ``kind`` may make, as (name, M) with M [3,3] the
    object's rotation in the object frame: a knock-over tips the top 90 deg toward each
    horizontal footprint axis; a reorientation also 180 deg about each."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    R = np.asarray(box_pose)[:3, :3]
    horiz = R - np.outer(up, up @ R)  # the box axes projected on the table
    order = np.argsort(-np.linalg.norm(horiz, axis=0))[:2]
    out = []
    for i in order:
        d = horiz[:, i] / np.linalg.norm(horiz[:, i])
        for sign in (1.0, -1.0):
            axis = np.cross(up, sign * d)
            out.append((f"tip {'+-'[sign < 0]}{'xyz'[i]}", axis_angle(axis, math.pi / 2)))
        if kind == "reorient":
            out.append((f"flip {'xyz'[i]}", axis_angle(np.cross(up, d), math.pi)))
    return out


def reperception_cameras(center: np.ndarray, up: np.ndarray, n: int, cfg: GainConfig) -> np.ndarray:
    """[n,3] the re-perception views as modelled (object frame, the pose they are taken
    in): one from straight above, the others on a ring at ``ring_elev_deg``."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    e = math.radians(cfg.ring_elev_deg)
    ring = [math.cos(e) * (math.cos(t) * a + math.sin(t) * b) + math.sin(e) * up for t in np.arange(4) * math.pi / 2]
    dirs = [up] + ring
    return np.asarray(center) + cfg.camera_distance * np.stack([dirs[i % len(dirs)] for i in range(n)])


@dataclass
class GainEstimate:
    """The options' expected coverage at the end of the episode (module docstring).

    seen: coverage now; views: views only; now / later: {kind: coverage} of the kinds
    considered (later: after ``batch`` more views, -1 where too few views would be left
    then); batch: the views of one more decision; turn: {kind: the turn assumed};
    p: {kind: chance of success used}; act: the kind chosen, or None; why: the comparison
    in words, for the decision's log and the reasoner."""

    seen: float
    views: float
    batch: int
    now: dict = field(default_factory=dict)
    later: dict = field(default_factory=dict)
    turn: dict = field(default_factory=dict)
    p: dict = field(default_factory=dict)
    act: str | None = None
    why: str = ""

    def summary(self) -> dict:
        r = lambda d: {k: round(float(v), 4) for k, v in d.items()}
        return {
            "seen": round(self.seen, 4),
            "views": round(self.views, 4),
            "batch": self.batch,
            "now": r(self.now),
            "later": r(self.later),
            "turn": dict(self.turn),
            "p": r(self.p),
            "act": self.act,
            "why": self.why,
        }


def estimate_gain(
    box_pose: np.ndarray,
    extents: np.ndarray,
    taken: np.ndarray,
    candidates: np.ndarray,
    up: np.ndarray,
    views_left: int,
    reperception: int,
    batch: int,
    kinds: list[str],
    cfg: GainConfig | None = None,
) -> GainEstimate:
    """Coverage expected under each option (module docstring).

    box_pose [4,4], extents [3]: the perceived box (object frame); taken [T,3]: camera
    positions of the views taken; candidates [C,3]: camera positions the robot can take
    now (the map's reachable samples); up [3]: the world's up (object frame); views_left:
    the budget left; reperception: the views a manipulation's re-perception takes; batch:
    the views of one more decision; kinds: the manipulations allowed (knock_over, reorient).
    """
    cfg = cfg or GainConfig()
    s, counts0 = seen_surface(box_pose, extents, taken, cfg)
    sat = cfg.saturation
    center = np.asarray(box_pose)[:3, 3]
    vis_here = visibility(s, candidates, cfg.grazing_deg)
    seen = coverage(s, counts0, sat)
    views = coverage(s, greedy(s, counts0, vis_here, views_left, sat), sat)
    out = GainEstimate(seen=seen, views=views, batch=batch)
    contact = s.normals @ (-np.asarray(up, float) / np.linalg.norm(up)) > 0.7  # the face on the table
    rel = np.asarray(candidates, float).reshape(-1, 3) - center
    seen_after: dict[tuple[str, int], tuple] = {}  # (turn, re-perception views) -> what they see

    def after_turn(name: str, M: np.ndarray, n_rep: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(re-perception visibility [n_rep,N], candidates' visibility [C,N], the points the
        registration has to go on [N]) once the object is turned by M; once per turn."""
        if (name, n_rep) not in seen_after:
            # a camera at world-relative place q sees, after the turn, what stood at M^T q
            vis_rep = visibility(s, center + reperception_cameras(np.zeros(3), up, n_rep, cfg) @ M, cfg.grazing_deg)
            vis_new = visibility(s, center + rel @ M, cfg.grazing_deg)
            seen_after[(name, n_rep)] = (vis_rep, vis_new, vis_rep.any(0) & ~contact)
        return seen_after[(name, n_rep)]

    kept_after: dict[tuple[int, bytes], float] = {}  # (left, counts) -> coverage, the same for every kind

    def failed(counts: np.ndarray, left: int, kind: str) -> float:
        """The coverage expected when a manipulation with ``left`` views left does not turn
        the object as planned: with chance ``kept`` the model keeps its views (the object
        stayed, or moved and was registered) and the views left after the re-perception are
        spent as they would be without a turn; otherwise none of them is merged."""
        key = (left, counts.tobytes())
        if key not in kept_after:
            n_rep = min(reperception, left)
            rep = visibility(s, center + reperception_cameras(np.zeros(3), up, n_rep, cfg), cfg.grazing_deg).sum(0)
            kept_after[key] = coverage(s, greedy(s, counts + rep, vis_here, max(left - reperception, 0), sat), sat)
        q = cfg.p_kept(kind)
        return q * kept_after[key] + (1 - q) * coverage(s, counts, sat)

    def manipulate(counts: np.ndarray, left: int, kind: str) -> tuple[float, str, float]:
        """(expected coverage, turn, p) of the best turn of ``kind`` with ``left`` views left."""
        best = (-1.0, "", 0.0)
        fail = failed(counts, left, kind)
        for name, M in turns(kind, box_pose, up):
            vis_rep, vis_new, ready_pts = after_turn(name, M, min(reperception, left))
            ready = (
                float(s.weights[ready_pts] @ (1 - np.exp(-counts[ready_pts] / cfg.ready_saturation)))
                / float(s.weights[ready_pts].sum())
                if ready_pts.any()
                else 0.0
            )
            p = cfg.p_success(kind) * ready
            after = greedy(s, counts + vis_rep.sum(0), vis_new, max(left - reperception, 0), sat)
            v = p * coverage(s, after, sat) + (1 - p) * fail
            if v > best[0]:
                best = (v, name, p)
        return best

    k = min(batch, views_left)
    later_counts = greedy(s, counts0, vis_here, k, sat)
    for kind in kinds:
        v, name, p = manipulate(counts0, views_left, kind)
        out.now[kind], out.turn[kind], out.p[kind] = v, name, p
        out.later[kind] = manipulate(later_counts, views_left - k, kind)[0] if views_left - k > reperception else -1.0
    if out.now:
        kind = max(out.now, key=out.now.get)
        v = out.now[kind]
        if v < views + cfg.margin:
            out.why = f"views pay more: coverage {views:.3f} with views only against {v:.3f} with a {kind} now"
        elif out.later[kind] > v:
            out.why = (
                f"a {kind} pays, after {k} more view(s): coverage {out.later[kind]:.3f} then, "
                f"{v:.3f} now, {views:.3f} with views only"
            )
        else:
            out.act = kind
            out.why = (
                f"a {kind} now pays: coverage {v:.3f} (success {out.p[kind]:.2f}) against {views:.3f} with views only"
            )
    return out
