"""The observed object: point cloud, axis-aligned and oriented boxes, centroid, 2D masks.

Everything is computed from masked depth, intrinsics and camera poses, in the frame those
poses are given in (the world, or the object frame). Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from ..geometry import backproject, make_pose, project, transform_points


@dataclass(frozen=True)
class RGBD:
    """One posed capture: rgb [H,W,3] float in [0,1], depth [H,W] planar z m (0 = none),
    mask [H,W] bool (object pixels), K [3,3], c2w [4,4] OpenCV camera-to-frame."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    c2w: np.ndarray

    @classmethod
    def of(cls, capture) -> RGBD:
        """From anything with these fields as arrays or CPU tensors (an ``Observation``,
        a trainer ``View``)."""
        a = lambda x: np.asarray(x)
        return cls(
            a(capture.rgb),
            a(capture.depth),
            a(capture.mask),
            a(capture.K).astype(np.float64),
            a(capture.c2w).astype(np.float64),
        )


def observed_points(frames: list[RGBD]) -> tuple[np.ndarray, np.ndarray]:
    """Object points [N,3] (frame of the poses) and their colours [N,3] from masked depth."""
    pts, cols, _ = observed_cloud(frames)
    return pts, cols


def observed_cloud(frames: list[RGBD]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``observed_points`` and, for each point, the centre [N,3] of the camera that saw it
    (frame of the poses): the side of the surface the point lies on is the camera's."""
    pts, cols, eyes = [], [], []
    for f in frames:
        sel = np.asarray(f.mask, bool) & (np.asarray(f.depth) > 0)
        pts.append(backproject(np.asarray(f.depth), np.asarray(f.K), np.asarray(f.c2w), sel))
        cols.append(np.asarray(f.rgb)[sel])
        eyes.append(np.broadcast_to(np.asarray(f.c2w, np.float64)[:3, 3], pts[-1].shape))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pts), np.concatenate(cols).astype(np.float64), np.concatenate(eyes)


def voxel_downsample(points: np.ndarray, voxel: float, *values: np.ndarray) -> tuple[np.ndarray, ...]:
    """One point per occupied voxel (the first in input order; deterministic), with the
    matching rows of ``values``."""
    if len(points) == 0:
        return (points, *values)
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first.sort()
    return (points[first], *(v[first] for v in values))


