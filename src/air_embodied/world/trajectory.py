"""Time parameterisation of joint-space paths: what the position servos are fed, sample by
sample, to move the arm from one configuration to the next.

Two profiles, both rest-to-rest along the straight joint-space line between consecutive
configurations, so the geometry the motion planner collision-checked is the geometry
executed:

- ``linear``: constant velocity, the fastest joint at ``speed`` rad/s from the first
  sample to the last (a velocity step at each end: unbounded acceleration).
- ``smooth``: jerk-limited and time-optimal under per-joint velocity, acceleration and jerk
  limits, phase-synchronised so every joint starts and stops together and the
  configuration stays on the line (ruckig's ``Synchronization.Phase``).

A spline through all configurations without stopping (TOPP-RA, ``toppra``) was measured
as the alternative and not taken: it leaves the checked segments
(``benchmarks/trajectory.py``, docs/dependencies.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits used for every joint (rad/s, rad/s^2, rad/s^3). The UR5e allows
    3.14 rad/s; the world moves slower (``WorldConfig.joint_speed``)."""

    velocity: float = 1.5
    acceleration: float = 4.0
    jerk: float = 40.0


def linear_steps(q0: np.ndarray, q1: np.ndarray, speed: float, dt: float) -> int:
    """How many ``dt`` steps ``linear_profile`` takes from q0 to q1."""
    dur = max(float(np.abs(np.asarray(q1, float) - np.asarray(q0, float)).max()) / speed, 0.05)
    return max(1, int(dur / dt))


def linear_profile(q0: np.ndarray, q1: np.ndarray, speed: float, dt: float) -> np.ndarray:
    """[n,dof] servo targets from q0 (excluded) to q1 (included), every ``dt`` s, the
    fastest joint at ``speed`` rad/s (at least 0.05 s)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    n = linear_steps(q0, q1, speed, dt)
    return q0 + (np.arange(1, n + 1) / n)[:, None] * (q1 - q0)


def smooth_profile(q0: np.ndarray, q1: np.ndarray, limits: JointLimits, dt: float) -> np.ndarray:
    """[n,dof] servo targets from q0 (excluded) to q1 (included), every ``dt`` s: the
    jerk-limited rest-to-rest motion on the straight line (ruckig, phase-synchronised).
    The last sample is exactly q1."""
    from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    dof = len(q0)
    if np.abs(q1 - q0).max() < 1e-9:
        return q1[None].copy()
    inp = InputParameter(dof)
    inp.current_position, inp.target_position = q0.tolist(), q1.tolist()
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * dof
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = (
        [limits.velocity] * dof,
        [limits.acceleration] * dof,
        [limits.jerk] * dof,
    )
    inp.synchronization = Synchronization.Phase
    traj = Trajectory(dof)
    result = Ruckig(dof).calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise RuntimeError(
            f"ruckig could not time the segment ({result}) from {q0.round(3).tolist()} to {q1.round(3).tolist()}"
        )
    n = max(1, int(np.ceil(traj.duration / dt)))
    out = np.array([traj.at_time(min(k * dt, traj.duration))[0] for k in range(1, n + 1)])
    out[-1] = q1
    return out
