"""What an episode runs: the profile (its cost) and the configuration (its protocol)."""

from __future__ import annotations

import json
from dataclasses import MISSING, asdict, dataclass, field, fields


@dataclass(frozen=True)
class Profile:
    """Everything that sets an episode's cost. ``smoke`` is for tests (<= 60 s here);
    ``default`` is the benchmark protocol (a 20-view episode <= 10 min here)."""

    name: str
    resolution: int
    init_iters: int
    iters_per_view: int
    n_candidates: int  # per radius, on the viewing band 10-75 deg above the object's centre
    init_points: int
    grow_points: int  # at most this many Gaussians seeded per new view
    grow_dist: float  # m: depth points farther than this from any Gaussian seed new ones
    n_test_views: int
    curve_views: int  # test views used for the per-step curve
    score_resolution: int  # image side for planner scoring renders
    tsdf_voxel: float  # m
    sh_degree: int = 1
    fisher_samples: int = (
        64  # FisherRF's Hutchinson probes on CUDA (the CPU diagonal is exact): ~1% error per score (BENCHMARKS.md)
    )
    # the render check's score a registration needs to be merged (perception.AcceptPolicy): it
    # depends on the images' size and the model's sharpness, so it is measured per profile
    # (docs/perception.md)
    registration_min_score: float = 0.55


PROFILES = {
    "smoke": Profile(
        "smoke",
        resolution=64,
        init_iters=150,
        iters_per_view=25,
        n_candidates=24,
        init_points=1500,
        grow_points=300,
        grow_dist=0.004,
        n_test_views=24,
        curve_views=6,
        score_resolution=32,
        tsdf_voxel=0.004,
        sh_degree=0,
        fisher_samples=16,
        registration_min_score=0.3,
    ),
    "default": Profile(
        "default",
        resolution=128,
        init_iters=600,
        iters_per_view=150,
        n_candidates=80,
        init_points=5000,
        grow_points=1500,
        grow_dist=0.003,
        n_test_views=120,
        curve_views=12,
        score_resolution=64,
        tsdf_voxel=0.002,
        sh_degree=1,
        fisher_samples=64,
    ),
}


@dataclass
class EpisodeConfig:
    """The protocol of one episode (docs/episode.md).

    views: total view budget, initial and re-perception views included. manipulations:
    the separate budget of manipulations. workspace_xy: where on the table the object is
    known to be (m, world), the only prior the robot has; everything else about the
    object is perceived. reperception_views: captures after each manipulation (a search
    view from above, then views around the object's new place). candidate_radii: viewing
    distances of the candidate views (m, from the estimated centre); candidate_elev_deg:
    their band of elevations in the object frame (the part below the table becomes
    reachable once the object is turned over).
    """

    object: str = "tall_box"
    planner: str = "uniform"
    views: int = 20
    seed: int = 0
    profile: str = "smoke"
    pose_error: str = "realistic"
    n_initial: int = 4
    manipulations: int = 2
    reperception_views: int = 3
    workspace_xy: tuple[float, float] = (0.45, 0.0)
    test_radius: float = 0.25  # m
    candidate_radii: tuple[float, float] = (0.25, 0.35)  # m
    candidate_elev_deg: tuple[float, float] = (-75.0, 75.0)
    fscore_tau: float = 0.005  # m
    hand_eye_error: tuple[float, float] = (0.0, 0.0)  # hidden camera calibration error (m, deg); see world/sim.py
    shading_degree: int = 1  # the model's world shading once the object turned (splat/shading.py): 0 off, 1, 2
    lighting: str = (
        "world"  # "world": the room's lights; "headlight": lights that move with the camera (a probe; world/scene.py)
    )
    verify_registration: bool = (
        True  # render the model into the re-perception views to check a registration; refuse to merge an untrusted one
    )
    register_later: bool = True  # after a refused registration, views go on (untrained) and each one tries again
    reasoner: str = "rule"  # the agent's reasoner: rule | openai | replay (air planners only)
    llm: dict = field(default_factory=dict)  # agent.llm.LLMConfig fields (never the API key), or {"replay": RUN_DIR}

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; choose {', '.join(PROFILES)}")
        if self.views <= self.n_initial:
            raise ValueError(f"--views must exceed the {self.n_initial} initial views, got {self.views}")
        if self.manipulations < 0:
            raise ValueError(f"--manipulations must be >= 0, got {self.manipulations}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0 (it seeds numpy's generators), got {self.seed}")
        if self.reperception_views < 1:
            raise ValueError(f"reperception_views must be >= 1, got {self.reperception_views}")
        self.workspace_xy = tuple(float(v) for v in self.workspace_xy)
        self.candidate_radii = tuple(float(v) for v in self.candidate_radii)
        self.candidate_elev_deg = tuple(float(v) for v in self.candidate_elev_deg)
        self.hand_eye_error = tuple(float(v) for v in self.hand_eye_error)
        if self.shading_degree not in (0, 1, 2):
            raise ValueError(f"shading_degree must be 0 (off), 1 or 2, got {self.shading_degree}")
        if self.lighting not in ("world", "headlight"):
            raise ValueError(f"lighting must be 'world' or 'headlight', got {self.lighting!r}")
        if "api_key" in self.llm:
            raise ValueError(
                "EpisodeConfig.llm must not hold the API key (it would be written to config.json); set OPENAI_API_KEY"
            )


def config_differences(recorded: dict, cfg: EpisodeConfig) -> dict[str, tuple]:
    """{setting: (recorded value, ``cfg``'s)} where the config a run directory recorded
    (``config.json``) is not ``cfg``. A setting it does not record was added since: the run
    had its default then. One it records that ``cfg`` lacks is "(unknown)"."""
    new = json.loads(json.dumps(asdict(cfg)))
    default = {
        f.name: f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
        for f in fields(EpisodeConfig)
        if f.default is not MISSING or f.default_factory is not MISSING
    }
    default = json.loads(json.dumps(default))
    out = {
        k: (recorded.get(k, "(not set)"), v)
        for k, v in new.items()
        if recorded.get(k, default.get(k, "(not set)")) != v
    }
    out.update({k: (v, "(unknown)") for k, v in recorded.items() if k not in new})
    return out
