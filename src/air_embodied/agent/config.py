"""Every constant of the AIR agent, in one place (docs/agent.md explains each)."""

from __future__ import annotations

import math
from dataclasses import dataclass

MEASURES = ("omega", "fisher", "coverage")  # ViewConfig.measure (view_value)
OPTIONS = ("voxels", "sphere", "candidates")  # ViewConfig.options (viewpoints)
PATH_COSTS = ("joints", "time")  # ViewConfig.path_cost (viewpoints.pick_candidates)
MAP_MEASURES = ("entropy", "fisher")  # MapConfig.measure (mapping.build_map)


@dataclass(frozen=True)
class MapConfig:
    """The voxel map gamma (paper eq. 7), in the object frame.

    voxel: edge length (m). The grid is a cube of half-size ``r_max`` about the estimated
    centre. Views are sampled on voxel centres in the viewing shell r_min <= |p - c| <= r_max,
    ``n_samples`` of them spread by farthest-point order; each renders Omega at
    ``resolution`` px looking at the centre, with a focal length that makes the object's
    bounding sphere fill the image. Omega is normalised by the object's projected
    footprint (not the paper's all-pixels M): the map compares directions from different
    distances, and distance is W_kappa's job, not Omega's. The footprint is where rays meet
    the estimated oriented box, its sides scaled by ``box_margin``.

    measure: what a sample's Omega is. ``entropy``: the paper's share of uncertain pixels
    (depth-weight entropy). ``fisher``: FisherRF's expected information gain of the sample
    view on the current model, sum(H_sample / (H_taken + fisher_lambda)), every view
    rendered at ``resolution`` px framing the bounding sphere (the views taken too), over
    the largest among the samples the robot can take and clipped to 1
    (``mapping.information_omega``; an ablation: docs/agent.md, Stage I).
    """

    voxel: float = 0.05
    r_min: float = 0.20
    r_max: float = 0.40
    n_samples: int = 36
    resolution: int = 32
    box_margin: float = 1.1
    cone_deg: float = 30.0  # a region's Omega: the samples within this of its direction
    measure: str = "entropy"
    fisher_lambda: float = 1e-6

    def __post_init__(self) -> None:
        if self.measure not in MAP_MEASURES:
            raise ValueError(f"MapConfig.measure must be one of {', '.join(MAP_MEASURES)}, got {self.measure!r}")


@dataclass(frozen=True)
class RuleConfig:
    """Thresholds of the ``rule`` reasoner (Omega is the uncertain share of the object's
    projected pixels, 0..1).

    omega_stop: every region below this -> stop, the remaining views are not spent.
    omega_contact: the contact face counts as unseen above this, or when no view taken came
    within ``unseen_deg`` of its direction (a face resting on the table never has).
    max_views: views planned per decision (the reasoner then looks again).
    supplement_views: views kept for the newly exposed face after a knock-over.
    Regions are ranked for views by (omega + omega_prior) (1 - exp(-(seen_deg / spread_deg)^2)):
    the map's uncertainty, discounted where a view was already taken nearby (the reasoner's
    side of eq. 10's density term). omega_prior keeps the ranking a spread when the map is
    flat, which it is once the silhouette is covered (BENCHMARKS.md, Table I).
    travel_weight: each pick's priority is also scaled by 1 - travel_weight x (the angle
    from where the camera is, or the previous pick, to the region, over 180 deg): the arm's
    path between views (0: the map alone; 0.6 against 0 on Table I's objects: robot time
    -6.8 s an episode, PSNR level, BENCHMARKS.md "The arm's path in the view choice").
    """

    omega_stop: float = 0.03
    omega_contact: float = 0.15
    unseen_deg: float = 75.0
    max_views: int = 2
    supplement_views: int = 1
    omega_prior: float = 0.03
    spread_deg: float = 30.0
    travel_weight: float = 0.6

    def priority(self, omega: float, seen_deg: float) -> float:
        return (omega + self.omega_prior) * (1.0 - math.exp(-((seen_deg / self.spread_deg) ** 2)))


