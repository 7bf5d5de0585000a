"""Perception from observations: object estimates against ground truth, 2D masks against
the renderer's, registration against known motions, manipulation outcomes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from air_embodied.episode import Episode, EpisodeConfig
from air_embodied.episode import reperception as rp
from air_embodied.geometry import axis_angle, inverse, make_pose, pose_error, rotation_angle, transform_points
from air_embodied.perception import ICPConfig, estimate_from_points, mask_in_view, register, topple_hypotheses
from air_embodied.perception.registration import colour_match

REAL = Path(__file__).resolve().parents[2] / "shared" / "objects" / "glue_2"


@pytest.mark.slow
@pytest.mark.parametrize("obj", ["tall_box", "glue_2"])
def test_estimate_after_the_initial_views_is_within_5mm(tmp_path, obj):
    if obj == "glue_2":
        if not REAL.is_dir():
            pytest.skip(f"the scanned development objects are not at {REAL.parent}")
        obj = str(REAL)
    ep = Episode(
        EpisodeConfig(object=obj, planner="uniform", views=6, profile="smoke"),
        tmp_path,
        progress=False,
        log=lambda *a: None,
    )
    ep.initial_views()
    lo, hi = ep.world.object_mesh_world().bounds  # ground truth (test only)
    est = ep.estimate
    assert est.n_frames == 4
    assert np.abs(est.center - (lo + hi) / 2).max() < 0.005, (est.center, (lo + hi) / 2)
    assert np.abs(est.extent - (hi - lo)).max() < 0.005, (est.extent, hi - lo)
    # the 2D mask in views the robot never took matches the renderer's (measured 0.83-0.91)
    c = (lo + hi) / 2
    from air_embodied.geometry import look_at

    for eye in (c + [0.05, 0.3, 0.15], c + [-0.25, -0.1, 0.2]):
        c2w = look_at(eye, c)
        _, _, true_mask = ep.world.render_from(c2w)
        m = est.mask(ep.K, c2w, *true_mask.shape[::-1])
        iou = (m & true_mask).sum() / (m | true_mask).sum()
        assert iou > 0.8, iou  # 64 px images: a one-pixel rim is 10-20% of a small silhouette
    ep.world.close()


def _box_cloud(n=4000, seed=0, size=(0.05, 0.04, 0.16)):
    """Points on a box's surface (bottom at z=0), each face its own colour."""
    rng = np.random.default_rng(seed)
    s = np.asarray(size)
    face = rng.integers(0, 6, n)
    p = rng.uniform(-0.5, 0.5, (n, 3)) * s
    ax, sign = face // 2, np.where(face % 2, -1.0, 1.0)
    p[np.arange(n), ax] = sign * s[ax] / 2
    col = np.eye(3)[face % 3] * np.where(face < 3, 0.9, 0.4)[:, None] + 0.05
    p[:, 2] += s[2] / 2
    return p, col, face


@pytest.mark.slow
def test_registration_recovers_a_topple_from_partial_views():
    p, col, face = _box_cloud()
    model = face != 5  # the model never saw the bottom (-z)
    T = make_pose(axis_angle((0, 0, 1), 0.7) @ axis_angle((1, 0, 0), -math.pi / 2), (0.05, -0.12, 0.02))
    moved = transform_points(T, p)
    new = face != 2  # the new views do not see one side; they do see the old bottom
    r = register(moved[new], col[new], p[model], col[model])
    e_t, e_r = pose_error(inverse(r.T), T, at=p.mean(0))
    assert e_t < 1e-3 and math.degrees(e_r) < 0.5, (e_t, math.degrees(e_r))
    assert r.n_hypotheses == len(topple_hypotheses())


