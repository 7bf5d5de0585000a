"""Inverse kinematics for a MuJoCo site: closed form for arms with the UR's geometry
(``analytic_ik``), damped least squares with restarts otherwise and where the closed form
gives up (singularities).

Works on a private ``MjData`` (kinematics only), so queries never disturb the simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from . import analytic_ik
from .analytic_ik import URChain


@dataclass(frozen=True)
class IKConfig:
    max_iters: int = 150
    damping: float = 1e-3
    tol_pos: float = 1e-5  # m
    tol_rot: float = 1e-4  # rad
    max_step: float = 0.3  # rad per iteration
    restarts: int = 8
    method: str = "auto"  # "auto": closed form when the chain allows it; "dls": numerical only

    def __post_init__(self) -> None:
        if self.method not in ("auto", "dls"):
            raise ValueError(f"IKConfig.method must be 'auto' or 'dls', got {self.method!r}")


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

    def __init__(
        self, model: mujoco.MjModel, site: str, joints: tuple[str, ...], config: IKConfig | None = None
    ) -> None:
        self.m = model
        self.d = mujoco.MjData(model)
        self.site = model.site(site).id
        self.jnt = np.array([model.joint(j).id for j in joints])
        self.qadr = np.array([model.joint(j).qposadr[0] for j in joints])
        self.dadr = np.array([model.joint(j).dofadr[0] for j in joints])
        self.lo = np.array([model.joint(j).range[0] for j in joints])
        self.hi = np.array([model.joint(j).range[1] for j in joints])
        self.cfg = config or IKConfig()
        self.chain = URChain.from_model(self) if self.cfg.method == "auto" else None
        self._branches: dict[bytes, tuple[int, int, int] | None] = {}  # configuration -> its branch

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

    def solve(
        self,
        T_des: np.ndarray,
        q_current: np.ndarray,
        base_qpos: np.ndarray,
        rng: np.random.Generator,
        extra_seeds: list[np.ndarray] | None = None,
        restarts: int | None = None,
    ) -> tuple[np.ndarray | None, float, float]:
        """Solve for q reaching T_des; among converged solutions the one closest to
        ``q_current``. Returns (q or None, best position error m, best rotation error rad)."""
        sols, ep, er = self.solve_all(T_des, q_current, base_qpos, rng, extra_seeds, restarts)
        return (sols[0] if sols else None), ep, er

    def solve_all(
        self,
        T_des: np.ndarray,
        q_current: np.ndarray,
        base_qpos: np.ndarray,
        rng: np.random.Generator,
        extra_seeds: list[np.ndarray] | None = None,
        restarts: int | None = None,
        seed_current: bool = True,
        branches_of: list[np.ndarray] | None = None,
    ) -> tuple[list[np.ndarray], float, float]:
        """Every distinct converged solution (closest to ``q_current`` first: L1 distance,
        solutions within 1e-3 rad of each other counted once), and the best errors.

        With the closed form (``self.chain``) these are all the solutions within the joint
        ranges, each angle the 2 pi copy nearest ``q_current``, or with ``branches_of``
        (configurations [6]) those on the branches (shoulder, wrist, elbow) of these
        configurations only; the numerical descents run only where the closed form gave
        up (a singular branch), or, when there is no solution and ``seed_current``, one
        descent from ``q_current`` to report how close it gets (else the errors are inf).
        Otherwise the descents start at
        ``q_current`` (``seed_current``; else it only orders), ``extra_seeds`` and
        ``restarts`` points drawn from ``rng`` within the ranges."""
        c = self.cfg
        self.d.qpos[:] = base_qpos
        if self.chain is not None:
            found, branches, complete = analytic_ik.solve(self, self.chain, T_des, c.tol_pos, c.tol_rot)
            if branches_of is not None:
                keep = {self.branch(q, base_qpos) for q in branches_of}
                if None not in keep:  # a configuration at a singularity has no one branch: keep all
                    found = [q for q, b in zip(found, branches) if b in keep]
            sols = self._distinct([analytic_ik.in_range(q, q_current, self.lo, self.hi) for q in found], q_current)
            if sols or complete:
                if sols:
                    return sols, 0.0, 0.0
                if not seed_current:  # a planning query: how close it gets is not asked
                    return [], np.inf, np.inf
                _, ep, er = self._solve_from(T_des, q_current)
                return [], ep, er
        seeds = ([q_current] if seed_current else []) + list(extra_seeds or [])
        n_rand = c.restarts if restarts is None else restarts
        seeds += [rng.uniform(np.maximum(self.lo, -np.pi), np.minimum(self.hi, np.pi)) for _ in range(n_rand)]
        converged: list[np.ndarray] = []
        best_err = (np.inf, np.inf)  # the best converged descent's, else the best of all
        for s in seeds:
            q, ep, er = self._solve_from(T_des, s)
            ok = ep < 10 * c.tol_pos and er < 10 * c.tol_rot
            if (ok or not converged) and (ok and not converged or ep + er < sum(best_err)):
                best_err = (ep, er)
            if ok:
                converged.append(q)
        return self._distinct(converged, q_current), best_err[0], best_err[1]

    def branch(self, q: np.ndarray, base_qpos: np.ndarray | None = None) -> tuple[int, int, int] | None:
        """The closed form's branch (shoulder, wrist, elbow) of configuration q [6], or None
        (no closed form, or q at a singularity where branches meet)."""
        if self.chain is None:
            return None
        key = np.round(np.asarray(q, float), 9).tobytes()
        if key not in self._branches:
            T = self.fk(q, base_qpos)
            found, branches, _ = analytic_ik.solve(self, self.chain, T, self.cfg.tol_pos, self.cfg.tol_rot)
            match = [
                b
                for f, b in zip(found, branches)
                if float(np.abs(np.remainder(f - q + np.pi, 2 * np.pi) - np.pi).max()) < 1e-6
            ]
            if len(self._branches) > 256:
                self._branches.clear()
            self._branches[key] = match[0] if len(match) == 1 else None
        return self._branches[key]

    @staticmethod
    def _distinct(qs: list[np.ndarray | None], q_current: np.ndarray) -> list[np.ndarray]:
        """The configurations that are not None, those within 1e-3 rad of an earlier one
        dropped, closest to ``q_current`` (L1) first."""
        out: list[np.ndarray] = []
        for q in qs:
            if q is not None and all(np.abs(q - o).max() > 1e-3 for o in out):
                out.append(q)
        return sorted(out, key=lambda q: float(np.abs(q - q_current).sum()))
