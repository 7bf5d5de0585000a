"""Stage I, reasoning: from the map's summary and the object's box to L_H.

A reasoner is anything with ``decide(situation, images) -> Understanding`` (``Reasoner``).
The ``rule`` reasoner is the offline, deterministic default: the paper's logic as explicit
rules, in the order they are tried (docs/agent.md):

1. re-plan once: a knock-over that did not topple the object is tried again, higher; a
   grasp that failed, with another grasp;
2. supplement: views of the face a manipulation exposed;
3. knock over or reorient: the contact face is uncertain or was never seen, no reachable
   view sees it, a manipulation is left, enough views remain to use it, and the expected
   gain says it pays now (``gain``: the coverage expected by the end with views only,
   with a manipulation now and after one more batch of views; the kind that gains most
   among those the object allows: a knock-over if the tipping test says it can topple, a
   reorientation (pick, turn, place) if a grasp fits); without a gain estimate, at once
   (knock over if it can topple, else reorient). Otherwise views, and the reason is kept;
4. views: the observable regions of highest priority (uncertain and far from the views
   taken, ``RuleConfig.priority``), spread apart;
5. stop: every region below ``omega_stop``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from typing import Protocol

import numpy as np

from .config import RuleConfig
from .schema import Constraints, ManipulationPlan, Target, Understanding


def prompt(name: str) -> str:
    """A prompt shipped with the package (``agent/prompts/<name>.md``)."""
    return (resources.files(__package__) / "prompts" / f"{name}.md").read_text()


@dataclass
class Situation:
    """What a reasoner is told (all JSON-ready).

    regions: ``Region.summary()`` dicts (object frame). height, footprint (long, short):
    the estimated object in the world (m); can_topple, topple_why: the static tipping test.
    can_reorient, reorient_why: whether a grasp from above fits the observed object
    (``grasps.top_grasps``) and, if not, why. kappa_r: the framing distance (m); kappa_m:
    the view spacing (m).
    last_manipulation: the observed outcome of the last one (kind, outcome, tilt_deg,
    displacement_m, contact_height, direction) or None; replan_left: a failed knock-over
    may be retried. exposed: the region a knock-over exposed and supplement_left: views
    still meant for it. gain: ``gain.GainEstimate.summary()``, whether a manipulation pays
    (the expected coverage of the perceived box by the end under each option), or None
    where none was estimated. camera_direction: unit [3], object frame, from the object's
    centre to the camera now (the arm's own reading), or None.
    """

    regions: list[dict]
    height: float
    footprint: tuple[float, float]
    can_topple: bool
    topple_why: str
    views_taken: int
    views_total: int
    manipulations_left: int
    manipulation_allowed: bool
    reperception_views: int
    kappa_r: float
    kappa_m: float
    last_manipulation: dict | None = None
    replan_left: bool = False
    exposed: dict | None = None
    supplement_left: int = 0
    decision_index: int = 0
    can_reorient: bool = False
    reorient_why: str = ""
    gain: dict | None = None
    camera_direction: list[float] | None = None

    @property
    def views_left(self) -> int:
        return self.views_total - self.views_taken

    @property
    def manipulation_usable(self) -> bool:
        """A manipulation is left and more views than its re-perception takes."""
        return self.manipulations_left > 0 and self.views_left > self.reperception_views

    def text(self) -> str:
        """The situation as the prompt template ``situation.md`` words it."""
        lm = ""
        if self.last_manipulation:
            m = self.last_manipulation
            lm = (
                f"Last manipulation: {m['kind']} -> {m['outcome']} (tilt {m.get('tilt_deg', 0):.0f} deg, moved "
                f"{1000 * m.get('displacement_m', 0):.0f} mm); "
                f"{'one re-plan left' if self.replan_left else 'no re-plan left'}.\n"
            )
        ex = (
            f"Exposed by the last manipulation: region {self.exposed['name']}, "
            f"{self.supplement_left} supplement view(s) planned.\n"
            if self.exposed
            else ""
        )
        gain = ""
        if self.gain and self.gain.get("now"):
            g = self.gain
            opts = "; ".join(
                f"{k} now {v:.2f}"
                + (f", after {g['batch']} views {g['later'][k]:.2f}" if g["later"].get(k, -1) >= 0 else "")
                for k, v in g["now"].items()
            )
            gain = f"Coverage expected by the end (0-1): views only {g['views']:.2f}; {opts}.\n"
        rows = "\n".join(
            f"{r['name']}: omega {r['omega']:.2f}, {r.get('seen_deg', 180.0):.0f} deg, "
            f"{'observable' if r['observable'] else 'not observable'}"
            for r in sorted(self.regions, key=lambda r: -r["omega"])
        )
        return prompt("situation").format(
            height_mm=1000 * self.height,
            long_mm=1000 * self.footprint[0],
            short_mm=1000 * self.footprint[1],
            topple=self.topple_why,
            grasp="a grasp from above fits it" if self.can_reorient else f"no grasp: {self.reorient_why}",
            views_taken=self.views_taken,
            views_total=self.views_total,
            views_left=self.views_left,
            manipulations_left=self.manipulations_left,
            manipulation_allowed="" if self.manipulation_allowed else " (manipulation is disabled)",
            kappa_r=self.kappa_r,
            last_manipulation=lm,
            exposed=ex,
            gain=gain,
            regions=rows,
        )


class Reasoner(Protocol):
    """A backend that turns a situation (and, for multimodal ones, images: [H,W,3] float
    renders of the model and uncertainty maps) into L_H; ``tools``: a ``tools.Toolbox`` the
    backend may call (the rule reasoner does not need it)."""

    name: str

    def decide(self, situation: Situation, images: list[np.ndarray] | None = None, tools=None) -> Understanding: ...


def cause_of(omega: float) -> str:
    """A region's cause from its Omega (``schema.Cause``)."""
    return "unseen" if omega >= 0.5 else "under-sampled" if omega >= 0.15 else "blurry"


def region_target(r: dict, cause: str | None, evidence: str) -> Target:
    """A target on a region of the situation (``Region.summary()`` dict), its Omega clipped
    to [0, 1]; cause None: from Omega (``cause_of``)."""
    omega = min(max(float(r["omega"]), 0.0), 1.0)
    return Target(
        region=r["name"],
        direction=r["direction"],
        cause=cause or cause_of(omega),
        omega=omega,
        observable=bool(r["observable"]),
        evidence=evidence,
    )


@dataclass
class RuleReasoner:
    """The offline, deterministic reasoner (module docstring)."""

    cfg: RuleConfig = field(default_factory=RuleConfig)
    name: str = "rule"

    def decide(self, s: Situation, images: list[np.ndarray] | None = None, tools=None) -> Understanding:
        c = self.cfg
        contact = next(r for r in s.regions if r["contact"])
        notes = []
        # 1. re-plan once
        lm = s.last_manipulation
        if lm and lm["kind"] == "reorient" and lm["outcome"] == "grasp_failed" and s.replan_left:
            if s.manipulation_usable:
                return Understanding(
                    targets=[region_target(contact, "contact face", "the last grasp did not lift the object")],
                    decision="manipulation",
                    reason="re-plan once: the grasp failed; another grasp",
                    manipulation=ManipulationPlan(kind="reorient", contact_height=0.5),
                )
            notes.append("the grasp failed and cannot be tried again (no manipulation or views left)")
        if lm and lm["kind"] == "knock_over" and lm["outcome"] not in ("toppled",) and s.replan_left:
            if s.manipulation_usable and lm["outcome"] in ("slid", "not_moved", "not_executed"):
                h = (
                    min(0.9, lm.get("contact_height", 2 / 3) + 0.15)
                    if lm["outcome"] != "not_executed"
                    else lm.get("contact_height", 2 / 3)
                )
                d = lm.get("direction") if lm["outcome"] != "not_executed" else None
                return Understanding(
                    targets=[region_target(contact, "contact face", "the last knock-over did not turn the object")],
                    decision="manipulation",
                    reason=f"re-plan once: the knock-over {lm['outcome']}; contact moved to {h:.2f} of the height"
                    + ("" if d else ", another direction"),
                    manipulation=ManipulationPlan(kind="knock_over", direction=d, contact_height=h),
                )
            notes.append(f"the knock-over {lm['outcome']} and cannot be re-planned (no manipulation or views left)")
        # 2. supplement views of the exposed face
        if s.exposed and s.supplement_left > 0:
            r = next((x for x in s.regions if x["name"] == s.exposed["name"]), s.exposed)
            t = Target(
                region=r["name"],
                direction=r["direction"],
                cause="contact face",
                omega=min(max(r.get("omega", 1.0), 0.0), 1.0),
                observable=True,
                evidence="the face rested on the table until the knock-over",
            )
            return Understanding(
                targets=[t],
                decision="views",
                reason="supplement views of the face the knock-over exposed",
                constraints=Constraints(
                    n_views=min(c.max_views, s.supplement_left, s.views_left),
                    distance_m=s.kappa_r,
                    min_spacing_m=s.kappa_m,
                ),
            )
        # 3. knock over to expose the contact face
        never_seen = contact.get("seen_deg", 180.0) >= c.unseen_deg
        hidden = (contact["omega"] >= c.omega_contact or never_seen) and not contact["observable"]
        if hidden:
            needed = s.reperception_views + c.supplement_views
            why_not = None
            if not s.manipulation_allowed:
                why_not = "manipulation is disabled"
            elif s.manipulations_left <= 0:
                why_not = "no manipulation left"
            elif not s.can_topple and not s.can_reorient:
                why_not = f"the object is squat ({s.topple_why}) and {s.reorient_why}"
            elif s.views_left < needed:
                why_not = f"only {s.views_left} views left, {needed} needed to re-perceive and view the exposed face"
            kind = "knock_over" if s.can_topple else "reorient"
            if why_not is None and s.gain is not None:  # when, and which, by expected gain
                if s.gain.get("act") is None:
                    why_not = s.gain["why"]
                else:
                    kind = s.gain["act"]
            if why_not is None:
                seen = f"omega {contact['omega']:.2f}{', never seen' if never_seen else ''}, no reachable view"
                if s.gain is not None:
                    seen += f"; {s.gain['why']}"
                if kind == "knock_over":
                    return Understanding(
                        targets=[region_target(contact, "contact face", f"no reachable view sees it; {s.topple_why}")],
                        decision="manipulation",
                        reason=f"knock over to expose the contact face ({seen})",
                        manipulation=ManipulationPlan(kind="knock_over", direction=None, contact_height=2 / 3),
                    )
                return Understanding(
                    targets=[region_target(contact, "contact face", f"no reachable view sees it; {s.topple_why}")],
                    decision="manipulation",
                    reason=f"reorient to expose the contact face ({seen}): {s.topple_why}",
                    manipulation=ManipulationPlan(kind="reorient", contact_height=0.5),
                )
            if why_not is not None:
                notes.append(f"hidden contact face left hidden: {why_not}")
        # 4. views of the most uncertain observable regions, spread apart
        cand = [r for r in s.regions if r["observable"] and not r["contact"] and r["omega"] >= c.omega_stop]
        picked: list[dict] = []
        here = None if s.camera_direction is None else np.asarray(s.camera_direction, float)

        def rank(r: dict) -> float:
            p = c.priority(r["omega"], r.get("seen_deg", 180.0))
            if here is None or c.travel_weight == 0.0:
                return p
            angle = math.acos(float(np.clip(np.dot(r["direction"], here), -1.0, 1.0)))
            return p * (1.0 - c.travel_weight * angle / math.pi)

        while len(picked) < min(c.max_views, s.views_left):
            free = [
                r for r in cand if all(np.dot(r["direction"], p["direction"]) < np.cos(np.radians(45)) for p in picked)
            ]
            if not free:
                break
            best = max(free, key=rank)  # the first of equals, as the sorted order had it
            picked.append(best)
            here = np.asarray(best["direction"], float) if here is not None else None
        note = ("; " + "; ".join(notes)) if notes else ""
        if picked:
            return Understanding(
                targets=[
                    region_target(
                        r,
                        cause_of(r["omega"]),
                        f"{r['n_samples']} map samples, mean omega {r['omega']:.2f}, nearest view "
                        f"{r.get('seen_deg', 180.0):.0f} deg away",
                    )
                    for r in picked
                ],
                decision="views",
                reason=f"most uncertain, least viewed reachable region{'s' if len(picked) > 1 else ''}{note}",
                constraints=Constraints(n_views=len(picked), distance_m=s.kappa_r, min_spacing_m=s.kappa_m),
            )
        # 5. stop
        return Understanding(
            decision="stop", reason=f"every observable region is below omega {c.omega_stop}{note}", targets=[]
        )