def test_the_hypotheses_start_every_lying_roll_within_15_degrees():
    """ICP corrects the roll of a (nearly) revolution-symmetric body lying down only from a
    close start, since its geometry barely changes as it rolls: on the benchmark's fallen
    glue stick, 90-degree roll steps registered it 29 mm / 24 degrees off."""
    H = topple_hypotheses()
    angle = lambda A, B: math.degrees(math.acos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))
    rng = np.random.default_rng(0)
    for _ in range(200):
        az = 2 * math.pi * rng.integers(8) / 8  # the fall's azimuth ICP corrects (the axis is geometry)
        motion = (
            axis_angle((0, 0, 1), az)
            @ axis_angle((0, 1, 0), math.pi / 2)
            @ axis_angle((0, 0, 1), rng.uniform(0, 2 * math.pi))
        )
        assert min(angle(R, motion.T) for R in H) <= 15.0 + 1e-6  # registration rotations are the motions' inverses


@pytest.mark.slow
def test_colour_tells_apart_poses_that_geometry_cannot():
    """A box turned by a half turn about its axis fits the model equally well either way;
    only the face colours say which it is."""
    p, col, _ = _box_cloud(seed=1)
    q, qcol, _ = _box_cloud(seed=2)  # the new views sample the surface anew
    T = make_pose(axis_angle((0, 0, 1), math.pi), (0.02, 0.01, 0.0))
    moved = transform_points(T, q)
    r = register(moved, qcol, p, col)
    assert math.degrees(pose_error(inverse(r.T), T, at=p.mean(0))[1]) < 0.5
    assert r.fitness > r.runner_up_fitness + 0.3
    grey_p, grey_q = np.full_like(col, 0.5), np.full_like(qcol, 0.5)  # without colour: a tie
    r2 = register(moved, grey_q, p, grey_p, cfg=ICPConfig())
    assert r2.runner_up_fitness > r2.fitness - 0.03


@pytest.mark.slow
def test_a_half_turn_under_world_fixed_light_is_told_apart_by_chromaticity():
    """A real case (the smoke episode's knock-over of ``tall_box``, seed 4): lights are
    fixed in the world, so the faces that turned are shaded anew, and on RGB alone the
    half-turn about the box's axis matched more points than the true pose; chromaticity,
    unchanged by shading under white light, tells them apart."""
    z = np.load(Path(__file__).parent / "data" / "registration_half_turn.npz")
    src, tgt = z["src"].astype(np.float64), z["tgt"].astype(np.float64)
    src_col, tgt_col = z["src_col"] / 255.0, z["tgt_col"] / 255.0
    err = lambda r: math.degrees(pose_error(inverse(r.T), z["T_true"], at=tgt.mean(0))[1])
    rgb_only = register(src, src_col, tgt, tgt_col, cfg=ICPConfig(chroma_tol=0.0), seed=4, expected_up=z["expected_up"])
    assert err(rgb_only) > 170  # the failure this guards against
    r = register(src, src_col, tgt, tgt_col, seed=4, expected_up=z["expected_up"])
    assert err(r) < 1.0 and r.fitness > r.runner_up_fitness + 0.2, (err(r), r.fitness, r.runner_up_fitness)


def test_colour_match_accepts_shading_and_rejects_another_colour():
    c, a = ICPConfig(), np.array([[0.6, 0.3, 0.2]])
    assert colour_match(a, a * 1.8, c)[0] and not np.abs(a - a * 1.8).mean() < c.colour_tol  # shaded: by chromaticity
    assert not colour_match(a, a * 2.5, c)[0]  # beyond the shading ratio
    assert not colour_match(a, np.array([[0.2, 0.3, 0.6]]), c)[0]  # another hue, same brightness
    assert not colour_match(np.array([[0.9, 0.9, 0.9]]), np.array([[0.1, 0.1, 0.1]]), c)[0]  # white vs black: both grey


def test_registration_refuses_too_few_points():
    with pytest.raises(ValueError, match="at least 20 points"):
        register(np.zeros((5, 3)), np.zeros((5, 3)), np.zeros((100, 3)), np.zeros((100, 3)))


