"""The viewer's layers, read through viser's server-side scene (no browser needed): a
scoring baseline's candidates coloured by score, commanded poses beside achieved ones,
failed attempts, a manipulation's TCP path, and the TSDF mesh toggle."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer is an extra: pip install -e '.[viewer]'")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from air_embodied.episode import EpisodeConfig, run_episode

    root = tmp_path_factory.mktemp("runs")
    for planner, views in (("uncertainty", 6), ("uniform-knock", 10)):
        run_episode(
            EpisodeConfig(object="tall_box", planner=planner, views=views, profile="smoke"),
            root / planner,
            progress=False,
            log=lambda *a: None,
        )
    return root


def _steps(run) -> list[dict]:
    return [json.loads(x) for x in (run / "steps.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_candidates_are_coloured_by_the_planners_scores(runs):
    from air_embodied.viewer import Viewer

    run = runs / "uncertainty"
    v = Viewer(run, port=0, robot=False)
    try:
        pick = [s for s in _steps(run) if "candidate_scores" in s][-1]
        cloud = v.server.scene.get_handle_by_name("/planner/candidates")
        assert cloud is not None
        n = len(json.loads((run / "candidates.json").read_text())["c2w"])
        assert len(cloud.points) == len(pick["candidate_scores"]) == n
        scores = np.array([-np.inf if x is None else x for x in pick["candidate_scores"]])
        assert int(np.argmax(scores)) == pick["candidate"]  # uncertainty takes the best
        red = cloud.colors[:, 0].astype(int)
        assert int(np.argmax(red)) == pick["candidate"]  # the best is the reddest
        assert (cloud.colors[~np.isfinite(scores)] == 110).all()  # not scored: grey
        # commanded poses: one grey frustum per planned view, joined to the achieved camera
        views = [s for s in _steps(run) if s.get("kind") == "view" and "achieved" in s]
        assert sum(
            v.server.scene.get_handle_by_name(f"/commanded/{j:03d}") is not None for j in range(len(_steps(run)))
        ) == len(views)
        assert len(v.server.scene.get_handle_by_name("/commanded/error").points) == len(views)
    finally:
        v.close()


@pytest.mark.slow
def test_failed_attempts_and_the_manipulation_path_follow_the_slider(runs, tmp_path):
    from air_embodied.viewer import Viewer

    run = tmp_path / "knock"
    shutil.copytree(runs / "uniform-knock", run)
    steps = _steps(run)
    k_manip = next(j for j, s in enumerate(steps) if s.get("kind") == "manipulation")
    assert steps[k_manip]["success"] and len(steps[k_manip]["waypoints"]) >= 2
    # a failed attempt just before the last view (as the episode records one)
    failed = {
        "kind": "view",
        "success": False,
        "failure": "unreachable",
        "requested": steps[-1]["requested"],
        "cost": {"joint_rad": 0, "tool_m": 0, "time_s": 0},
    }
    steps.insert(len(steps) - 1, failed)
    (run / "steps.jsonl").write_text("".join(json.dumps(s) + "\n" for s in steps))
    v = Viewer(run, port=0, robot=False)
    try:
        scene = v.server.scene
        last = len(v.state.checkpoints) - 1
        v.show(last, force=True)
        assert scene.get_handle_by_name(f"/failed/{len(steps) - 2:03d}") is not None
        path = scene.get_handle_by_name(f"/manipulation/{k_manip:03d}")
        assert path is not None and len(path.points) == len(steps[k_manip]["waypoints"]) - 1
        np.testing.assert_allclose(path.points[0, 0], np.asarray(steps[k_manip]["waypoints"])[0, :3, 3], atol=1e-6)
        v.show(0)  # the initial views: no manipulation, no failure yet
        assert scene.get_handle_by_name(f"/manipulation/{k_manip:03d}") is None
        assert scene.get_handle_by_name(f"/failed/{len(steps) - 2:03d}") is None
        # the mesh toggle: the final TSDF mesh in place of the splats, and back
        v.show_mesh.value = True
        v.show(last, force=True)
        assert scene.get_handle_by_name("/mesh") is not None and not scene.get_handle_by_name("/model").visible
        v.show_mesh.value = False
        v.show(last, force=True)
        assert scene.get_handle_by_name("/mesh") is None and scene.get_handle_by_name("/model").visible
    finally:
        v.close()


@pytest.mark.slow
def test_a_reorientation_shows_its_grasp_and_turn(runs, tmp_path):
    """A manipulation record with a grasp and phases (as ``reorient`` writes them) gets the
    bar between the pads and one tool frame per turn step."""
    from air_embodied.viewer import Viewer

    run = tmp_path / "reorient"
    shutil.copytree(runs / "uniform-knock", run)
    steps = _steps(run)
    k = next(j for j, s in enumerate(steps) if s.get("kind") == "manipulation")
    n = len(steps[k]["waypoints"])
    steps[k].update(
        manipulation="reorient",
        phases=["standoff", "grasp"] + ["turn"] * (n - 2),
        grasp={"center": [0.45, 0.0, 0.03], "axis": [0.0, 1.0, 0.0], "width_m": 0.06},
    )
    (run / "steps.jsonl").write_text("".join(json.dumps(s) + "\n" for s in steps))
    v = Viewer(run, port=0, robot=False)
    try:
        v.show(len(v.state.checkpoints) - 1, force=True)
        bar = v.server.scene.get_handle_by_name(f"/manipulation/{k:03d}_grasp")
        assert bar is not None
        np.testing.assert_allclose(bar.points[0], [[0.45, -0.03, 0.03], [0.45, 0.03, 0.03]], atol=1e-6)
        frames = [v.server.scene.get_handle_by_name(f"/manipulation/{k:03d}_turn/{i:02d}") for i in range(n)]
        assert sum(f is not None for f in frames) == n - 2
        np.testing.assert_allclose(frames[2].position, np.asarray(steps[k]["waypoints"])[2, :3, 3], atol=1e-6)
    finally:
        v.close()