def _min_area_rectangle(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre [2], size [2] (long, short) and angle (rad, of the long side) of the
    smallest rectangle around 2D points (rotating calipers over the convex hull)."""
    try:
        hull = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):  # degenerate: collinear or too few points
        hull = xy
    best = None
    for i in range(len(hull)):
        e = hull[(i + 1) % len(hull)] - hull[i]
        n = np.linalg.norm(e)
        if n < 1e-12:
            continue
        a = np.arctan2(e[1], e[0])
        R = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # rotate by -a
        p = hull @ R.T
        lo, hi = p.min(0), p.max(0)
        area = float(np.prod(hi - lo))
        if best is None or area < best[0]:
            best = (area, a, lo, hi, R)
    if best is None:
        return xy.mean(0), np.zeros(2), 0.0
    _, a, lo, hi, R = best
    size = hi - lo
    centre = R.T @ ((lo + hi) / 2)
    if size[1] > size[0]:  # report the long side first
        size, a = size[::-1], a + np.pi / 2
    return centre, size, float(np.arctan2(np.sin(a), np.cos(a)))


@dataclass(frozen=True)
class ObjectEstimate:
    """The object as observed, in the frame of the input poses (z up).

    points [N,3], colors [N,3]; aabb [2,3] (min, max corners); obb_pose [4,4]: the oriented
    box's centre and axes (x: long side of the footprint, y: short side, z: up);
    obb_extents [3] (long, short, height); centroid [3]: mean of the observed points;
    n_frames: captures it rests on.
    """

    points: np.ndarray
    colors: np.ndarray
    aabb: np.ndarray
    obb_pose: np.ndarray
    obb_extents: np.ndarray
    centroid: np.ndarray
    n_frames: int

    @property
    def center(self) -> np.ndarray:
        """Centre of the axis-aligned box [3]."""
        return self.aabb.mean(0)

    @property
    def extent(self) -> np.ndarray:
        """Size of the axis-aligned box [3] (x, y, z)."""
        return self.aabb[1] - self.aabb[0]

    @property
    def height(self) -> float:
        return float(self.obb_extents[2])

    @property
    def footprint(self) -> tuple[float, float]:
        """(long, short) sides of the smallest rectangle around the footprint, m."""
        return float(self.obb_extents[0]), float(self.obb_extents[1])

    @property
    def radius(self) -> float:
        """Half the diagonal of the axis-aligned box: a sphere about ``center`` holds it."""
        return float(np.linalg.norm(self.extent) / 2)

    @property
    def bottom_center(self) -> np.ndarray:
        return np.array([*self.center[:2], self.aabb[0, 2]])

    def transformed(self, T: np.ndarray, support_z: float | None = None) -> ObjectEstimate:
        """The same observed object seen from another frame (``T`` maps this frame to it):
        the points move rigidly and the boxes are fitted again there (z up)."""
        return estimate_from_points(transform_points(T, self.points), self.colors, support_z, self.n_frames)

    def mask(self, K: np.ndarray, c2w: np.ndarray, width: int, height: int) -> np.ndarray:
        """The object's 2D silhouette [H,W] bool in any view (see ``mask_in_view``)."""
        return mask_in_view(self.points, K, c2w, width, height)

    def summary(self) -> dict:
        """JSON-ready numbers (m) for logs and the run directory."""
        return {
            "center": self.center.tolist(),
            "extent": self.extent.tolist(),
            "centroid": self.centroid.tolist(),
            "height": self.height,
            "footprint": list(self.footprint),
            "obb_pose": self.obb_pose.tolist(),
            "obb_extents": self.obb_extents.tolist(),
            "n_points": int(len(self.points)),
            "n_frames": self.n_frames,
        }


def estimate_object(frames: list[RGBD], support_z: float | None = 0.0, max_points: int = 60_000) -> ObjectEstimate:
    """Estimate the object's boxes and centroid from masked depth.

    Args:
        frames: posed captures (masks select the object).
        support_z: height of the surface the object rests on in this frame (the table top,
            z = 0 in the world), used as the bottom of both boxes because a resting
            object's bottom is never seen; None when the object is not known to rest there
            (e.g. in the object frame after it was knocked over).
        max_points: the cloud is voxel-thinned to about this many points.

    Raises:
        ValueError: if no frame shows the object.
    """
    pts, cols = observed_points(frames)
    if len(pts) < 10:
        raise ValueError(
            f"the object is visible in too few pixels ({len(pts)}) of {len(frames)} captures to estimate it"
        )
    return estimate_from_points(pts, cols, support_z, len(frames), max_points)


def estimate_from_points(
    pts: np.ndarray, cols: np.ndarray, support_z: float | None = None, n_frames: int = 0, max_points: int = 60_000
) -> ObjectEstimate:
    """``estimate_object`` on an observed point cloud [N,3] with colours [N,3]."""
    if len(pts) > max_points:  # thin evenly: voxel edge from the cloud's volume
        span = np.ptp(pts, axis=0).clip(1e-3)
        vox = float((np.prod(span) / max_points) ** (1 / 3)) * 0.5
        pts, cols = voxel_downsample(pts, vox, cols)
    lo, hi = pts.min(0), pts.max(0)
    if support_z is not None:
        lo[2] = support_z  # resting: its bottom is the support
    c2, size, ang = _min_area_rectangle(pts[:, :2])
    R = np.array([[np.cos(ang), -np.sin(ang), 0.0], [np.sin(ang), np.cos(ang), 0.0], [0.0, 0.0, 1.0]])
    obb = make_pose(R, [c2[0], c2[1], (lo[2] + hi[2]) / 2])
    return ObjectEstimate(
        points=pts,
        colors=cols,
        aabb=np.stack([lo, hi]),
        obb_pose=obb,
        obb_extents=np.array([size[0], size[1], hi[2] - lo[2]]),
        centroid=pts.mean(0),
        n_frames=n_frames,
    )


def mask_in_view(
    points: np.ndarray, K: np.ndarray, c2w: np.ndarray, width: int, height: int, close_px: int | None = None
) -> np.ndarray:
    """Silhouette [H,W] bool of a point cloud seen from ``c2w``: the pixels points project
    to, closed morphologically over the gaps between neighbouring points.

    ``close_px`` (default: from the points' projected spacing, at least 1) sets the
    structuring element's radius."""
    uv, z = project(points, K, c2w)
    ok = z > 1e-6
    u, v = np.floor(uv[ok, 0]).astype(np.int64), np.floor(uv[ok, 1]).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    m = np.zeros((height, width), bool)
    m[v[inside], u[inside]] = True
    if close_px is None:
        # expected gap: the cloud's point spacing seen at the median depth
        n = max(int(ok.sum()), 1)
        area = np.ptp(uv[ok], axis=0).prod() if n > 1 else 1.0
        close_px = int(np.clip(np.ceil(np.sqrt(area / n)), 1, 4))
    st = ndimage.generate_binary_structure(2, 1)
    st = ndimage.iterate_structure(st, close_px)
    m = ndimage.binary_closing(np.pad(m, close_px), structure=st)[close_px:-close_px, close_px:-close_px]
    return ndimage.binary_fill_holes(m)
