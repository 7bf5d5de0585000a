"""A candidate view's value beyond the map's Omega: the measures ``ViewConfig.measure``
names, each a function of camera poses a real robot could compute (the model, the
perceived box, the views taken).

Viewpoint synthesis (``viewpoints``) shortlists the option set by phi (Omega and the
geometric weights); a measure then rescores the shortlist's reachable voxels. Every
measure is ``value(poses [n,4,4], planned [k,4,4]) -> [n]`` (object frame, camera-to-world
OpenCV; ``planned``: the views already picked in this batch, counted as taken), larger is
better, on any positive scale: the synthesis divides by the shortlist's largest.

- ``fisher``: FisherRF's expected information gain (Jiang et al., ECCV 2024) of the view
  on the current model, sum(H_view / (H_taken + lambda)), H the diagonal Fisher
  information at the scoring camera (``planners.information.view_fisher``).
- ``coverage``: the box coverage a view adds (``gain``'s model: the perceived box's
  surface, a point seen k times worth 1 - exp(-k / saturation), unseen points weighted up).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from ..planners.information import expected_information_gain, view_fisher
from ..splat.fisher import FISHERRF_PARAMS
from ..splat.gaussians import Gaussians
from .config import GainConfig
from .gain import added_coverage, seen_surface, visibility

ViewValue = Callable[[np.ndarray, np.ndarray], np.ndarray]


class FisherValue:
    """FisherRF's acquisition for free-space views (module docstring).

    taken [T,4,4]: camera-to-world poses of the views trained on (object frame); K [3,3],
    width, height: the scoring camera. H_taken is computed on the first call, and every
    diagonal once (keyed by the pose's bytes), so a batch costs one diagonal per view
    trained on plus one per shortlisted voxel."""

    def __init__(
        self,
        g: Gaussians,
        taken: Sequence[np.ndarray],
        K: np.ndarray,
        width: int,
        height: int,
        lam: float = 1e-6,
        params: Sequence[str] = FISHERRF_PARAMS,
        seed: int = 0,
    ) -> None:
        self.g, self.taken, self.K, self.width, self.height = g, list(taken), K, width, height
        self.lam, self.params = lam, tuple(params)
        self.gen = torch.Generator().manual_seed(seed)
        self._diag: dict[bytes, torch.Tensor] = {}
        self._H_taken: torch.Tensor | None = None

    def diagonal(self, c2w: np.ndarray) -> torch.Tensor:
        key = np.asarray(c2w, np.float64).tobytes()
        if key not in self._diag:
            self._diag[key] = view_fisher(
                self.g, np.asarray(c2w, np.float64), self.K, self.width, self.height, self.params, generator=self.gen
            )
        return self._diag[key]

    def __call__(self, poses: np.ndarray, planned: np.ndarray) -> np.ndarray:
        if len(poses) == 0:
            return np.zeros(0)
        if self._H_taken is None:
            diags = [self.diagonal(c) for c in self.taken]
            self._H_taken = torch.stack(diags).sum(0) if diags else torch.zeros_like(self.diagonal(poses[0]))
        H = self._H_taken + sum((self.diagonal(c) for c in planned), torch.zeros_like(self._H_taken))
        return expected_information_gain(H, [self.diagonal(c) for c in poses], self.lam)


class CoverageValue:
    """The box coverage a view adds (module docstring). box_pose [4,4] and extents [3]: the
    perceived box (object frame); taken [T,3]: camera positions of the views taken."""

    def __init__(self, box_pose: np.ndarray, extents: np.ndarray, taken: np.ndarray, cfg: GainConfig) -> None:
        self.s, self.counts = seen_surface(box_pose, extents, taken, cfg)
        self.grazing, self.sat = cfg.grazing_deg, cfg.saturation

    def __call__(self, poses: np.ndarray, planned: np.ndarray) -> np.ndarray:
        counts = self.counts + visibility(self.s, np.asarray(planned).reshape(-1, 4, 4)[:, :3, 3], self.grazing).sum(0)
        vis = visibility(self.s, np.asarray(poses).reshape(-1, 4, 4)[:, :3, 3], self.grazing)
        return added_coverage(self.s, counts, vis, self.sat)
