"""Inverse kinematics: the closed form for UR-type arms against forward kinematics and
against the numerical solver, and its refusal of chains without that geometry."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from air_embodied.world import analytic_ik
from air_embodied.world.ik import IKConfig, SiteIK
from air_embodied.world.scene import ARM_JOINTS, _menagerie_spec

JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")


def _chain_xml(tilt_j3: float = 0.0) -> str:
    """A six-joint arm with the UR's structure (other link lengths, a tilted base, the site
    off the flange's axis); ``tilt_j3`` != 0 turns joint 3's axis out of parallel."""
    ax3 = f"0 {np.cos(tilt_j3):.6f} {np.sin(tilt_j3):.6f}"
    return f"""
<mujoco><compiler angle="radian"/><worldbody><body name="base" pos="0.1 -0.2 0.05" quat="0.97 0.1 0.2 0">
  <body pos="0 0 0.2"><joint name="j1" axis="0 0 1" range="-6.2832 6.2832"/><geom size="0.04"/>
    <body pos="0 0.15 0" quat="1 0 1 0"><joint name="j2" axis="0 1 0" range="-6.2832 6.2832"/><geom size="0.04"/>
      <body pos="0 -0.12 0.5"><joint name="j3" axis="{ax3}" range="-3.1415 3.1415"/><geom size="0.04"/>
        <body pos="0 0 0.45" quat="1 0 1 0"><joint name="j4" axis="0 1 0" range="-6.2832 6.2832"/><geom size="0.03"/>
          <body pos="0 0.11 0"><joint name="j5" axis="0 0 1" range="-6.2832 6.2832"/><geom size="0.03"/>
            <body pos="0 0 0.09"><joint name="j6" axis="0 1 0" range="-6.2832 6.2832"/><geom size="0.03"/>
              <site name="tool" pos="0.02 0.08 0.01" quat="0.6 0.8 0 0"/>
</body></body></body></body></body></body></body></worldbody></mujoco>"""


def _ur5e() -> SiteIK:
    return SiteIK(_menagerie_spec("universal_robots_ur5e", "ur5e").compile(), "attachment_site", ARM_JOINTS)


def _synthetic(tilt: float = 0.0, method: str = "auto") -> SiteIK:
    return SiteIK(mujoco.MjModel.from_xml_string(_chain_xml(tilt)), "tool", JOINTS, IKConfig(method=method))


def _angle_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Largest joint difference modulo 2 pi (rad)."""
    return float(np.abs(np.remainder(a - b + np.pi, 2 * np.pi) - np.pi).max())


