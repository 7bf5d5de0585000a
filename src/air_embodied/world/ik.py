"""Inverse kinematics for a MuJoCo site: damped least squares with restarts.

Works on a private ``MjData`` (kinematics only), so queries never disturb the simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class IKConfig:
    max_iters: int = 150
    damping: float = 1e-3
    tol_pos: float = 1e-5  # m
    tol_rot: float = 1e-4  # rad
    max_step: float = 0.3  # rad per iteration
    restarts: int = 8


def rotation_error(R_des: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) that turns R into R_des."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, (R_des @ R.T).ravel())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


class SiteIK:
    """IK of one site over a set of hinge joints.

    Args:
        model: compiled model. site: site name. joints: names of the joints to solve for.
    """

    def __init__(self, model: mujoco.MjModel, site: str, joints: tuple[str, ...], config: IKConfig | None = None) -> None:
        self.m = model
        self.d = mujoco.MjData(model)
        self.site = model.site(site).id
        self.qadr = np.array([model.joint(j).qposadr[0] for j in joints])
        self.dadr = np.array([model.joint(j).dofadr[0] for j in joints])
        self.lo = np.array([model.joint(j).range[0] for j in joints])
        self.hi = np.array([model.joint(j).range[1] for j in joints])
        self.cfg = config or IKConfig()

    def fk(self, q: np.ndarray, base_qpos: np.ndarray | None = None) -> np.ndarray:
        """4x4 world pose of the site for joint values q."""
        if base_qpos is not None:
            self.d.qpos[:] = base_qpos
        self.d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.m, self.d)
        T = np.eye(4)
        T[:3, :3] = self.d.site_xmat[self.site].reshape(3, 3)
        T[:3, 3] = self.d.site_xpos[self.site]
        return T

    def _solve_from(self, T_des: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Damped least squares from q0: dq = J^T (J J^T + damping I)^-1 e, with e the
        site's position and rotation error [6] (world frame), each step capped at
        ``max_step`` and clipped to the joint ranges. The system is solved by MuJoCo's
        Cholesky routines into preallocated buffers: per iteration the numpy calls, not
        the arithmetic, were the cost (an episode asks for ~60k iterations)."""
        c = self.cfg
        m, d, site = self.m, self.d, self.site
        q = q0.copy()
        jp = np.zeros((3, m.nv))
        jr = np.zeros((3, m.nv))
        J = np.empty((6, len(self.dadr)))
        A = np.empty((6, 6))
        damp = c.damping * np.eye(6)
        e = np.empty(6)
        x = np.empty(6)
        p_des = T_des[:3, 3]
        R_des = T_des[:3, :3]
        ep = er = np.inf
        for _ in range(c.max_iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            e[:3] = p_des - d.site_xpos[site]
            e[3:] = rotation_error(R_des, d.site_xmat[site].reshape(3, 3))
            ep = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
            er = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
            if ep < c.tol_pos and er < c.tol_rot:
                break
            mujoco.mj_jacSite(m, d, jp, jr, site)
            J[:3] = jp[:, self.dadr]
            J[3:] = jr[:, self.dadr]
            np.matmul(J, J.T, out=A)
            A += damp
            mujoco.mju_cholFactor(A, 0.0)
            mujoco.mju_cholSolve(x, A, e)
            dq = J.T @ x
            n = np.abs(dq).max()
            if n > c.max_step:
                dq *= c.max_step / n
            q = np.clip(q + dq, self.lo, self.hi)
        return q, ep, er

    def solve(self, T_des: np.ndarray, q_current: np.ndarray, base_qpos: np.ndarray, rng: np.random.Generator, extra_seeds: list[np.ndarray] | None = None, restarts: int | None = None) -> tuple[np.ndarray | None, float, float]:
        """Solve for q reaching T_des; among converged solutions the one closest to
        ``q_current``. Returns (q or None, best position error m, best rotation error rad)."""
        sols, ep, er = self.solve_all(T_des, q_current, base_qpos, rng, extra_seeds, restarts)
        return (sols[0] if sols else None), ep, er

    def solve_all(self, T_des: np.ndarray, q_current: np.ndarray, base_qpos: np.ndarray, rng: np.random.Generator, extra_seeds: list[np.ndarray] | None = None, restarts: int | None = None, seed_current: bool = True) -> tuple[list[np.ndarray], float, float]:
        """Every distinct converged solution (closest to ``q_current`` first: L1 distance,
        solutions within 1e-3 rad of each other counted once), and the best errors.
        ``seed_current``: start one descent from ``q_current`` (else it only orders)."""
        c = self.cfg
        self.d.qpos[:] = base_qpos
        seeds = ([q_current] if seed_current else []) + list(extra_seeds or [])
        n_rand = c.restarts if restarts is None else restarts
        seeds += [rng.uniform(np.maximum(self.lo, -np.pi), np.minimum(self.hi, np.pi)) for _ in range(n_rand)]
        sols: list[tuple[float, np.ndarray]] = []
        best_err = (np.inf, np.inf)
        for s in seeds:
            q, ep, er = self._solve_from(T_des, s)
            if ep < 10 * c.tol_pos and er < 10 * c.tol_rot:
                if all(np.abs(q - o).max() > 1e-3 for _, o in sols):
                    sols.append((float(np.abs(q - q_current).sum()), q))
                if not sols or ep + er < sum(best_err):
                    best_err = (ep, er)
            elif not sols and ep + er < sum(best_err):
                best_err = (ep, er)
        sols.sort(key=lambda x: x[0])
        return [q for _, q in sols], best_err[0], best_err[1]
