"""Captured RGB-D datasets on disk, in nerfstudio's ``transforms.json`` layout.

Per frame: ``file_path`` (RGB PNG), ``depth_file_path`` (16-bit PNG, millimetres,
``depth_unit_scale_factor`` 0.001), ``mask_path`` (8-bit PNG, 255 = object) and
``transform_matrix`` (camera-to-world in nerfstudio's OpenGL convention). We add
``commanded_transform_matrix`` (the requested pose, same convention) and free-form
``extra``. Frames are written image-first and the JSON is replaced atomically, so a run
killed mid-capture loses nothing that was listed.

``points3D.ply`` (``ply_file_path``) holds a starting point cloud, as nerfstudio's
splatfacto and OpenSplat expect: the frames' masked depth back-projected in the dataset's
frame, coloured, at most ``POINTS_PER_FRAME`` per frame and ``MAX_POINTS`` in all.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from .fileio import atomic_write

_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes
POINTS_PER_FRAME = 500
MAX_POINTS = 5000


@dataclass
class Frame:
    """One frame read back: rgb [H,W,3] float32, depth [H,W] float32 m, mask [H,W] bool,
    c2w [4,4] OpenCV, c2w_commanded [4,4] OpenCV or None, extra dict."""

    rgb: np.ndarray
    depth: np.ndarray | None
    mask: np.ndarray | None
    c2w: np.ndarray
    c2w_commanded: np.ndarray | None
    extra: dict


class DatasetError(ValueError):
    pass


def encode_rgb(rgb: np.ndarray) -> np.ndarray:
    """[H,W,3] float in [0,1] -> uint8, as stored."""
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def encode_depth(depth: np.ndarray, scale: float = 0.001) -> np.ndarray:
    """[H,W] metres -> uint16 in units of ``scale`` (mm), as stored; 0 = no data."""
    return np.clip(np.round(np.asarray(depth) / scale), 0, 65535).astype(np.uint16)


def decode_rgb(img: np.ndarray) -> np.ndarray:
    return np.asarray(img, dtype=np.float32) / 255.0


def decode_depth(img: np.ndarray, scale: float = 0.001) -> np.ndarray:
    return np.asarray(img, dtype=np.float32) * scale


def as_stored(rgb: np.ndarray, depth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """The values a frame has after a round trip through the dataset (8-bit RGB, mm depth):
    train on these, and a resumed run sees exactly the same data."""
    return decode_rgb(encode_rgb(rgb)), None if depth is None else decode_depth(encode_depth(depth))


def _write_json(path: Path, obj) -> None:
    atomic_write(path, json.dumps(obj, indent=1).encode())


class DatasetWriter:
    """Append frames to ``root`` (created if needed; an existing dataset is continued).

    Args:
        K: [3,3] intrinsics, width/height: pixels, meta: extra top-level JSON keys.
    """

    def __init__(self, root: str | Path, K: np.ndarray, width: int, height: int, meta: dict | None = None) -> None:
        self.root = Path(root)
        for sub in ("images", "depth", "masks"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.json_path = self.root / "transforms.json"
        self._points = None  # points3D.ply's rows, once read or written
        if self.json_path.exists():
            self.data = read_transforms(self.root)
            if (self.data["w"], self.data["h"]) != (width, height):
                raise DatasetError(
                    f"{self.json_path}: existing dataset is {self.data['w']}x{self.data['h']}, cannot append "
                    f"{width}x{height} frames"
                )
        else:
            self.data = {
                "camera_model": "OPENCV",
                "fl_x": float(K[0, 0]),
                "fl_y": float(K[1, 1]),
                "cx": float(K[0, 2]),
                "cy": float(K[1, 2]),
                "w": int(width),
                "h": int(height),
                "k1": 0.0,
                "k2": 0.0,
                "p1": 0.0,
                "p2": 0.0,
                "depth_unit_scale_factor": 0.001,
                "frames": [],
                **(meta or {}),
            }
            _write_json(self.json_path, self.data)

    def __len__(self) -> int:
        return len(self.data["frames"])

    def add(
        self,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        mask: np.ndarray | None,
        c2w: np.ndarray,
        c2w_commanded: np.ndarray | None = None,
        extra: dict | None = None,
        world_c2w: np.ndarray | None = None,
    ) -> int:
        """Write one frame; returns its index. ``c2w`` is the pose in the dataset's frame;
        ``world_c2w``, when that frame is not the world (an object frame), the world pose
        (written as ``world_transform_matrix``, same convention)."""
        i = len(self)
        name = f"frame_{i:05d}.png"
        Image.fromarray(encode_rgb(rgb)).save(self.root / "images" / name)
        fr = {"file_path": f"images/{name}", "transform_matrix": (np.asarray(c2w) @ _GL).tolist()}
        if depth is not None:
            Image.fromarray(encode_depth(depth, self.data["depth_unit_scale_factor"])).save(self.root / "depth" / name)
            fr["depth_file_path"] = f"depth/{name}"
        if mask is not None:
            Image.fromarray(np.asarray(mask, dtype=np.uint8) * 255).save(self.root / "masks" / name)
            fr["mask_path"] = f"masks/{name}"
        if world_c2w is not None:
            fr["world_transform_matrix"] = (np.asarray(world_c2w) @ _GL).tolist()
        if c2w_commanded is not None:
            fr["commanded_transform_matrix"] = (np.asarray(c2w_commanded) @ _GL).tolist()
        if extra:
            fr["extra"] = extra
        if depth is not None:
            self._add_points(rgb, depth, mask, c2w, i)
        self.data["frames"].append(fr)
        _write_json(self.json_path, self.data)
        return i

    def _add_points(self, rgb, depth, mask, c2w, i: int) -> None:
        """Append the frame's back-projected (masked) depth to ``points3D.ply``."""
        from plyfile import PlyData, PlyElement

        from .geometry import backproject

        sel = np.asarray(depth) > 0
        if mask is not None:
            sel &= np.asarray(mask, bool)
        K = intrinsics(self.data)
        pts = backproject(np.asarray(depth, dtype=np.float64), K, np.asarray(c2w, dtype=np.float64), sel)
        cols = encode_rgb(np.asarray(rgb))[sel]
        pick = np.random.default_rng(i).permutation(len(pts))[:POINTS_PER_FRAME]
        path = self.root / "points3D.ply"
        new = np.empty(
            len(pick), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
        )
        for k, a in zip(("x", "y", "z"), pts[pick].T):
            new[k] = a
        for k, a in zip(("red", "green", "blue"), cols[pick].T):
            new[k] = a
        if self._points is None:  # read once: a continued dataset's points so far
            self._points = (
                PlyData.read(str(path))["vertex"].data if path.exists() and self.data.get("ply_file_path") else new[:0]
            )
        new = np.concatenate([self._points, new])
        if len(new) > MAX_POINTS:  # thin evenly over the frames, deterministically
            new = new[np.random.default_rng(len(new)).permutation(len(new))[:MAX_POINTS]]
        atomic_write(path, PlyData([PlyElement.describe(new, "vertex")], text=False).write)
        self._points = new
        self.data["ply_file_path"] = "points3D.ply"


