"""Geometry: TSDF fusion of rendered depth, marching cubes, Accuracy / Completeness /
Chamfer / F-score against the ground-truth mesh (docs/episode.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class GeometryMetrics:
    """Distances in metres. accuracy: mean reconstruction->GT; completeness: mean
    GT->reconstruction; chamfer = (accuracy + completeness) / 2; fscore at ``tau`` m:
    harmonic mean of precision (rec points within tau of GT) and recall (GT within tau)."""

    accuracy: float
    completeness: float
    chamfer: float
    fscore: float
    precision: float
    recall: float
    tau: float


def point_metrics(rec: np.ndarray, gt: np.ndarray, tau: float = 0.005) -> GeometryMetrics:
    """Metrics between two point sets [N,3], [M,3] (m). An empty reconstruction scores
    infinite distances and F-score 0."""
    if len(rec) == 0:
        return GeometryMetrics(float("inf"), float("inf"), float("inf"), 0.0, 0.0, 0.0, tau)
    d_rg, _ = cKDTree(gt).query(rec)
    d_gr, _ = cKDTree(rec).query(gt)
    acc, comp = float(d_rg.mean()), float(d_gr.mean())
    p, r = float((d_rg < tau).mean()), float((d_gr < tau).mean())
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return GeometryMetrics(acc, comp, (acc + comp) / 2, f, p, r, tau)


def tsdf_fusion(depths, c2ws, K: np.ndarray, center: np.ndarray, half_size: float, voxel: float, trunc_vox: float = 4.0):
    """Fuse planar-z depth maps into a TSDF on a cube around ``center``.

    Args: depths: list of [H,W] (0 = no data); c2ws: list of [4,4] OpenCV poses; K [3,3];
    half_size: half the cube edge (m); voxel: edge length (m). Returns (tsdf [n,n,n] in
    units of the truncation distance, weight [n,n,n], origin [3]).
    """
    n = int(np.ceil(2 * half_size / voxel))
    origin = np.asarray(center, float) - half_size
    ii = (np.arange(n) + 0.5) * voxel
    X, Y, Z = np.meshgrid(origin[0] + ii, origin[1] + ii, origin[2] + ii, indexing="ij")
    P = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    tsdf = np.ones(len(P), np.float32)
    wsum = np.zeros(len(P), np.float32)
    trunc = trunc_vox * voxel
    for depth, c2w in zip(depths, c2ws):
        H, W = depth.shape
        w2c = np.linalg.inv(c2w)
        pc = P @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        ok = z > 1e-6
        u = np.full(len(P), -1, np.int64)
        v = np.full(len(P), -1, np.int64)
        u[ok] = np.floor(K[0, 0] * pc[ok, 0] / z[ok] + K[0, 2]).astype(np.int64)
        v[ok] = np.floor(K[1, 1] * pc[ok, 1] / z[ok] + K[1, 2]).astype(np.int64)
        ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = np.zeros(len(P), np.float32)
        d[ok] = depth[v[ok], u[ok]]
        sdf = d - z
        # pixels without depth carve nothing: at silhouette rims a nearest-pixel lookup
        # can miss the surface and would otherwise mark the object's inside as empty
        upd = ok & (d > 0) & (sdf > -trunc)
        val = np.clip(sdf / trunc, -1, 1)
        tsdf[upd] = (tsdf[upd] * wsum[upd] + val[upd]) / (wsum[upd] + 1)
        wsum[upd] += 1
    return tsdf.reshape(n, n, n), wsum.reshape(n, n, n), origin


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
