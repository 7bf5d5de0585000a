"""An episode's candidate camera poses and what is known of each one."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry import sphere_poses

BAND_DEG = (10.0, 75.0)  # the viewing band of the initial views and of a profile's n_candidates


def candidate_poses(
    center: np.ndarray, radii, n_per_radius: int, elev_deg: tuple[float, float], seed: int
) -> np.ndarray:
    """[M,4,4] look-at poses around ``center`` on an elevation band, at each radius; the
    count per radius is ``n_per_radius`` scaled from the 10-75 deg band to ``elev_deg``."""
    s = lambda a: np.sin(np.radians(a))
    n = int(round(n_per_radius * (s(elev_deg[1]) - s(elev_deg[0])) / (s(BAND_DEG[1]) - s(BAND_DEG[0]))))
    return np.concatenate(
        [sphere_poses(center, r, n, elev_deg[0], elev_deg[1], seed=seed + i) for i, r in enumerate(radii)]
    )


@dataclass
class CandidateSet:
    """poses [M,4,4]: camera-to-world (OpenCV) in the object frame. Per candidate [M] bool:
    used (captured), failed (its execution failed), rejected (the motion planner turned it
    down from where the arm is now; cleared when the arm moves), reach (reachable by the
    robot's IK at the object's current estimated pose; unused candidates only)."""

    poses: np.ndarray
    used: np.ndarray
    failed: np.ndarray
    rejected: np.ndarray
    reach: np.ndarray

    @classmethod
    def of(cls, poses: np.ndarray) -> CandidateSet:
        z = lambda: np.zeros(len(poses), bool)
        return cls(np.asarray(poses), z(), z(), z(), z())

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def available(self) -> np.ndarray:
        """[M] bool: reachable now, not used, not failed, not turned down from here."""
        return self.reach & ~self.used & ~self.failed & ~self.rejected

    def refresh_reach(self, T_world_object: np.ndarray, reachable: Callable[[np.ndarray], np.ndarray]) -> None:
        """Which unused candidates are reachable now (the object may have moved);
        ``reachable``: world poses [N,4,4] -> [N] bool."""
        world_poses = np.einsum("ij,njk->nik", T_world_object, self.poses)
        self.reach = np.zeros(len(self), bool)
        todo = ~self.used
        self.reach[todo] = reachable(world_poses[todo])

    def arm_moved(self) -> None:
        """What was out of the motion planner's reach from the old joints may not be now."""
        self.rejected[:] = False
