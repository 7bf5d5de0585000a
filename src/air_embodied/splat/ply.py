"""Standard 3DGS PLY I/O (readable by common splat viewers).

Layout: x y z nx ny nz f_dc_0..2 f_rest_0.. opacity scale_0..2 rot_0..3, float32, with
opacity as logit, scales as log and f_rest channel-major (all R coefficients, then G, B).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from ..fileio import atomic_write
from .gaussians import Gaussians


def save_ply(g: Gaussians, path: str | Path) -> Path:
    """Write ``g`` to ``path`` (binary little-endian PLY). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(g)
    means = g.means.detach().cpu().float().numpy()
    f_dc = g.sh0.detach().cpu().float().numpy().reshape(n, 3)
    f_rest = g.shN.detach().cpu().float().numpy().transpose(0, 2, 1).reshape(n, -1)  # channel-major
    cols = (
        [("x", means[:, 0]), ("y", means[:, 1]), ("z", means[:, 2])]
        + [(f"n{a}", np.zeros(n, np.float32)) for a in "xyz"]
        + [(f"f_dc_{i}", f_dc[:, i]) for i in range(3)]
        + [(f"f_rest_{i}", f_rest[:, i]) for i in range(f_rest.shape[1])]
        + [("opacity", g.opacities.detach().cpu().float().numpy())]
        + [(f"scale_{i}", g.scales.detach().cpu().float().numpy()[:, i]) for i in range(3)]
        + [(f"rot_{i}", g.quats.detach().cpu().float().numpy()[:, i]) for i in range(4)]
    )
    arr = np.empty(n, dtype=[(name, "f4") for name, _ in cols])
    for name, v in cols:
        arr[name] = v
    # a crash never leaves a half-written model
    return atomic_write(path, PlyData([PlyElement.describe(arr, "vertex")]).write)


def load_ply(path: str | Path, dtype=torch.float32) -> Gaussians:
    """Read a 3DGS PLY written by us or by other 3DGS tools."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such PLY file")
    try:
        v = PlyData.read(str(path))["vertex"]
    except Exception as e:  # plyfile raises several types for corrupt files
        raise ValueError(f"{path}: not a readable PLY file ({e})") from e
    names = v.data.dtype.names
    need = [
        "x",
        "y",
        "z",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    missing = [k for k in need if k not in names]
    if missing:
        raise ValueError(f"{path}: not a 3DGS PLY, missing vertex properties {missing}")
    rest = sorted((k for k in names if k.startswith("f_rest_")), key=lambda k: int(k.split("_")[-1]))
    if len(rest) % 3 or int(round((len(rest) // 3 + 1) ** 0.5)) ** 2 != len(rest) // 3 + 1:
        raise ValueError(f"{path}: {len(rest)} f_rest properties do not match any SH degree (expected 0, 9, 24 or 45)")
    n = len(v.data)
    col = lambda k: np.asarray(v[k], dtype=np.float32)
    stack = lambda ks: (
        torch.tensor(np.stack([col(k) for k in ks], -1), dtype=dtype) if ks else torch.zeros(n, 0, dtype=dtype)
    )
    shN = stack(rest).reshape(n, 3, -1).transpose(1, 2).contiguous()
    return Gaussians(
        means=stack(["x", "y", "z"]),
        quats=stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
        scales=stack(["scale_0", "scale_1", "scale_2"]),
        opacities=torch.tensor(col("opacity"), dtype=dtype),
        sh0=stack(["f_dc_0", "f_dc_1", "f_dc_2"])[:, None, :],
        shN=shN,
    )
