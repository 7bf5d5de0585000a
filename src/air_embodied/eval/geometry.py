"""Geometry: TSDF fusion of rendered depth, marching cubes, Accuracy / Completeness /
Chamfer / F-score against the ground-truth mesh (docs/episode.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.spatial import cKDTree


@dataclass
class GeometryMetrics:
    """Distances in metres. accuracy: mean reconstruction->GT; completeness: mean
    GT->reconstruction; chamfer = (accuracy + completeness) / 2; fscore at ``tau`` m:
    harmonic mean of precision (rec points within tau of GT) and recall (GT within tau);
    fscores: the F-score at each further threshold asked for, {tau (m): F}."""

    accuracy: float
    completeness: float
    chamfer: float
    fscore: float
    precision: float
    recall: float
    tau: float
    fscores: dict = field(default_factory=dict)


def _fscore(d_rg: np.ndarray, d_gr: np.ndarray, tau: float) -> tuple[float, float, float]:
    """(F, precision, recall) at ``tau`` m from the two directions' nearest distances."""
    p, r = float((d_rg < tau).mean()), float((d_gr < tau).mean())
    return (2 * p * r / (p + r) if p + r > 0 else 0.0), p, r


def point_metrics(rec: np.ndarray, gt: np.ndarray, tau: float = 0.005, taus: tuple = ()) -> GeometryMetrics:
    """Metrics between two point sets [N,3], [M,3] (m); ``taus``: further F-score
    thresholds (m). An empty reconstruction scores infinite distances and F-score 0."""
    if len(rec) == 0:
        inf = float("inf")
        return GeometryMetrics(inf, inf, inf, 0.0, 0.0, 0.0, tau, {float(t): 0.0 for t in taus})
    d_rg, _ = cKDTree(gt).query(rec)
    d_gr, _ = cKDTree(rec).query(gt)
    acc, comp = float(d_rg.mean()), float(d_gr.mean())
    f, p, r = _fscore(d_rg, d_gr, tau)
    return GeometryMetrics(
        acc, comp, (acc + comp) / 2, f, p, r, tau, {float(t): _fscore(d_rg, d_gr, t)[0] for t in taus}
    )


@numba.njit(parallel=True, cache=True)
def _fuse(origin, voxel, n, depths, w2cs, K, trunc):
    """Running-average TSDF per voxel over the views in order (one thread per x slab)."""
    tsdf = np.ones((n, n, n), np.float32)
    wsum = np.zeros((n, n, n), np.float32)
    H, W = depths.shape[1], depths.shape[2]
    for i in numba.prange(n):
        px = origin[0] + (i + 0.5) * voxel
        for j in range(n):
            py = origin[1] + (j + 0.5) * voxel
            for k in range(n):
                pz = origin[2] + (k + 0.5) * voxel
                for c in range(depths.shape[0]):
                    R = w2cs[c]
                    x = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + R[0, 3]
                    y = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + R[1, 3]
                    z = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + R[2, 3]
                    if z <= 1e-6:
                        continue
                    u = int(np.floor(K[0, 0] * x / z + K[0, 2]))
                    v = int(np.floor(K[1, 1] * y / z + K[1, 2]))
                    if u < 0 or u >= W or v < 0 or v >= H:
                        continue
                    d = depths[c, v, u]
                    sdf = d - z
                    # pixels without depth carve nothing: at silhouette rims a nearest-pixel
                    # lookup can miss the surface and would otherwise mark the inside empty
                    if d <= 0 or sdf <= -trunc:
                        continue
                    val = min(max(sdf / trunc, -1.0), 1.0)
                    tsdf[i, j, k] = (tsdf[i, j, k] * wsum[i, j, k] + val) / (wsum[i, j, k] + 1.0)
                    wsum[i, j, k] += 1.0
    return tsdf, wsum


def tsdf_fusion(
    depths, c2ws, K: np.ndarray, center: np.ndarray, half_size: float, voxel: float, trunc_vox: float = 4.0
):
    """Fuse planar-z depth maps into a TSDF on a cube around ``center`` (compiled; each
    voxel takes the depth of the pixel its centre projects into).

    Args: depths: list of [H,W] (0 = no data); c2ws: list of [4,4] OpenCV poses; K [3,3];
    half_size: half the cube edge (m); voxel: edge length (m). Returns (tsdf [n,n,n] in
    units of the truncation distance, weight [n,n,n], origin [3]).
    """
    n = int(np.ceil(2 * half_size / voxel))
    origin = np.asarray(center, float) - half_size
    D = (
        np.ascontiguousarray(np.stack([np.asarray(d, np.float32) for d in depths]))
        if len(depths)
        else np.zeros((0, 1, 1), np.float32)
    )
    w2c = (
        np.ascontiguousarray(np.stack([np.linalg.inv(np.asarray(c, float)) for c in c2ws]))
        if len(c2ws)
        else np.zeros((0, 4, 4))
    )
    tsdf, wsum = _fuse(origin, float(voxel), n, D, w2c, np.asarray(K, float), float(trunc_vox * voxel))
    return tsdf, wsum, origin


def tsdf_mesh(tsdf: np.ndarray, weight: np.ndarray, origin: np.ndarray, voxel: float):
    """Marching cubes (scikit-image) at the zero level -> trimesh.Trimesh (world, m), or
    an empty mesh when the TSDF has no surface."""
    import trimesh
    from skimage.measure import marching_cubes

    if not ((tsdf < 0) & (weight > 0)).any() or not ((tsdf > 0) & (weight > 0)).any():
        return trimesh.Trimesh()
    verts, faces, _, _ = marching_cubes(tsdf, level=0.0)
    # keep only faces inside cubes whose 8 corners were all observed: elsewhere the
    # zero crossing is between observed and never-updated voxels, not a surface
    obs = weight > 0
    lo = np.clip(np.floor(verts).astype(np.int64), 0, np.array(tsdf.shape) - 2)
    ok = np.ones(len(verts), bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ok &= obs[lo[:, 0] + dx, lo[:, 1] + dy, lo[:, 2] + dz]
    faces = faces[ok[faces].all(1)]
    if len(faces) == 0:
        return trimesh.Trimesh()
    verts = origin + (verts + 0.5) * voxel
    return trimesh.Trimesh(verts, faces[:, ::-1], process=False)


def sample_surface(mesh, n: int, seed: int = 0) -> np.ndarray:
    """[n,3] area-uniform points on a mesh (fixed seed); [0,3] for an empty mesh."""
    import trimesh

    if len(mesh.faces) == 0:
        return np.zeros((0, 3))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)
