"""Simulated world: depth and masks against the mesh, IK, pose error, failures, physics."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest

from air_embodied.primitives import knock_over_waypoints, push_waypoints
from air_embodied.world import CameraConfig, Failure, ObjectError, SimWorld, WorldConfig, get_object, load_mesh, look_at
from air_embodied.world.camera import backproject
from air_embodied.world.objects import PROCEDURAL_OBJECTS, procedural_object, save_obj
from air_embodied.world.scene import SceneConfig

SHARED = Path(__file__).resolve().parents[2] / "shared" / "objects"
REAL = SHARED / "glue_2"


def _mesh_distance(mesh, points):
    import trimesh

    _, dist, _ = trimesh.proximity.closest_point(mesh, points)
    return dist


def _silhouette(mesh, K, c2w, W, H):
    """Pixel-centre coverage of the projected triangles (the mesh's exact silhouette)."""
    w2c = np.linalg.inv(c2w)
    v = mesh.vertices @ w2c[:3, :3].T + w2c[:3, 3]
    uv = v[:, :2] / v[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    out = np.zeros((H, W), bool)
    for a, b, c in uv[mesh.faces]:
        x0, x1 = int(max(np.floor(min(a[0], b[0], c[0])), 0)), int(min(np.ceil(max(a[0], b[0], c[0])), W))
        y0, y1 = int(max(np.floor(min(a[1], b[1], c[1])), 0)), int(min(np.ceil(max(a[1], b[1], c[1])), H))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1] + 0.5
        d = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(d) < 1e-12:
            continue
        l1 = ((b[1] - c[1]) * (xx - c[0]) + (c[0] - b[0]) * (yy - c[1])) / d
        l2 = ((c[1] - a[1]) * (xx - c[0]) + (a[0] - c[0]) * (yy - c[1])) / d
        inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        out[y0:y1, x0:x1] |= inside
    return out


@pytest.fixture(scope="module")
def world():
    w = SimWorld(WorldConfig(camera=CameraConfig(256, 256)))
    w.reset("tall_box")
    yield w
    w.close()


def _views(w, n=3):
    c = w.object_pose()[:3, 3] + [0, 0, 0.07]
    eyes = [c + [0.0, 0.32, 0.15], c + [0.15, -0.25, 0.22], c + [-0.05, 0.22, 0.3]][:n]
    return c, [look_at(e, c) for e in eyes]


@pytest.mark.parametrize(
    "obj",
    [
        "tall_box",
        "cup",
        pytest.param("real", marks=pytest.mark.skipif(not REAL.exists(), reason="shared real objects not present")),
    ],
)
@pytest.mark.slow
def test_backprojected_depth_lies_on_the_mesh(obj):
    w = SimWorld(WorldConfig(camera=CameraConfig(256, 256), pose_error="exact"))
    w.reset(str(REAL) if obj == "real" else obj)
    _, poses = _views(w)
    mesh = w.object_mesh_world()
    n_ok = 0
    for c2w in poses:
        o = w.move_camera(c2w)
        if not o.success:
            continue
        n_ok += 1
        pts = backproject(o.depth, o.K, o.c2w, o.mask)
        assert len(pts) > 500
        d = _mesh_distance(mesh, pts[:: max(1, len(pts) // 3000)])
        assert np.median(d) <= 1e-3, (obj, np.median(d))
    assert n_ok >= 2


def test_mask_is_the_projection_of_the_mesh(world):
    mesh = world.object_mesh_world()
    c, poses = _views(world)
    K = world.cfg.camera.K
    for c2w in poses:
        rgb, depth, mask = world.render_from(c2w)
        sil = _silhouette(mesh, K, c2w, 256, 256)
        iou = (mask & sil).sum() / (mask | sil).sum()
        assert iou >= 0.98, iou
        # the free camera sees the whole object; the table never covers it
        assert mask.sum() > 1000


def test_object_only_renders_have_fixed_background(world):
    _, poses = _views(world, 2)
    for rgb, depth, mask in world.render_object_only(np.stack(poses), background=(0.2, 0.4, 0.6)):
        assert mask.any() and (~mask).any()
        assert np.allclose(rgb[~mask], [0.2, 0.4, 0.6])
        assert (depth[~mask] == 0).all() and (depth[mask] > 0).all()


def test_object_only_renders_light_the_object_as_the_world_does(world):
    # a test view shows the object as a camera at that pose in the robot's world would:
    # the same lights, so a model of the captures can match it (the ground-truth scene's
    # own lights, with a fill from below, differed by 0.016 per channel on these views)
    _, poses = _views(world, 3)
    for c2w, (rgb, depth, mask) in zip(poses, world.render_object_only(np.stack(poses))):
        w_rgb, w_depth, w_mask = world.render_from(c2w)
        both = mask & w_mask & (np.abs(depth - w_depth) < 1e-4)  # the object's own pixels, uncovered
        assert both.sum() > 1000
        assert np.abs(rgb[both] - w_rgb[both]).max() < 1e-3, np.abs(rgb[both] - w_rgb[both]).max()


def test_ik_fk_round_trip(world):
    c, poses = _views(world, 1)
    T_site = poses[0] @ np.linalg.inv(world.T_site_cam)
    q, fail, detail = world._solve(T_site, world.joints())
    assert q is not None, detail
    T = world.ik.fk(q, world.d.qpos)
    assert np.abs(T[:3, 3] - T_site[:3, 3]).max() < 1e-5
    assert np.abs(T[:3, :3] - T_site[:3, :3]).max() < 1e-4


@pytest.mark.parametrize("mode", ["realistic", "exact"])
def test_achieved_pose_error_follows_the_configured_model(mode):
    w = SimWorld(WorldConfig(camera=CameraConfig(64, 64), pose_error=mode))
    w.reset("tall_box")
    _, poses = _views(w)
    errs = [w.move_camera(p).pose_error for p in poses]
    t = np.array([e[0] for e in errs])
    r = np.degrees([e[1] for e in errs])
    assert np.isfinite(t).all()
    if mode == "exact":
        assert t.max() < 1e-4 and r.max() < 0.01
    else:  # servos sag under gravity: about a centimetre and 1-2 degrees here (measured 10-18 mm, 1.4-2.0 deg)
        assert 5e-3 < t.min() and t.max() < 25e-3 and 0.7 < r.min() and r.max() < 3.0, (t, r)


def test_unreachable_and_invalid_poses_fail_cleanly(world):
    q0 = world.joints()
    c = world.object_pose()[:3, 3]
    far = world.move_camera(look_at(c + [2.0, 0, 0.5], c))
    assert not far.success and far.failure == Failure.UNREACHABLE
    under = world.move_camera(look_at(c + [0.1, 0, -0.2], c))
    assert not under.success and under.failure == Failure.UNREACHABLE
    inside = world.move_camera(look_at(c + [0.0, 0.0, 0.05], c + [0.1, 0, 0.05]))
    assert not inside.success and inside.failure in (Failure.COLLISION, Failure.IK_FAILED)
    bad = np.eye(4) * np.nan
    assert world.move_camera(bad).failure == Failure.INVALID
    assert np.array_equal(world.joints(), q0)  # nothing moved


def test_reachability_query_agrees_with_motion(world):
    c, poses = _views(world)
    poses = np.stack(poses + [look_at(c + [2.0, 0, 0.5], c)])
    ok = world.reachable(poses)
    assert ok[:3].all() and not ok[3]


@pytest.mark.slow
def test_tall_object_topples_when_knocked():
    w = SimWorld(WorldConfig(camera=CameraConfig(64, 64)))
    w.reset("tall_box")
    for direction in [(0, -1, 0), (-1, 0, 0)]:
        w.reset("tall_box")
        res = w.execute_trajectory(knock_over_waypoints(w.object_pose(), w.obj.extents, direction))
        assert res.success, res.detail
        assert res.tilt_deg > 60, (direction, res.tilt_deg)


def test_squat_object_slides_when_pushed_and_rests_otherwise():
    w = SimWorld(WorldConfig(camera=CameraConfig(64, 64)))
    w.reset("block")
    p0 = w.object_pose()
    w.step_physics(2.0)
    assert np.abs(w.object_pose() - p0).max() < 1e-3  # rests still
    res = w.execute_trajectory(push_waypoints(w.object_pose(), w.obj.extents, (0, 1, 0), height=0.025))
    assert res.success, res.detail
    assert res.displacement > 0.02 and res.tilt_deg < 20, (res.displacement, res.tilt_deg)


def _long_random_hull(seed: int):
    """A long convex pebble (the hull of 40 points, 12 by 2.4 cm at 1 sigma), lying flat."""
    import trimesh

    from air_embodied.world.objects import _finish

    p = np.random.default_rng(seed).normal(size=(40, 3)) * [0.06, 0.012, 0.012]
    return _finish("pebble", trimesh.convex.convex_hull(p), seed, 0.15)


def _rest_drift(obj, scene: SceneConfig, seconds: float = 20.0) -> tuple[float, float]:
    """How far (mm) and how much (deg) ``obj`` moves in ``seconds`` at rest after a reset."""
    from scipy.spatial.transform import Rotation

    w = SimWorld(WorldConfig(camera=CameraConfig(64, 64), scene=scene))
    w.reset(obj)
    p0 = w.object_pose()
    w.step_physics(seconds)
    p1 = w.object_pose()
    w.close()
    turn = Rotation.from_matrix(p1[:3, :3] @ p0[:3, :3].T).magnitude()
    return float(np.linalg.norm(p1[:3, 3] - p0[:3, 3]) * 1000), float(np.degrees(turn))


def test_an_object_at_rest_does_not_creep():
    # This pebble rests on a narrow patch of its hull. Under MuJoCo's default contact time
    # constant (0.02 s) it creeps with nothing touching it, as the scanned screwdriver did
    # (BENCHMARKS.md); the world's stiffer table contact holds it.
    obj = _long_random_hull(11)
    moved, turned = _rest_drift(obj, SceneConfig(table_timeconst=0.02))
    assert moved > 0.2 or turned > 0.5, ("the fixture no longer creeps under the soft contact", moved, turned)
    moved, turned = _rest_drift(obj, SceneConfig())
    assert moved < 0.02 and turned < 0.02, (moved, turned)


def test_a_table_contact_stiffer_than_the_timestep_allows_is_refused():
    with pytest.raises(ValueError, match="table_timeconst"):
        SceneConfig(table_timeconst=0.003)


@pytest.mark.slow
def test_simulation_is_deterministic():
    outs = []
    for _ in range(2):
        w = SimWorld(WorldConfig(camera=CameraConfig(64, 64)))
        w.reset("tall_box", seed=3)
        _, poses = _views(w, 1)
        o = w.move_camera(poses[0])
        outs.append((o.rgb, o.depth, o.c2w))
    for a, b in zip(*outs):
        assert np.array_equal(a, b)


@pytest.mark.slow
def test_procedural_objects_have_distinct_bottoms_and_a_cup():
    from air_embodied.world.objects import PLAIN_TEXTURES

    for name in PROCEDURAL_OBJECTS:
        o = procedural_object(name)
        assert o.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        if name in PLAIN_TEXTURES:  # flat colours by design (registration's hard cases)
            continue
        assert o.texture.std() > 20  # textured, not flat
        # distinct: the texture under the bottom faces differs from the one under the top faces
        # (colour histograms 8 bins per channel, total-variation distance; measured 0.66-0.93)
        b, t = _face_texels(o, up=False), _face_texels(o, up=True)
        hist = lambda px: np.stack([np.histogram(px[:, c], 8, (0, 1))[0] / len(px) for c in range(3)])
        assert 0.5 * np.abs(hist(b) - hist(t)).sum(1).mean() > 0.4, name
    cup = procedural_object("cup")
    # concave: the cup's volume is far below its convex hull's
    assert cup.trimesh().convex_hull.volume > 2 * abs(_volume(cup))
    tall = procedural_object("tall_box")
    assert tall.extents[2] > 2 * tall.extents[:2].max()


def _face_texels(o, up: bool) -> np.ndarray:
    """[N,3] texture pixels (0..1) inside the UV box of the faces pointing straight up (down)."""
    tri = o.vertices[o.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    uv = o.uv[o.faces[n[:, 2] > 0.9 if up else n[:, 2] < -0.9]].reshape(-1, 2)
    H, W = o.texture.shape[:2]
    (u0, v0), (u1, v1) = uv.min(0), uv.max(0)
    return o.texture[int((1 - v1) * H) : int((1 - v0) * H), int(u0 * W) : int(u1 * W)].reshape(-1, 3) / 255.0


def _volume(m):
    import trimesh

    t = trimesh.Trimesh(m.vertices, m.faces)
    t.merge_vertices()
    return t.volume


@pytest.mark.parametrize("layout", ["Scan/Scan.obj", "meshes/model.obj", "google_16k/textured.obj", "textured.obj"])
def test_loader_finds_dataset_layouts(tmp_path, layout):
    src = procedural_object("can")
    target = tmp_path / "obj" / layout
    path = save_obj(src, target.parent, stem=target.stem)
    assert path == target
    m = load_mesh(tmp_path / "obj")
    assert m.faces.shape == src.faces.shape
    assert np.allclose(m.extents, src.extents, atol=1e-6)
    assert m.texture.shape == src.texture.shape


def test_bad_meshes_give_clear_errors(tmp_path):
    bad = tmp_path / "broken.obj"
    bad.write_text("v 0 0 0\nv nonsense\nf 1 2 3\n")
    with pytest.raises(ObjectError, match="broken.obj"):
        load_mesh(bad)
    src = procedural_object("can")
    p = save_obj(src, tmp_path / "notex")
    (tmp_path / "notex" / "mesh.png").unlink()
    with pytest.raises(ObjectError, match="texture"):
        load_mesh(p)
    p = save_obj(src, tmp_path / "mm")
    with pytest.raises(ObjectError, match="scale=0.001"):
        load_mesh(p, scale=1000.0)
    with pytest.raises(ObjectError, match="neither a built-in object"):
        get_object("no_such_object")


def test_loader_reads_glb(tmp_path):
    import trimesh
    from PIL import Image

    src = procedural_object("can")
    vis = trimesh.visual.TextureVisuals(uv=src.uv, image=Image.fromarray(src.texture))
    trimesh.Trimesh(src.vertices, src.faces, visual=vis, process=False).export(tmp_path / "can.glb")
    m = load_mesh(tmp_path / "can.glb")
    assert m.faces.shape == src.faces.shape
    assert np.abs(m.uv - src.uv).max() < 1e-6
    assert np.array_equal(m.texture, src.texture)


def test_reachability_uses_a_subset_of_the_configurations_motion_tries(world):
    """What ``reachable`` finds (2 restarts) is among what ``move_camera`` tries (8): the
    restarts are seeded by the pose, the first 2 shared."""
    c, poses = _views(world)
    inv = np.linalg.inv(world.T_site_cam)
    q = world.joints()
    for c2w in poses:
        few, _, _ = world._solutions(c2w @ inv, q, restarts=2, seed_current=False)  # as reachable() asks
        many, _, _ = world._solutions(c2w @ inv, q + 0.3, restarts=8)  # as move_camera asks, from elsewhere
        assert few and all(any(np.abs(a - b).max() < 1e-3 for b in many) for a in few)
        again, _, _ = world._solutions(c2w @ inv, q, restarts=2, seed_current=False)
        assert len(again) == len(few) and all(np.array_equal(a, b) for a, b in zip(again, few))  # repeatable


@pytest.mark.slow
def test_reachable_candidates_execute(world):
    """Of candidate views the query accepts, nearly all execute from wherever the arm is."""
    from air_embodied.geometry import sphere_poses

    c = world.object_pose()[:3, 3] + [0, 0, 0.08]
    cands = np.concatenate([sphere_poses(c, r, 20, seed=i) for i, r in enumerate((0.25, 0.35))])
    ok = world.reachable(cands)
    assert ok.sum() >= 20
    results = [world.move_camera(p).success for p in cands[ok]]
    assert np.mean(results) >= 0.9, f"{sum(results)} of {len(results)} executed"


def test_an_unreachable_trajectory_fails_cleanly_and_moves_nothing(world):
    q0, obj0 = world.joints(), world.object_pose()
    far = np.stack([np.eye(4)] * 3)
    far[:, :3, 3] = [[2.0, 0.0, 0.3], [2.1, 0.0, 0.3], [2.2, 0.0, 0.3]]  # 2 m out: beyond the arm's reach
    r = world.execute_trajectory(far)
    assert not r.success and r.waypoints_done == 0 and r.failure in (Failure.UNREACHABLE, Failure.IK_FAILED)
    assert r.detail and r.cost.joint_rad == 0.0
    np.testing.assert_allclose(world.joints(), q0, atol=1e-9)
    np.testing.assert_allclose(world.object_pose(), obj0, atol=1e-9)
    # a reachable stand-off followed by an unreachable waypoint: the arm goes as far as it can
    # and says where it stopped
    pose = world.object_pose()
    wps = knock_over_waypoints(pose, np.array([0.04, 0.04, 0.16]), [-1.0, 0.0, 0.0])
    wps[-1, :3, 3] = [2.0, 0.0, 0.3]
    r2 = world.execute_trajectory(wps)
    assert not r2.success and 0 < r2.waypoints_done < len(wps) and r2.failure is not None


@pytest.mark.slow
def test_motion_time_is_what_the_move_takes(world):
    """The motion planner's estimate (``motion_time``) against the moves themselves, direct
    ones and one across the back that needs a detour: from where the arm is (exactly), and
    one move ahead, from a view not yet reached (within the servos' sag)."""
    c = world.object_pose()[:3, 3] + [0, 0, 0.05]
    at = lambda deg: look_at(c + 0.3 * np.array([0.8 * np.cos(np.radians(deg)), 0.8 * np.sin(np.radians(deg)), 0.6]), c)  # noqa: E731
    ring = np.stack([at(d) for d in (-120, -60, 0, 120, -120, 0)])
    assert world.move_camera(ring[0]).success
    detours, ahead = 0, None
    for i in range(1, len(ring)):
        predicted = world.motion_time(ring[i : i + 1])[0]
        next_ahead = world.motion_time(ring[i + 1 : i + 2], start=ring[i])[0] if i + 1 < len(ring) else None
        path, fail, _ = world._plan_path(ring[i])
        assert fail is None
        detours += len(path) > 1
        obs = world.move_camera(ring[i])
        assert obs.success, obs.detail
        assert predicted == pytest.approx(obs.cost.time_s, abs=1e-9)
        if ahead is not None:
            assert ahead == pytest.approx(obs.cost.time_s, abs=0.05)
        ahead = next_ahead
    assert detours > 0, "no move needed a detour: the test checks only direct paths"
    below = ring[0].copy()
    below[2, 3] = -0.1
    assert np.isinf(world.motion_time(below[None])[0])


def test_plan_camera_answers_what_move_camera_does(world):
    """The motion planner's query moves nothing and says what execution then does, from
    more than one arm configuration."""
    from air_embodied.geometry import sphere_poses

    state = world.get_state()
    c = world.object_pose()[:3, 3] + [0, 0, 0.08]
    cands = np.concatenate([sphere_poses(c, r, 10, seed=5 + i) for i, r in enumerate((0.22, 0.35))])
    outcomes = []
    try:
        starts = 0
        for start in cands[world.reachable(cands)]:
            if starts == 2:
                break
            world.set_state(state)
            if not world.move_camera(start).success:  # reachable, but no path from where the arm is
                continue
            starts += 1
            here = world.get_state()
            for p in cands:
                q = world.joints()
                fail, detail = world.plan_camera(p)
                np.testing.assert_array_equal(world.joints(), q)  # the query moves nothing
                world._last_plan = None  # solve again: the answer must not depend on the kept one
                o = world.move_camera(p)
                assert (fail is None) == o.success and fail == o.failure, (fail, detail, o.failure, o.detail)
                outcomes.append(o.success)
                world.set_state(here)
    finally:
        world.set_state(state)
    assert starts == 2 and any(outcomes) and not all(outcomes)


@pytest.mark.slow
def test_an_object_displaced_during_a_motion_is_reported():
    """``object_moved`` is the object's true displacement over the motion (here it is set
    sliding as the arm starts, and topples); an undisturbed motion reports 0."""
    w = SimWorld(WorldConfig(camera=CameraConfig(64, 64)))
    try:
        w.reset("tall_box")
        c, poses = _views(w)
        quiet = w.move_camera(poses[1])
        assert quiet.success and quiet.object_moved == 0.0
        before = w.object_pose()
        dof = w.m.joint("object_joint").dofadr[0]
        w.d.qvel[dof : dof + 3] = [0.6, 0.0, 0.0]
        o = w.move_camera(poses[0])
        moved = float(np.linalg.norm(w.object_pose()[:3, 3] - before[:3, 3]))
        assert o.success and moved > 0.01
        assert o.object_moved == pytest.approx(moved, abs=1e-9) and f"{moved * 1000:.0f} mm" in o.detail
    finally:
        w.close()


def test_the_smooth_profile_stays_on_the_segment_within_its_limits():
    from air_embodied.world.trajectory import JointLimits, linear_profile, smooth_profile

    q0, q1 = np.array([0.0, -1.2, 1.0, 0.3, 0.0, 0.2]), np.array([0.8, -0.7, 0.4, 0.3, -0.5, 0.2])
    lim, dt = JointLimits(1.5, 4.0, 40.0), 0.002
    s = smooth_profile(q0, q1, lim, dt)
    np.testing.assert_array_equal(s[-1], q1)
    # on the straight line: every sample is q0 + lambda (q1 - q0), lambda rising 0 -> 1
    lam = (s - q0) @ (q1 - q0) / ((q1 - q0) @ (q1 - q0))
    np.testing.assert_allclose(s, q0 + lam[:, None] * (q1 - q0), atol=1e-9)
    assert np.all(np.diff(lam) >= -1e-12) and lam[0] > 0
    full = np.vstack([q0, q0, s, q1])  # at rest before and after
    v = np.diff(full, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    assert np.abs(v).max() <= lim.velocity * (1 + 1e-6)
    assert np.abs(a).max() <= lim.acceleration * 1.05  # finite differences of the sampled profile
    # the time-optimal bound: no faster than constant-speed, no slower than a few ramps
    t_lin = len(linear_profile(q0, q1, lim.velocity, dt)) * dt
    t = len(s) * dt
    assert t_lin < t < t_lin + 2 * lim.velocity / lim.acceleration + 2 * lim.acceleration / lim.jerk + 2 * dt
    # the constant-speed ramp, by contrast, starts at full speed
    lin = np.vstack([q0, linear_profile(q0, q1, lim.velocity, dt)])
    assert np.abs(np.diff(lin, axis=0) / dt).max() == pytest.approx(lim.velocity, rel=1e-2)  # from the first step


def test_an_arm_resting_on_the_table_can_still_leave(world):
    """A sagging arm that comes to rest in contact with the table: paths are checked from
    the configuration its servos hold (free when planned), not from the contact, so the
    next motion is found; before, every path started in collision and the arm was stuck."""
    state = world.get_state()
    try:
        c, poses = _views(world, 2)
        assert world.move_camera(poses[0]).success
        held = world.d.ctrl[world.arm_act].copy()
        q = world.joints()
        # the first turn of the shoulder or elbow that touches the table (which one depends
        # on the configuration the arm came to), then further in by more than a path step
        touch, step = next(
            (d, s * np.eye(6)[j])
            for j in (1, 2)
            for s in (1.0, -1.0)
            for d in np.linspace(0.05, 1.0, 96)
            if "table" in (world._collides(q + d * s * np.eye(6)[j]) or "")
        )
        sag = q + (touch + 0.15) * step
        world.d.qpos[world.arm_q] = sag  # as if it had sagged onto the table; the servos still hold `held`
        world.d.qvel[:] = 0
        mujoco.mj_forward(world.m, world.d)
        assert "table" in world._collides(world.joints())
        assert world._collides(held) is None
        fail, detail = world.plan_camera(poses[1])
        assert fail is None, detail
        assert world.move_camera(poses[1]).success
    finally:
        world.set_state(state)


@pytest.mark.slow
def test_an_arm_inside_the_object_clearance_can_leave_without_coming_closer():
    """An arm at rest within the object's clearance (measured and held alike: the object
    settled toward it): a path away is found, and no point on it comes closer to the object
    than the start, less the 1 mm allowed for the discretisation. Before, every path
    started inside the clearance, so every one "collided" and the arm was stuck."""
    # its own: the search starts from where one view puts the arm
    world = SimWorld(WorldConfig(camera=CameraConfig(64, 64)))
    world.reset("tall_box")
    try:
        c, poses = _views(world, 2)
        assert world.move_camera(poses[0]).success
        q = world.joints()
        c_full = world.cfg.object_clearance
        near, d0 = None, c_full
        for j in range(6):  # the closest approach to the object along one joint, short of touching it
            for sign in (1, -1):
                for d in np.linspace(0.005, 1.2, 240):
                    qj = q + sign * d * np.eye(6)[j]
                    hit = world._collides(qj)
                    if hit and "within" not in hit:
                        break  # touches something
                    dist = world._object_distance(qj, c_full)
                    if hit and 0.002 < dist < d0:
                        near, d0 = qj, dist
        assert near is not None, "no configuration within the clearance next to this view"
        assert d0 < c_full / 2
        cfg = world.cfg
        try:  # a fine path resolution puts the first checked step inside the clearance
            world.cfg = dataclasses.replace(cfg, path_step=0.002)
            assert world._path_collision(near, q) is None  # back out the way it came
            closer = next(
                q + s * (near - q)
                for s in np.linspace(1.0, 1.2, 41)[1:]
                if world._object_distance(q + s * (near - q), c_full) < d0 - 0.0015
            )
            assert "within" in (world._path_collision(near, closer) or "")  # but not closer
        finally:
            world.cfg = cfg
        world.d.qpos[world.arm_q] = near
        world.d.ctrl[world.arm_act] = near  # the servos hold it too
        world.d.qvel[:] = 0
        mujoco.mj_forward(world.m, world.d)
        fail, detail = world.plan_camera(poses[1])
        assert fail is None, detail
        path, _, _ = world._camera_path(poses[1])
        start = world.joints()
        for w in path:
            for t in np.linspace(0, 1, 41):
                assert world._object_distance(start + t * (w - start), c_full) >= d0 - 0.0011
            start = w
        assert world._object_distance(path[-1], c_full) >= c_full - 1e-9  # the goal keeps the full clearance
        assert world.move_camera(poses[1]).success
    finally:
        world.close()