def read_transforms(root: str | Path) -> dict:
    path = Path(root) / "transforms.json"
    if not path.is_file():
        raise DatasetError(f"{path}: no transforms.json (is this a capture directory?)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    for k in ("fl_x", "fl_y", "cx", "cy", "w", "h", "frames"):
        if k not in data:
            raise DatasetError(f"{path}: missing key {k!r}")
    return data


def intrinsics(data: dict) -> np.ndarray:
    return np.array([[data["fl_x"], 0, data["cx"]], [0, data["fl_y"], data["cy"]], [0, 0, 1.0]])


def load_frames(root: str | Path) -> tuple[list[Frame], np.ndarray]:
    """All frames of a dataset (OpenCV poses) and its K."""
    root = Path(root)
    data = read_transforms(root)
    scale = float(data.get("depth_unit_scale_factor", 0.001))
    frames = []
    for i, fr in enumerate(data["frames"]):
        try:
            rgb = decode_rgb(Image.open(root / fr["file_path"]).convert("RGB"))
            depth = decode_depth(Image.open(root / fr["depth_file_path"]), scale) if "depth_file_path" in fr else None
            mask = np.asarray(Image.open(root / fr["mask_path"])) > 127 if "mask_path" in fr else None
        except (OSError, KeyError) as e:
            raise DatasetError(f"{root}: frame {i} cannot be read ({e})") from e
        cmd = fr.get("commanded_transform_matrix")
        frames.append(
            Frame(
                rgb,
                depth,
                mask,
                np.asarray(fr["transform_matrix"]) @ _GL,
                None if cmd is None else np.asarray(cmd) @ _GL,
                fr.get("extra", {}),
            )
        )
    return frames, intrinsics(data)