@dataclass(frozen=True)
class ViewConfig:
    """Viewpoint synthesis (paper eqs. 8-11 and eq. 1's path cost).

    fill: the share of the image width the object's bounding sphere should span; with the
    camera's field of view it sets kappa_r (``kappa_r``), clipped to the map's shell. Near
    1 the object is as large in the image as it can be while staying whole in it (0.95
    against 0.75: +0.16 dB PSNR on ten objects, docs/agent.md). lambda_kappa =
    1 / (2 sigma_kappa^2). kappa_m: views closer than this to a view already taken are
    penalised by W_varkappa, with lambda_varkappa = 1/(2 sigma_m^2). cone_deg: the option
    set W_Phi holds shell voxels within this of a target direction (widened to each of
    ``cone_wide_deg`` in turn when none is reachable). path_lambda: eq. 1's lambda per rad
    of joint motion. shortlist: the IK check takes the option set this many voxels at a
    time, best phi first, and stops at the first chunk that holds a reachable view, after at
    most ``max_ik_checks`` voxels per cone. measure: what picks the view among a chunk's
    reachable voxels (``view_value``): ``omega`` (phi itself, the paper's), ``fisher``
    (FisherRF's information gain on the model) or ``coverage`` (the perceived box's surface
    the view adds); the chunk is phi's shortlist either way. repeat_m: a voxel within this
    of a view taken (m) is no option: half a voxel of the map, above the arm's 10-20 mm
    error in reaching a view; 0 turns the condition off (W_varkappa alone keeps views
    apart, the paper's option set), which left the agent looping between two spots once
    the regions still above omega_stop had only one reachable voxel each (docs/agent.md,
    Stage II).
    options: where the option set's positions lie (``viewpoints.option_points``):
    ``voxels``, the map's voxel centres in the shell (the paper's; 5 cm apart, so from one
    centre they fall in a few rings of elevation and distance), or ``sphere``, directions
    ``sphere_deg`` apart (a Fibonacci lattice) at the framing distance plus each of
    ``sphere_radii`` (m), clipped to the shell, or ``candidates``, the episode's fixed
    candidate poses that the baselines choose from, valued all at once by the measure
    (``viewpoints.pick_candidates``: the reasoner's targets name no cone then).
    candidate_lambda: eq. 1's lambda per rad of joint motion for the candidates, whose
    value is relative to the best one's (1), where phi (``path_lambda``) is on Omega's
    scale (0.1 against 0.01 on Table I's objects: robot time −0.9 s [−5.4, +4.0], PSNR
    −0.13 dB [−0.31, +0.02] on 20 pairs of ``air``, stopped: docs/performance-notes.md).
    path_cost: what eq. 1's path cost counts among the candidates: ``time`` (the default),
    the seconds the robot's own motion planner says the move takes (``World.motion_time``:
    a detour through home when the straight joint path collides included), from the
    previous pick of the batch for the later ones, times ``time_lambda`` (per s); or
    ``joints``, the joint distance (rad, L2) from where the arm is, times
    ``candidate_lambda``, which cannot see a detour (on Table I's objects the time at 0.1
    per s took 17 s less robot time an episode than the joint distance, PSNR level:
    docs/agent.md, Stage II). A world without ``motion_time`` falls back to the joint
    distance. The free-space option sets use the joint distance either way.
    """

    fill: float = 0.95
    sigma_kappa: float = 0.05
    kappa_m: float = 0.10
    sigma_m: float = 0.05
    cone_deg: float = 15.0
    cone_wide_deg: tuple[float, ...] = (35.0, 60.0)
    path_lambda: float = 0.01
    shortlist: int = 12
    max_ik_checks: int = 96  # ~2-6 ms each on the simulated arm
    min_camera_z: float = 0.05  # m above the table
    measure: str = "fisher"
    repeat_m: float = 0.025
    options: str = "candidates"
    candidate_lambda: float = 0.01
    path_cost: str = "time"
    time_lambda: float = 0.1
    sphere_deg: float = 5.0
    sphere_radii: tuple[float, ...] = (0.0, 0.05, 0.10)

    def __post_init__(self) -> None:
        if self.options not in OPTIONS:
            raise ValueError(f"ViewConfig.options must be one of {', '.join(OPTIONS)}, got {self.options!r}")
        if not 0.5 <= self.sphere_deg <= 45.0:
            raise ValueError(
                f"ViewConfig.sphere_deg must be in [0.5, 45] (deg between option directions), got {self.sphere_deg}"
            )
        if not self.sphere_radii or min(self.sphere_radii) < 0:
            raise ValueError(
                f"ViewConfig.sphere_radii must be a non-empty tuple of offsets >= 0 (m), got {self.sphere_radii}"
            )
        if self.candidate_lambda < 0 or self.path_lambda < 0:
            raise ValueError(
                f"ViewConfig.path_lambda and candidate_lambda must be >= 0 (per rad), "
                f"got {self.path_lambda} and {self.candidate_lambda}"
            )
        if self.path_cost not in PATH_COSTS:
            raise ValueError(f"ViewConfig.path_cost must be one of {', '.join(PATH_COSTS)}, got {self.path_cost!r}")
        if self.time_lambda < 0:
            raise ValueError(f"ViewConfig.time_lambda must be >= 0 (per s of motion), got {self.time_lambda}")
        if self.repeat_m < 0:
            raise ValueError(f"ViewConfig.repeat_m must be >= 0 (m), got {self.repeat_m}")
        if self.measure not in MEASURES:
            raise ValueError(f"ViewConfig.measure must be one of {', '.join(MEASURES)}, got {self.measure!r}")

    @property
    def lambda_kappa(self) -> float:
        return 1.0 / (2 * self.sigma_kappa**2)

    @property
    def lambda_m(self) -> float:
        return 1.0 / (2 * self.sigma_m**2)