def test_estimate_boxes_of_a_rotated_box():
    p, col, _ = _box_cloud(size=(0.1, 0.04, 0.05))
    R = axis_angle((0, 0, 1), 0.5)
    est = estimate_from_points(transform_points(make_pose(R, (0.4, 0.1, 0.0)), p), col, support_z=0.0)
    assert np.allclose(est.obb_extents, (0.1, 0.04, 0.05), atol=2e-3)
    long_axis = est.obb_pose[:3, 0]
    assert abs(abs(long_axis @ R[:, 0]) - 1) < 1e-3
    assert est.footprint[0] >= est.footprint[1]
    m = mask_in_view(
        est.points,
        np.array([[60.0, 0, 32], [0, 60, 32], [0, 0, 1]]),
        make_pose(axis_angle((1, 0, 0), math.pi), (0.4, 0.1, 0.5)),
        64,
        64,
    )
    assert 0 < m.sum() < 64 * 64


def test_manipulation_outcomes_are_named_from_the_estimated_motion():
    c = np.array([0.0, 0.0, 0.08])
    I = np.eye(4)
    assert rp.outcome(I, make_pose(axis_angle((1, 0, 0), math.pi / 2), (0, 0.1, -0.06)), c)[0] == "toppled"
    assert rp.outcome(I, make_pose(axis_angle((0, 0, 1), 0.05), (0.03, 0, 0)), c)[0] == "slid"
    assert rp.outcome(I, make_pose(axis_angle((0, 0, 1), 0.5), (0, 0, 0)), c)[0] == "slid"  # spun in place
    label, tilt, disp = rp.outcome(I, make_pose(None, (0.002, 0, 0)), c)
    assert label == "not_moved" and tilt == 0 and abs(disp - 0.002) < 1e-12


def test_reperception_ring_views_lie_on_the_footprint_diagonals():
    c = np.array([0.4, 0.1, 0.02])
    poses = rp.ring_poses(c, 0.25, long_axis_deg=90.0)
    az = sorted(round(math.degrees(math.atan2(p[1, 3] - c[1], p[0, 3] - c[0])) % 360) for p in poses)
    assert az == [45, 135, 225, 315]
    first = poses[0][:3, 3] - c
    assert first[0] < 0  # the robot's side (base at the origin) first
    for p in poses:  # each looks at the centre
        assert np.allclose(np.cross(p[:3, 2], c - p[:3, 3]), 0, atol=1e-9)
    # after a knock-over along +y the old top lies at +y: the two diagonals there first
    towards = rp.ring_poses(c, 0.25, long_axis_deg=90.0, towards=np.array([0.0, 1.0, 0.0]))
    assert all(p[1, 3] > c[1] for p in towards[:2]) and all(p[1, 3] < c[1] for p in towards[2:])
    assert towards[0][0, 3] < c[0]  # and the robot's side first among them


@pytest.mark.slow
def test_the_push_direction_settles_a_half_turn_that_nothing_else_can():
    """An untextured box knocked over along +x: lying with its top at +x or at -x fits the
    new views equally; the robot knows it pushed along +x, so the top must be there."""
    p, _, _ = _box_cloud(seed=3)
    q, _, _ = _box_cloud(seed=4)
    grey_p, grey_q = np.full_like(p, 0.5), np.full_like(q, 0.5)
    T = make_pose(axis_angle((0, 1, 0), math.pi / 2), (0.1, 0.0, -0.055))  # top falls towards +x
    moved = transform_points(T, q)
    r = register(moved, grey_q, p, grey_p, expected_up=(1.0, 0.0, 0.0))
    up = inverse(r.T)[:3, 2]
    assert up[0] > 0.99, up
    assert pose_error(inverse(r.T), T, at=p.mean(0))[0] < 1e-3
    r_flip = register(moved, grey_q, p, grey_p, expected_up=(-1.0, 0.0, 0.0))
    assert inverse(r_flip.T)[:3, 2][0] < -0.99  # the prior decides