def _pose_error(ik: SiteIK, q: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    from air_embodied.world.ik import rotation_error

    F = ik.fk(q)
    return float(np.linalg.norm(F[:3, 3] - T[:3, 3])), float(np.linalg.norm(rotation_error(T[:3, :3], F[:3, :3])))


@pytest.mark.parametrize("make", [_ur5e, _synthetic], ids=["ur5e", "other-ur-geometry"])
def test_closed_form_recovers_the_configuration_and_every_solution_reaches_the_pose(make):
    ik = make()
    assert ik.chain is not None
    rng = np.random.default_rng(1)
    counts = []
    for _ in range(150):
        q = rng.uniform(np.maximum(ik.lo, -np.pi), np.minimum(ik.hi, np.pi))
        T = ik.fk(q)
        sols, _, complete = analytic_ik.solve(ik, ik.chain, T, 1e-7, 1e-6)
        assert complete and 1 <= len(sols) <= 8
        assert min(_angle_gap(s, q) for s in sols) < 1e-7  # the configuration it came from
        for s in sols:
            ep, er = _pose_error(ik, s, T)
            assert ep < 1e-9 and er < 1e-8, (ep, er)
        assert all(_angle_gap(a, b) > 1e-3 for i, a in enumerate(sols) for b in sols[:i])  # distinct
        counts.append(len(sols))
    assert max(counts) == 8  # a generic pose has all eight branches


def test_closed_form_finds_every_solution_the_numerical_descents_find():
    ik, dls = _synthetic(), _synthetic(method="dls")
    assert dls.chain is None
    rng = np.random.default_rng(2)
    found_by_dls = 0
    for _ in range(12):
        q = rng.uniform(np.maximum(ik.lo, -np.pi), np.minimum(ik.hi, np.pi))
        T = ik.fk(q)
        mine, _, _ = ik.solve_all(T, q, np.zeros(6), np.random.default_rng(0))
        theirs, _, _ = dls.solve_all(T, q, np.zeros(6), np.random.default_rng(0), restarts=40)
        assert theirs and mine
        for s in theirs:
            assert min(_angle_gap(s, m) for m in mine) < 1e-2  # the descents stop within 10x their tolerance
        found_by_dls += len(theirs)
        assert np.array_equal(mine[0], min(mine, key=lambda m: np.abs(m - q).sum()))  # nearest first
        assert _angle_gap(mine[0], q) < 1e-7 and np.abs(mine[0] - q).max() < 1e-7  # the copy nearest q
    assert found_by_dls > 12  # the descents found other branches too, all among ours


def test_solutions_respect_the_joint_ranges_and_take_the_copy_nearest_the_current_joints():
    ik = _ur5e()
    q = np.array([-0.4, -1.2, 2.9, 1.0, -1.4, -0.3])
    T = ik.fk(q)
    near = q + np.array([2 * np.pi, 0, 0, -2 * np.pi, 0, 2 * np.pi]) + 0.05
    sols, _, _ = ik.solve_all(T, near, np.zeros(ik.m.nq), np.random.default_rng(0))
    assert np.abs(sols[0] - (near - 0.05)).max() < 1e-7  # each angle's copy closest to `near`
    for s in sols:
        assert (s >= ik.lo).all() and (s <= ik.hi).all()
    elbow_only = np.array([0.0, 0.0, 3.1416, 0.0, 0.0, 0.0])  # beyond the elbow's +-3.1415, no copy within
    assert analytic_ik.in_range(elbow_only, np.zeros(6), ik.lo, ik.hi) is None


def test_out_of_reach_is_reported_with_the_numerical_best_error():
    ik = _ur5e()
    T = ik.fk(np.zeros(6))
    T[:3, 3] = [1.5, 0.3, 0.4]  # beyond the arm's ~0.9 m
    sols, _, complete = analytic_ik.solve(ik, ik.chain, T, 1e-7, 1e-6)
    assert sols == [] and complete
    sols, ep, er = ik.solve_all(T, np.zeros(6), np.zeros(ik.m.nq), np.random.default_rng(0))
    assert sols == [] and 0.3 < ep < np.inf and np.isfinite(er)


def test_a_chain_without_the_ur_geometry_is_solved_numerically():
    ik = _synthetic(tilt=0.2)
    assert ik.chain is None
    q = np.array([0.3, -0.8, 1.0, -0.5, 0.7, 0.2])
    T = ik.fk(q)
    sol, ep, er = ik.solve(T, q + 0.1, np.zeros(6), np.random.default_rng(0))
    assert sol is not None and ep < 1e-4 and er < 1e-3


def test_ik_method_is_checked():
    with pytest.raises(ValueError, match="IKConfig.method"):
        IKConfig(method="closed")


def test_branches_are_told_apart_and_a_planning_query_keeps_to_the_given_ones():
    ik = _ur5e()
    rng = np.random.default_rng(3)
    while True:  # a pose with all eight branches
        q = rng.uniform(-np.pi, np.pi, 6)
        T = ik.fk(q)
        found, branches, _ = analytic_ik.solve(ik, ik.chain, T, 1e-7, 1e-6)
        if len(found) == 8:
            break
    assert len(set(branches)) == 8  # one solution per branch
    assert ik.branch(q) == branches[[_angle_gap(f, q) < 1e-7 for f in found].index(True)]
    # a small motion stays on its branch; the branch's solution of a nearby pose is the nearby one
    for _ in range(5):
        q2 = q + rng.normal(0, 0.05, 6)
        assert ik.branch(q2) == ik.branch(q)
        sols, _, _ = ik.solve_all(ik.fk(q2), q, np.zeros(ik.m.nq), rng, branches_of=[q])
        assert len(sols) == 1 and np.abs(sols[0] - q2).max() < 1e-7
    other = [f for f, b in zip(found, branches) if b != ik.branch(q)]
    sols, _, _ = ik.solve_all(T, q, np.zeros(ik.m.nq), rng, branches_of=[q, other[0]])
    assert len(sols) == 2
