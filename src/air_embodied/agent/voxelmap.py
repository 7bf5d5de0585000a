"""The voxel map gamma (paper eq. 7): a regular grid over the task space around the object,
in the object frame, holding one value per voxel for each named attribute.

Attributes used by the agent (docs/agent.md):
    omega     phi_Omega: the uncertainty Omega of a view from the voxel centre looking at the
              object's centre (sampled, then nearest-neighbour filled)
    sampled   1 where Omega was rendered, 0 where it was filled
    observable phi_o: 1 where the robot can place the camera (IK, collision-free), else 0
    target    phi_t: index+1 of the reasoner's target region the voxel views, 0 for none
    action    phi_a: the best end-effector trajectory score of a point in the voxel (0: none)

The map is a mapping object (ActiveGS's ``mapping/``): planners read and write it, it does
not plan. ``transformed`` moves it rigidly with the object.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..fileio import atomic_write


@dataclass
class VoxelMap:
    """origin [3]: the centre of voxel (0,0,0) in the map frame; voxel: edge length (m);
    shape (nx, ny, nz); T_frame_map [4,4]: the map's pose in the frame it is read in (the
    object frame; identity unless the map was moved); attrs: name -> [nx,ny,nz] float32."""

    origin: np.ndarray
    voxel: float
    shape: tuple[int, int, int]
    T_frame_map: np.ndarray = field(default_factory=lambda: np.eye(4))
    attrs: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def around(cls, center: np.ndarray, half_size: float, voxel: float) -> VoxelMap:
        """A cube of voxels of edge ``voxel`` covering ``center`` +- ``half_size``."""
        if voxel <= 0 or half_size <= 0:
            raise ValueError(f"voxel map: voxel ({voxel}) and half_size ({half_size}) must be > 0")
        n = int(np.ceil(2 * half_size / voxel))
        origin = np.asarray(center, float) - (n - 1) / 2 * voxel
        return cls(origin, float(voxel), (n, n, n))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def centers(self) -> np.ndarray:
        """[nx*ny*nz, 3] voxel centres in the frame (C order of the grid)."""
        idx = np.stack(np.meshgrid(*[np.arange(s) for s in self.shape], indexing="ij"), -1).reshape(-1, 3)
        p = self.origin + idx * self.voxel
        return p @ self.T_frame_map[:3, :3].T + self.T_frame_map[:3, 3]

    def index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flat indices [N], inside [N] bool) of the voxels holding ``points`` [N,3] (frame)."""
        T = np.linalg.inv(self.T_frame_map)
        p = np.asarray(points, float).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        ijk = np.round((p - self.origin) / self.voxel).astype(int)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.shape)), 1)
        flat = np.ravel_multi_index(np.clip(ijk, 0, np.array(self.shape) - 1).T, self.shape)
        return flat, inside

    def read(self, name: str, points: np.ndarray, default: float = 0.0) -> np.ndarray:
        """[N] values of attribute ``name`` at ``points`` [N,3] (``default`` outside)."""
        if name not in self.attrs:
            raise KeyError(f"voxel map has no attribute {name!r}; it has {sorted(self.attrs)}")
        flat, inside = self.index(points)
        return np.where(inside, self.attrs[name].reshape(-1)[flat], default)

    def write(self, name: str, points: np.ndarray, values) -> None:
        """Set attribute ``name`` at the voxels holding ``points`` (outside ones ignored);
        creates the attribute (zeros) on first write."""
        a = self.attrs.setdefault(name, np.zeros(self.shape, np.float32)).reshape(-1)
        flat, inside = self.index(points)
        a[flat[inside]] = np.broadcast_to(np.asarray(values, np.float32), flat.shape)[inside]

    def fill_nearest(self, name: str, points: np.ndarray, values: np.ndarray) -> None:
        """Attribute ``name`` everywhere from the nearest of the samples at ``points`` [S,3]
        with ``values`` [S] (paper: small view changes change Omega little)."""
        _, j = cKDTree(np.asarray(points, float)).query(self.centers())
        self.attrs[name] = np.asarray(values, np.float32)[j].reshape(self.shape)

    def transformed(self, T: np.ndarray) -> VoxelMap:
        """The same map carried by the rigid motion ``T`` [4,4] (frame -> new frame): what was
        at p is read at T p."""
        return VoxelMap(
            self.origin.copy(),
            self.voxel,
            self.shape,
            np.asarray(T, float) @ self.T_frame_map,
            {k: v.copy() for k, v in self.attrs.items()},
        )

    def save(self, path: str | Path, **extra) -> None:
        """npz with origin, voxel, shape, T_frame_map, centers and every attribute (and
        ``extra`` arrays), written atomically."""
        arrays = dict(
            origin=self.origin,
            voxel=self.voxel,
            shape=np.array(self.shape),
            T_frame_map=self.T_frame_map,
            centers=self.centers().astype(np.float32),
            **{f"attr_{k}": v for k, v in self.attrs.items()},
            **extra,
        )
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def load(cls, path: str | Path) -> VoxelMap:
        z = np.load(path)
        attrs = {k[5:]: z[k] for k in z.files if k.startswith("attr_")}
        return cls(z["origin"], float(z["voxel"]), tuple(int(v) for v in z["shape"]), z["T_frame_map"], attrs)
