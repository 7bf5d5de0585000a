"""``air-embodied capture`` end to end: the dataset on disk is consistent with the mesh."""

from __future__ import annotations

import json

import numpy as np
import trimesh

from air_embodied.cli import main
from air_embodied.dataset import load_frames
from air_embodied.world.camera import backproject


def test_capture_writes_a_dataset_whose_depth_lies_on_the_mesh(tmp_path, capsys):
    out = tmp_path / "cap"
    rc = main(["capture", "--object", "can", "--views", "4", "--resolution", "128", "--out", str(out), "--pose-error", "exact"])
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


def test_capture_rejects_bad_arguments(tmp_path, capsys):
    assert main(["capture", "--object", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "neither a built-in object" in capsys.readouterr().err
    assert main(["capture", "--resolution", "10", "--out", str(tmp_path / "x")]) == 2
