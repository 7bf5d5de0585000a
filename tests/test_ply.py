"""3DGS PLY round trip and layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from plyfile import PlyData

from air_embodied.splat.gaussians import from_points
from air_embodied.splat.ply import load_ply, save_ply


def _model(deg=3, n=50):
    g = torch.Generator().manual_seed(0)
    m = from_points(torch.rand(n, 3, generator=g), torch.rand(n, 3, generator=g), sh_degree=deg)
    m.shN = torch.randn(m.shN.shape, generator=g)
    m.quats = torch.randn(n, 4, generator=g)
    m.opacities = torch.randn(n, generator=g)
    return m


@pytest.mark.parametrize("deg", [0, 1, 3])
def test_round_trip_is_exact(tmp_path, deg):
    m = _model(deg)
    back = load_ply(save_ply(m, tmp_path / "m.ply"))
    for k, v in m.params().items():
        assert torch.equal(getattr(back, k), v), k
    assert back.sh_degree == deg


def test_standard_layout_channel_major(tmp_path):
    m = _model(1, n=3)
    save_ply(m, tmp_path / "m.ply")
    v = PlyData.read(str(tmp_path / "m.ply"))["vertex"]
    names = v.data.dtype.names
    assert names[:9] == ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2")
    assert names[-8:] == ("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
    # f_rest channel-major: first the 3 R coefficients, then G, then B
    assert np.float32(v["f_rest_0"][1]) == m.shN[1, 0, 0].item()
    assert np.float32(v["f_rest_1"][1]) == m.shN[1, 1, 0].item()
    assert np.float32(v["f_rest_3"][1]) == m.shN[1, 0, 1].item()


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such PLY"):
        load_ply(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"this is not a ply")
    with pytest.raises(ValueError, match="bad.ply: not a readable PLY"):
        load_ply(bad)


def test_from_points_rejects_bad_clouds():
    with pytest.raises(ValueError, match="empty"):
        from_points(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        from_points(np.array([[0, 0, np.nan]]), np.zeros((1, 3)))