def _cup_cloud(n=12000, seed=0, r=0.04, h=0.09, wall=0.006):
    """Points on a thin-walled cup (bottom at z=0) with their outward normals, by part:
    0 outer wall, 1 outer bottom, 2 rim, 3 inner wall, 4 inner floor."""
    rng = np.random.default_rng(seed)
    part = rng.choice(5, n, p=[0.4, 0.12, 0.04, 0.3, 0.14])
    a = rng.uniform(0, 2 * np.pi, n)
    c, s = np.cos(a), np.sin(a)
    z = rng.uniform(wall, h, n)
    rad = np.where(part == 0, r, r - wall)
    rad = np.where(part == 1, (r - 0.002) * np.sqrt(rng.uniform(0, 1, n)), rad)
    rad = np.where(part == 4, (r - wall - 0.002) * np.sqrt(rng.uniform(0, 1, n)), rad)
    rad = np.where(part == 2, rng.uniform(r - wall, r, n), rad)
    z = np.select([part == 0, part == 1, part == 2, part == 4], [rng.uniform(0, h, n), 0.0, h, wall], z)
    p = np.column_stack([rad * c, rad * s, z])
    radial = np.column_stack([c, s, np.zeros(n)])
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    normal = np.select([part[:, None] == k for k in range(5)], [radial, -up, up, -radial, up])
    return p, normal, part


def test_oriented_normals_keep_an_unseen_cup_bottom_off_the_inside_of_its_floor():
    from air_embodied.perception import oriented_normals

    p, normal, part = _cup_cloud()
    eyes = p + 0.3 * normal  # each point seen from outside the solid
    n = oriented_normals(p, eyes)
    assert np.mean(np.einsum("ij,ij->i", n, normal) > 0) > 0.95  # they point out of the solid
    model = part != 1  # the bottom stood on the table: never seen
    grey = np.full((len(p), 3), 0.5)
    # the cup laid on its side and moved; the new views see its outside, the bottom included
    T_move = make_pose(axis_angle((1, 0, 0), math.pi / 2), [0.4, 0.05, 0.04])
    seen = (part <= 2) & (np.einsum("ij,j->i", normal @ T_move[:3, :3].T, [0.0, 0.0, 1.0]) > -0.2)
    q = transform_points(T_move, p[seen])
    start = T_move[:3, :3].T[None]  # the rotation known: only ICP's refinement is tested
    kw = dict(hypotheses=start, cfg=ICPConfig(symmetry_partners=False))
    plain = register(q, grey[seen], p[model], grey[model], **kw)
    oriented = register(
        q,
        grey[seen],
        p[model],
        grey[model],
        **kw,
        src_normals=oriented_normals(q, transform_points(T_move, eyes[seen])),
        tgt_normals=n[model],
    )

    # the cup's roll about its own axis is free (a body of revolution): compare where each
    # fit puts the cup's centre (m) and its axis (deg)
    def errors(fit):
        A, c = inverse(fit.T), np.array([[0.0, 0.0, 0.045]])
        axis = math.degrees(math.acos(np.clip(A[:3, 2] @ T_move[:3, 2], -1.0, 1.0)))
        return float(np.linalg.norm(transform_points(A, c) - transform_points(T_move, c))), axis

    # without orientation the bottom is pulled onto the inside of the floor, a wall's
    # thickness (6 mm) away (measured 8.9 mm); with it the fit stays on the cup (0.2 mm)
    assert errors(plain)[0] > 0.004, errors(plain)
    e_mm, e_deg = errors(oriented)
    assert e_mm < 0.001 and e_deg < 1.0, (e_mm, e_deg)


def _marked_can(n=6000, seed=1, r=0.035, h=0.1):
    """Points on a closed cylinder (axis z, bottom at z=0) and their colours: grey, with a
    red stripe over a quarter of its side (what makes its roll observable)."""
    rng = np.random.default_rng(seed)
    side = rng.uniform(0, 1, n) < 0.7
    a = rng.uniform(0, 2 * np.pi, n)
    rad = np.where(side, r, r * np.sqrt(rng.uniform(0, 1, n)))
    z = np.where(side, rng.uniform(0, h, n), np.where(rng.uniform(0, 1, n) < 0.5, 0.0, h))
    p = np.column_stack([rad * np.cos(a), rad * np.sin(a), z])
    col = np.where((side & (np.cos(a) > math.cos(math.pi / 4)))[:, None], [0.8, 0.1, 0.1], [0.5, 0.5, 0.5])
    return p, col


