"""``air-embodied capture`` end to end: the dataset on disk is consistent with the mesh."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from air_embodied.cli import main
from air_embodied.dataset import load_frames
from air_embodied.world.camera import backproject


@pytest.mark.slow
def test_capture_writes_a_dataset_whose_depth_lies_on_the_mesh(tmp_path, capsys):
    out = tmp_path / "cap"
    rc = main(
        [
            "capture",
            "--object",
            "can",
            "--views",
            "4",
            "--resolution",
            "128",
            "--out",
            str(out),
            "--pose-error",
            "exact",
        ]
    )
    assert rc == 0
    data = json.loads((out / "transforms.json").read_text())
    assert len(data["frames"]) == 4 and data["w"] == 128 and data["depth_unit_scale_factor"] == 0.001
    for key in ("file_path", "depth_file_path", "mask_path", "transform_matrix"):
        assert key in data["frames"][0]
    rec = json.loads((out / "object.json").read_text())
    mesh = trimesh.load(rec["mesh_path"], force="mesh", process=False)
    mesh.apply_scale(rec["scale"])
    mesh.apply_translation(rec["offset"])
    mesh.apply_transform(np.array(rec["pose"]))
    frames, K = load_frames(out)
    for fr in frames:
        # transform_matrix is OpenGL; load_frames converts back to OpenCV
        pts = backproject(fr.depth, K, fr.c2w, fr.mask)
        _, d, _ = trimesh.proximity.closest_point(mesh, pts[:: max(1, len(pts) // 1000)])
        assert np.median(d) < 1.5e-3  # 1 mm depth quantisation of the PNG included
    assert "wrote 4 views" in capsys.readouterr().out
    # the starting point cloud other tools (splatfacto, OpenSplat) need lies on the mesh too
    from plyfile import PlyData

    assert data["ply_file_path"] == "points3D.ply"
    v = PlyData.read(str(out / "points3D.ply"))["vertex"].data
    assert len(v) == 4 * 500
    pts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    _, d, _ = trimesh.proximity.closest_point(mesh, pts[::10])
    assert np.median(d) < 1.5e-3
    assert np.ptp(np.stack([v["red"], v["green"], v["blue"]], 1), axis=0).max() > 50  # coloured, not blank
    # a second capture into the same folder appends frames (and points)
    assert (
        main(
            [
                "capture",
                "--object",
                "can",
                "--views",
                "3",
                "--resolution",
                "128",
                "--out",
                str(out),
                "--pose-error",
                "exact",
                "--seed",
                "1",
            ]
        )
        == 0
    )
    data2 = json.loads((out / "transforms.json").read_text())
    assert len(data2["frames"]) == 7 and data2["frames"][:4] == data["frames"]
    assert len(PlyData.read(str(out / "points3D.ply"))["vertex"].data) == 7 * 500
    # another size is refused
    assert main(["capture", "--object", "can", "--views", "2", "--resolution", "64", "--out", str(out)]) == 2
    assert "cannot append 64x64" in capsys.readouterr().err


def test_capture_rejects_bad_arguments(tmp_path, capsys):
    assert main(["capture", "--object", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "neither a built-in object" in capsys.readouterr().err
    assert main(["capture", "--resolution", "10", "--out", str(tmp_path / "x")]) == 2