@dataclass(frozen=True)
class LoopConfig:
    """Closed-loop checks of an executed view.

    A view is accepted when the camera pose estimated by aligning its depth to the model
    is within ``tol_m`` and ``tol_deg`` of the desired pose; otherwise up to
    ``max_moves`` corrective moves. ICP is trusted when at least ``min_fitness`` of the
    view's object points land within ``inlier_m`` of the model and ``min_points`` are
    there, and only along the motions the seen surface constrains: directions of the fit's
    information matrix below ``constrained_ratio`` of its largest eigenvalue are left out
    (``closed_loop.constrained_motion``; 0 trusts all six). The per-view corrections
    estimate a persistent hand-eye offset once there are ``offset_min_views`` of them and
    their mean exceeds ``offset_min_m`` / ``offset_min_deg`` and ``offset_z`` standard
    errors; it is logged with every view check, and the views are trained with it only
    with ``train_offset`` (off: on Table I's objects, with no hand-eye error in the world,
    spurious estimates from ICP on symmetric objects put views up to 23 mm / 8 deg off the
    truth, and under a real 5 mm / 1 deg error the views trained with it were no nearer the
    truth, 5.3 mm against 5.2 without the loop: docs/agent.md, Stage III).
    """

    tol_m: float = 0.005
    tol_deg: float = 1.0
    max_moves: int = 2
    min_fitness: float = 0.5
    inlier_m: float = 0.003
    min_points: int = 150
    icp_iters: int = 30
    icp_max_dist: tuple[float, float] = (0.04, 0.004)
    constrained_ratio: float = 0.01
    offset_min_views: int = 3
    offset_min_m: float = 0.002
    offset_min_deg: float = 0.3
    offset_z: float = 3.0
    train_offset: bool = False


@dataclass(frozen=True)
class GainConfig:
    """n_points: box surface samples. grazing_deg: the largest angle between a point's
    normal and the direction to a camera that sees it. saturation: views of a point until
    it is worth 1 - 1/e. success: the chance a manipulation of each kind turns the object as
    planned and its registration is accepted, with a model that knows what stays in view
    (knock-overs 5 of 6 and reorientations about half when it was set; in Table I,
    BENCHMARKS.md, 12 of 12 and 3 of 11). ready_saturation: readiness' saturation (views). margin: the coverage a
    manipulation must add over views. ring_elev_deg: the re-perception ring's elevation.
    unseen_weight: a point no view has seen yet weighs this many times its area: the model
    fills an unseen face with whatever the other views leave there, which costs more than
    the face's area (Table I: `tall_box` kept F-score 0.80 without its bottom, 7% of its
    area). kept: the chance that a manipulation of each kind that does not turn the object
    as planned still leaves the episode its views (a failed grasp, or a fall that was
    registered); otherwise its registration is never trusted and the views after it are
    lost. In Table I at 09bd592, 8 of the 22 reorientations of `air` and
    `uniform-reorient` that did not end reoriented and registered kept their views; no
    knock-over failed there, and the same share is assumed."""

    n_points: int = 384
    grazing_deg: float = 70.0
    saturation: float = 2.0
    success: tuple[tuple[str, float], ...] = (("knock_over", 0.8), ("reorient", 0.5))
    ready_saturation: float = 1.0
    margin: float = 0.01
    ring_elev_deg: float = 40.0
    camera_distance: float = 0.3  # m, where the modelled re-perception cameras stand
    unseen_weight: float = 3.0
    kept: tuple[tuple[str, float], ...] = (("knock_over", 0.35), ("reorient", 0.35))

    def p_success(self, kind: str) -> float:
        return dict(self.success)[kind]

    def p_kept(self, kind: str) -> float:
        return dict(self.kept)[kind]


@dataclass(frozen=True)
class AgentConfig:
    map: MapConfig = MapConfig()
    rules: RuleConfig = RuleConfig()
    gain: GainConfig = GainConfig()
    views: ViewConfig = ViewConfig()
    loop: LoopConfig = LoopConfig()
    manipulate: bool = True
    closed_loop: bool = True
    use_map: bool = True  # False: the reasoner decides without the uncertainty map (llm-only)
    reasoner: str = "rule"


def kappa_r(radius: float, fovx_rad: float, fill: float, lo: float, hi: float) -> float:
    """The viewing distance kappa at which a sphere of ``radius`` spans ``fill`` of the
    image width, clipped to [lo, hi]: its silhouette's half-angle asin(R / kappa) has
    tangent fill x tan(fov/2), so kappa = R sqrt(1 + 1 / (fill tan(fov/2))^2)."""
    a = fill * math.tan(fovx_rad / 2)
    return float(min(max(radius * math.sqrt(1.0 + 1.0 / a**2), lo), hi))