def test_a_can_that_rolled_after_it_was_put_down_is_registered_with_its_roll_free():
    """A reorientation plans the whole rotation, but a round body let go of on its side
    rolls: the truth is then 70 deg from the planned rotation with its axis where planned.
    Judged against the planned rotation, only wrong fits count as plausible; judged by its
    axis alone (``roll_free``), the stripe finds the roll."""
    p, col = _marked_can()
    model = p[:, 2] > 0.0  # it stood on its bottom: never seen
    lay = make_pose(axis_angle((1, 0, 0), math.pi / 2), [0.45, 0.0, 0.035])  # the planned turn, onto its side
    rolled = lay @ make_pose(axis_angle((0, 0, 1), math.radians(70)), [0.0, 0.0, 0.0])  # about its own axis
    q = transform_points(rolled, p)
    seen = q[:, 2] > 0.035 - 0.01  # the camera above sees the upper part
    kw = dict(expected_up=lay[:3, 2], expected_rotation=lay[:3, :3].T, seed=0)
    fixed = register(q[seen], col[seen], p[model], col[model], **kw)
    free = register(q[seen], col[seen], p[model], col[model], **kw, roll_free=True)

    def roll_error_deg(fit):  # fit.T maps the rolled can back onto the model
        return math.degrees(rotation_angle(fit.T[:3, :3].T, rolled[:3, :3]))

    # measured: 31.9 deg (the nearest fit the planned rotation allows) against 1.8 deg
    assert roll_error_deg(fixed) > 20.0, roll_error_deg(fixed)
    assert roll_error_deg(free) < 3.0, roll_error_deg(free)


def test_a_second_look_offers_the_roll_of_a_mug_that_no_fit_started_from():
    """A one-colour mug after a reorientation: its round body fits at any roll, and only
    the handle tells. A registration whose fits all put the handle a third of a turn off
    (as on a scanned mug in Table I, every fit 57-81 deg off) cannot be right whichever
    it chooses; the second look turns its chosen fit about the axis of its tie and refits,
    and the right roll is then among the alternatives."""
    from helpers import mug_points

    from air_embodied.episode.manipulation import SECOND_LOOK_TURNS_DEG
    from air_embodied.perception import RegistrationResult

    model, col = mug_points(8000, seed=1)
    new, new_col = mug_points(8000, seed=2)
    lay = make_pose(axis_angle((1, 0, 0), math.pi / 2), [0.45, 0.0, 0.04])
    truth = lay @ make_pose(axis_angle((0, 0, 1), math.radians(70)), [0.0, 0.0, 0.0])  # model -> world
    q = transform_points(truth, new)
    seen = q[:, 1] < 0.02  # the side a camera at -y sees
    off = make_pose(axis_angle((0, 0, 1), math.radians(-120)), [0.0, 0.0, 0.0]) @ inverse(truth)  # world -> model
    wrong = register(
        q[seen], new_col[seen], model, col, hypotheses=off[None, :3, :3], seed=0, cfg=ICPConfig(symmetry_partners=False)
    )

    def roll_error_deg(T):
        return math.degrees(rotation_angle(T[:3, :3], inverse(truth)[:3, :3]))

    assert min(roll_error_deg(a.T) for a in wrong.alternatives) > 30, [roll_error_deg(a.T) for a in wrong.alternatives]
    second = register(
        q[seen],
        new_col[seen],
        model,
        col,
        seed=0,
        start=wrong,
        cfg=ICPConfig(partner_turns_deg=SECOND_LOOK_TURNS_DEG, partner_axes=((0.0, 0.0, 1.0),)),
    )
    assert isinstance(second, RegistrationResult) and second.alternatives[0].T is not None
    errors = sorted(roll_error_deg(a.T) for a in second.alternatives)
    assert errors[0] < 3.0, errors
    # the fits it went on from are kept, scored again
    assert any(np.allclose(a.T, wrong.T) for a in second.alternatives)
