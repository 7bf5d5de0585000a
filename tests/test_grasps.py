"""Grasps on observed clouds and the pick-turn-place geometry (``grasps``), the labels of
its outcomes, and one reorientation in physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from air_embodied import grasps
from air_embodied.episode import reperception as rp
from air_embodied.geometry import axis_angle, make_pose, transform_points


def box_cloud(size, center=(0.45, 0.0), yaw_deg=0.0, step=0.003) -> np.ndarray:
    """Points on the five faces of a box that a camera can see (not the one it stands on), world."""
    sx, sy, sz = size
    out = []
    u = lambda a: np.arange(-a / 2, a / 2 + 1e-9, step)
    for x in u(sx):
        for y in u(sy):
            out.append([x, y, sz])
    for z in np.arange(0.0, sz + 1e-9, step):
        for x in u(sx):
            out += [[x, -sy / 2, z], [x, sy / 2, z]]
        for y in u(sy):
            out += [[-sx / 2, y, z], [sx / 2, y, z]]
    p = np.asarray(out)
    return transform_points(make_pose(axis_angle((0, 0, 1), math.radians(yaw_deg)), [*center, 0.0]), p)


def cylinder_cloud(radius, height, center=(0.45, 0.0), step=0.003) -> np.ndarray:
    n = int(2 * math.pi * radius / step)
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    side = [
        [center[0] + radius * math.cos(t), center[1] + radius * math.sin(t), z]
        for z in np.arange(0, height, step)
        for t in a
    ]
    r = np.arange(0, radius, step)
    top = [[center[0] + q * math.cos(t), center[1] + q * math.sin(t), height] for q in r for t in a[::3]]
    return np.asarray(side + top)


def test_a_box_is_grasped_across_its_short_side_squarely():
    pts = box_cloud((0.09, 0.05, 0.06), yaw_deg=30.0)
    gs, why = grasps.top_grasps(pts, 0.0)
    assert gs and why == ""
    short = np.array([-math.sin(math.radians(30)), math.cos(math.radians(30)), 0.0])
    best = gs[0]
    assert abs(best.width - 0.05) < 0.004, best.width
    assert abs(best.axis @ short) > math.cos(math.radians(16))
    assert best.quality > 0.7
    # every grasp offered meets the faces within the friction cone: no corner is squeezed
    long = np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    for g in gs:
        assert max(abs(g.axis @ short), abs(g.axis @ long)) > math.cos(math.radians(grasps.MAX_CONTACT_DEG + 1))
        assert g.width <= grasps.GRIPPER.max_width
        assert g.pose[2, 3] >= grasps.GRIPPER.tip_clearance - 1e-9  # fingertips above the table
        assert np.allclose(g.pose[:3, 2], [0, 0, -1])  # from above


def test_a_cylinder_is_grasped_through_its_axis():
    pts = cylinder_cloud(0.03, 0.08)
    gs, _ = grasps.top_grasps(pts, 0.0)
    assert len(gs) >= 6  # any direction will do
    for g in gs:
        # the fingers' slab (finger_width wide) holds the widest chord within it
        off = abs(float((g.center[:2] - [0.45, 0.0]) @ np.cross(g.axis, [0, 0, 1.0])[:2]))
        nearest = max(off - grasps.GRIPPER.finger_width / 2, 0.0)
        assert abs(g.width - 2 * math.sqrt(0.03**2 - nearest**2)) < 0.004, (g.width, off)
    middle = [g for g in gs if np.linalg.norm(g.center[:2] - [0.45, 0.0]) < 0.004]
    assert middle and all(abs(g.width - 0.06) < 0.004 for g in middle)
    assert all(abs(g.center[2] - 0.04) < 0.012 for g in gs)  # the pads at about half its height


def test_an_object_too_wide_for_the_gripper_gets_no_grasp_and_the_reason():
    gs, why = grasps.top_grasps(box_cloud((0.14, 0.11, 0.05)), 0.0)
    assert gs == []
    assert "wide" in why and f"{grasps.GRIPPER.max_width * 1000:.0f} mm" in why
    gs, why = grasps.top_grasps(box_cloud((0.06, 0.04, 0.012)), 0.0)
    assert gs == [] and "too low" in why
    assert grasps.reorientations(np.zeros((5, 3)), 0.0) == ([], "too few observed points (5) to plan a grasp")


@pytest.mark.parametrize("sign", [1, -1])
def test_the_planned_turn_puts_the_object_down_on_a_side_with_the_gripper_clear(sign):
    size = np.array([0.08, 0.05, 0.06])
    pts = box_cloud(size, yaw_deg=0.0)
    gs = grasps.top_grasps(pts, 0.0)[0]
    g = min(gs, key=lambda g: float(np.linalg.norm(g.center[:2] - [0.45, 0.0])) + (1 - abs(g.axis[1])))  # the middle
    r, why = grasps.reorientation(g, sign, grasps.support_points(pts, 0.0), 0.0)
    assert r is not None, why
    assert len(r.phases) == len(r.waypoints) and r.phases[:3] == ("standoff", "grasp", "lift")
    assert r.phases[-3:] == ("place", "descend", "retreat")
    # the turn: about the grasp axis, by 90 - beta degrees, and the up axis follows it
    assert abs(abs(r.turn_deg) - (90 - r.notes["beta_deg"])) < 1e-9 and np.sign(r.turn_deg) == sign
    R = r.motion[:3, :3]
    assert np.allclose(R @ g.axis, g.axis)
    assert math.isclose(math.degrees(math.acos(np.clip(R[2, 2], -1, 1))), abs(r.turn_deg), abs_tol=1e-6)
    assert np.allclose(r.expected_up, R @ [0, 0, 1.0]) and np.allclose(r.bottom_normal, -r.expected_up)
    # put down: the box's lowest corner touches the table, none below
    corners = np.array(
        [[sx * size[0] / 2 + 0.45, sy * size[1] / 2, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0, size[2])]
    )
    assert abs(transform_points(r.motion, corners)[:, 2].min()) < 0.002
    # the hand moves with the object: the TCP at the place is the grasp moved by the motion
    place = r.waypoints[r.phases.index("place")]
    assert np.allclose(place[:3, :3], R @ g.pose[:3, :3]) and abs(place[2, 3] - (r.motion @ g.pose)[2, 3] - 0.01) < 1e-9
    # the gripper's body clears the table at the lowest place pose; the turning object clears it too
    low = r.waypoints[r.phases.index("descend")]
    assert transform_points(low, grasps.GRIPPER.corners())[:, 2].min() >= grasps.BODY_CLEARANCE - 1e-9
    for T in r.waypoints[[i for i, p in enumerate(r.phases) if p == "turn"]]:
        held = T @ np.linalg.inv(g.pose)  # how the object moved with the hand
        assert transform_points(held, corners)[:, 2].min() > grasps.LIFT_CLEARANCE - 0.005


def test_reorientation_outcomes_are_read_from_the_estimated_motion():
    c = np.array([0.0, 0.0, 0.03])
    before = np.eye(4)
    planned = axis_angle((0, 1, 0), math.radians(-80)) @ [0, 0, 1.0]
    on_side = make_pose(axis_angle((0, 1, 0), math.radians(-90)), [0.05, 0, 0])
    assert rp.reorientation_outcome("held", before, on_side, planned, c)[0] == "reoriented"
    other_side = make_pose(axis_angle((1, 0, 0), math.radians(90)), [0.05, 0, 0])
    assert rp.reorientation_outcome("held", before, other_side, planned, c)[0] == "turned_partly"
    moved = make_pose(t=[0.04, 0, 0])
    assert rp.reorientation_outcome("held", before, moved, planned, c)[0] == "slid"
    assert rp.reorientation_outcome("held", before, before, planned, c)[0] == "not_moved"
    assert rp.reorientation_outcome("dropped", before, on_side, planned, c)[0] == "dropped"
    assert rp.reorientation_outcome("grasp_failed", before, moved, planned, c)[0] == "grasp_failed"
    from air_embodied.world.base import Failure

    assert rp.not_executed("reorient", Failure.COLLISION) == "collided"
    assert rp.not_executed("reorient", Failure.IK_FAILED) == "not_reachable"
    assert rp.not_executed("knock_over", Failure.COLLISION) == "not_executed"


def test_the_gripper_model_holds_the_worlds_gripper():
    """The planner's boxes around the gripper contain every collision geom of the
    world's Robotiq 2F-85 (fingers open), in the tool frame."""
    import mujoco

    from air_embodied.world import SimWorld
    from air_embodied.world.sim import GRIP_OPEN, TCP_OFFSET

    w = SimWorld()
    w.reset("block")
    w._close_gripper(GRIP_OPEN)
    m, d = w.m, w.d
    s = w.ik.site
    T_tcp = make_pose(d.site_xmat[s].reshape(3, 3), d.site_xpos[s]) @ make_pose(t=[0, 0, TCP_OFFSET])
    inv = np.linalg.inv(T_tcp)
    boxes = grasps.GRIPPER.body
    for gi in w.gripper_geoms:
        if not (m.geom_contype[gi] or m.geom_conaffinity[gi]):
            continue
        R, p = d.geom_xmat[gi].reshape(3, 3), d.geom_xpos[gi]
        if m.geom_type[gi] == mujoco.mjtGeom.mjGEOM_MESH:
            mid = m.geom_dataid[gi]
            v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        else:
            h = m.geom_size[gi]
            v = np.array([[sx * h[0], sy * h[1], sz * h[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        pts = transform_points(inv, v @ R.T + p)
        inside = np.zeros(len(pts), bool)
        for lo, hi in boxes:
            inside |= np.all((pts >= np.array(lo) - 0.004) & (pts <= np.array(hi) + 0.004), axis=1)
        assert inside.all(), (m.geom(gi).name, pts[~inside][:3])
    w.close()
