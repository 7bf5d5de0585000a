"""Stage I, mapping: sample Omega around the object into the voxel map and summarise it by
direction (the regions the reasoner talks about).

Everything is in the object frame. The samples are virtual views of the *model* (any
pose can be rendered, also from below the table); whether the robot could take the view is
a separate attribute (phi_o), from its own IK. Each sample's virtual camera frames the
object's bounding sphere (its focal length makes the sphere fill the ``resolution`` px
image), so the map spends its pixels on the object rather than on the room around it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..geometry import farthest_point_order, look_at
from ..planners.information import expected_information_gain, view_fisher
from ..splat.gaussians import Gaussians
from ..uncertainty import UncertaintyConfig, entropy_map
from .config import MapConfig
from .voxelmap import VoxelMap


def region_directions() -> tuple[list[str], np.ndarray]:
    """The 26 directions of a cube's faces, edges and corners (object frame): names such as
    "+z" or "+x-y" and unit vectors [26,3]."""
    names, dirs = [], []
    for v in itertools.product((-1, 0, 1), repeat=3):
        if any(v):
            names.append("".join(f"{'+' if c > 0 else '-'}{a}" for a, c in zip("xyz", v) if c))
            dirs.append(np.array(v, float) / np.linalg.norm(v))
    return names, np.stack(dirs)


@dataclass
class Region:
    """A direction from the object's centre (object frame) with what the map says about it:
    omega: mean Omega of the samples within the cone; observable: some sample in the cone
    is a view the robot can take; n_samples: how many samples the cone holds; seen_deg:
    the angle (deg) between the direction and the nearest view taken so far, seen from the
    centre (180 when none); contact: the direction of the face resting on the table."""

    name: str
    direction: np.ndarray
    omega: float
    observable: bool
    n_samples: int
    seen_deg: float = 180.0
    contact: bool = False

    def summary(self) -> dict:
        return {
            "name": self.name,
            "direction": [round(float(v), 3) for v in self.direction],
            "omega": round(self.omega, 4),
            "observable": self.observable,
            "n_samples": self.n_samples,
            "seen_deg": round(self.seen_deg, 1),
            "contact": self.contact,
        }


@dataclass
class MapState:
    """The sampled map and its summary. samples [S,3] view positions, sample_poses [S,4,4],
    sample_omega [S], sample_observable [S] bool; regions: the 26 cube directions, then the
    contact direction; down [3]: the world's down in the object frame; taken [T,3]: the
    camera positions of the views taken so far."""

    map: VoxelMap
    center: np.ndarray
    radius: float
    samples: np.ndarray
    sample_poses: np.ndarray
    sample_omega: np.ndarray
    sample_observable: np.ndarray
    regions: list[Region]
    down: np.ndarray
    taken: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def region(self, name: str) -> Region:
        return next(r for r in self.regions if r.name == name)

    def region_along(self, name: str, direction: np.ndarray, cone_deg: float) -> Region:
        """A region for any direction (object frame) from the same samples."""
        return _regions(
            [name],
            np.asarray(direction, float)[None],
            self.samples - self.center,
            self.sample_omega,
            self.sample_observable,
            cone_deg,
            self.taken - self.center,
        )[0]


def shell_samples(center: np.ndarray, cfg: MapConfig, start_dir: np.ndarray) -> tuple[VoxelMap, np.ndarray]:
    """The empty map around ``center`` and ``cfg.n_samples`` voxel centres of its viewing
    shell spread by farthest-point order, the first nearest ``start_dir``."""
    vm = VoxelMap.around(center, cfg.r_max, cfg.voxel)
    c = vm.centers()
    r = np.linalg.norm(c - center, axis=1)
    shell = c[(r >= cfg.r_min) & (r <= cfg.r_max)]
    first = int(np.argmax((shell - center) @ start_dir))
    return vm, shell[farthest_point_order(shell, min(cfg.n_samples, len(shell)), start=first)]


def framing_intrinsics(distance: float, radius: float, resolution: int) -> np.ndarray:
    """[3,3] intrinsics of a ``resolution`` px square image in which a sphere of ``radius``
    at ``distance`` (m) just fills the width: f = (res/2) sqrt(d^2 - r^2) / r."""
    f = 0.5 * resolution * math.sqrt(max(distance**2 - radius**2, 1e-12)) / radius
    return np.array([[f, 0.0, resolution / 2], [0.0, f, resolution / 2], [0.0, 0.0, 1.0]])


def information_omega(
    g: Gaussians,
    poses: np.ndarray,
    taken_poses: np.ndarray,
    center: np.ndarray,
    radius: float,
    resolution: int,
    lam: float,
    observable: np.ndarray,
) -> np.ndarray:
    """[S] FisherRF's expected information gain of each sample view ``poses`` [S,4,4]
    given the views taken ``taken_poses`` [T,4,4] (camera-to-world, object frame), over the
    largest among the ``observable`` [S] bool samples and clipped to 1 (a view from below
    the table, which no view has come near, would otherwise flatten every view the robot
    can take to ~0). Every view is rendered at ``resolution`` px with the intrinsics that
    frame the bounding sphere (``center``, ``radius``) from its own distance, so the views
    taken and the samples count pixels alike (``MapConfig.measure="fisher"``)."""

    def diagonal(c2w: np.ndarray):
        d = float(np.linalg.norm(c2w[:3, 3] - center))
        return view_fisher(g, c2w, framing_intrinsics(d, radius, resolution), resolution, resolution)

    cands = [diagonal(P) for P in poses]
    H = sum((diagonal(T) for T in taken_poses), 0.0 * cands[0])
    eig = expected_information_gain(H, cands, lam)
    top = float(eig[observable].max()) if observable.any() else float(eig.max())
    return np.minimum(eig / max(top, 1e-30), 1.0)


def build_map(
    g: Gaussians,
    center: np.ndarray,
    radius: float,
    T_world_object: np.ndarray,
    reachable: Callable[[np.ndarray], np.ndarray] | None,
    table_z: float,
    cfg: MapConfig,
    min_camera_z: float = 0.05,
    uncertainty: bool = True,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    taken: np.ndarray | None = None,
    taken_poses: np.ndarray | None = None,
) -> MapState:
    """Sample Omega and observability in the shell around the object and fill the map.

    Args:
        g: the model (object frame). center [3], radius: the estimated object's bounding
            sphere (object frame, m). T_world_object [4,4]: the estimated object pose;
            reachable(world_poses [N,4,4]) -> [N] bool: the robot's own check (None:
            everything above the table is).
        uncertainty: False leaves Omega out (1 everywhere: nothing known), for the
            ``llm-only`` control that decides without the map.
        box: the estimated oriented box (pose [4,4], extents [3], object frame): missing
            coverage counts as uncertain where rays meet it (``uncertainty.box_roi``);
            None: within the bounding sphere. taken [T,3]: camera positions of the views
            taken (object frame), for each region's ``seen_deg``. taken_poses [T,4,4]:
            their camera-to-world poses, which ``cfg.measure="fisher"`` needs.
    """
    R_ow = T_world_object[:3, :3].T
    up = R_ow @ np.array([0.0, 0.0, 1.0])  # world up, object frame
    vm, pts = shell_samples(center, cfg, up)
    poses = np.stack([look_at(p, center, up=up) for p in pts])
    ucfg = UncertaintyConfig(normalise="footprint")
    res = cfg.resolution
    world = np.einsum("ij,njk->nik", T_world_object, poses)
    above = world[:, 2, 3] > table_z + min_camera_z
    obs = above.copy()
    if reachable is not None and above.any():
        obs[above] = reachable(world[above])
    if uncertainty and cfg.measure == "fisher":
        if taken_poses is None:
            raise ValueError("build_map: MapConfig.measure='fisher' needs taken_poses, the views' camera poses")
        omega = information_omega(
            g, poses, np.asarray(taken_poses, float).reshape(-1, 4, 4), center, radius, res, cfg.fisher_lambda, obs
        )
    else:
        omega = (
            np.array(
                [
                    entropy_map(
                        g,
                        P,
                        framing_intrinsics(float(np.linalg.norm(p - center)), radius, res),
                        res,
                        res,
                        center,
                        radius,
                        ucfg,
                        box=box,
                    ).omega
                    for p, P in zip(pts, poses)
                ]
            )
            if uncertainty
            else np.ones(len(poses))
        )
    vm.fill_nearest("omega", pts, omega)
    vm.fill_nearest("observable", pts, obs.astype(np.float32))
    vm.attrs["sampled"] = np.zeros(vm.shape, np.float32)
    vm.write("sampled", pts, 1.0)
    names, dirs = region_directions()
    down = -up
    taken = np.zeros((0, 3)) if taken is None else np.asarray(taken, float).reshape(-1, 3)
    regions = _regions(
        names + ["contact"], np.concatenate([dirs, down[None]]), pts - center, omega, obs, cfg.cone_deg, taken - center
    )
    regions[-1].contact = True
    return MapState(vm, np.asarray(center, float), float(radius), pts, poses, omega, obs, regions, down, taken)


def _regions(
    names: list[str],
    dirs: np.ndarray,
    rel: np.ndarray,
    omega: np.ndarray,
    obs: np.ndarray,
    cone_deg: float,
    rel_taken: np.ndarray,
) -> list[Region]:
    u = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    v = rel_taken / np.maximum(np.linalg.norm(rel_taken, axis=1, keepdims=True), 1e-12)
    cos = math.cos(math.radians(cone_deg))
    out = []
    for n, d in zip(names, dirs):
        inside = u @ d >= cos
        if not inside.any():  # the nearest sample stands in for an empty cone
            inside = u @ d >= (u @ d).max()
        seen = math.degrees(math.acos(float(np.clip((v @ d).max(), -1.0, 1.0)))) if len(v) else 180.0
        out.append(Region(n, d, float(omega[inside].mean()), bool(obs[inside].any()), int(inside.sum()), seen))
    return out
