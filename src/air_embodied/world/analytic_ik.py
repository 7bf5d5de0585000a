"""Closed-form inverse kinematics for six-joint arms with the Universal Robots geometry.

A UR arm's joints 2, 3 and 4 turn about parallel axes perpendicular to joint 1's; joint
5's axis is perpendicular to those and meets joint 6's, which is perpendicular to it.
Every pose then has at most eight configurations (shoulder left/right x wrist flip x
elbow up/down, before the 2 pi copies of each angle), found in closed form (Hawkins,
"Analytic inverse kinematics for the Universal Robots UR-5/UR-10 arms", 2013):

1. P, where axes 5 and 6 meet, and axis 6's direction z6 are fixed in the site's frame,
   so the target pose gives them. Joints 2-6 move P in planes perpendicular to the
   parallel axes' direction h, so h(q1) . (P - c1) is a constant d4: two q1.
2. Axis 5 is perpendicular to h and to z6: z5 = +-(h x z6) / |h x z6|, two flips, and
   joint 5's anchor W = P - d5 z5 lies on axis 4.
3. In the plane perpendicular to h, joints 2 and 3 are a two-link arm reaching W: the law
   of cosines gives q3 (two elbows), then q2; q4 turns axis 5 onto z5, q5 axis 6 onto z6,
   q6 the site about z6.

The geometry is read from the MuJoCo model (joint anchors and axes at reference
configurations), and every angle is found as the signed angle a joint must turn to carry
a vector of the model onto its target, measured by forward kinematics: there are no DH
parameters, sign conventions or joint offsets to transcribe, and a model whose chain does
not have this structure is detected (``URChain.from_model`` returns None) rather than
solved wrongly. Each solution is checked by forward kinematics before it is returned.
Near a singularity (z6 parallel to h, W on axis 2) a branch is dropped; the caller falls
back to numerical IK there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from ..geometry import rotation_angle

_TOL = 1e-7  # geometry checks, m or unit-vector components (solutions are checked by FK)
_SINGULAR = 1e-6  # |h x z6| below it: the wrist flips are not separable


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # np.cross costs ~50 us per pair of 3-vectors here (its axis handling); a solve makes ~40
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def _signed_angle(u: np.ndarray, v: np.ndarray, a: np.ndarray) -> float:
    """The angle (rad) by which a right-handed turn about the unit axis ``a`` carries the
    direction of u's component perpendicular to a onto v's."""
    au, av = a @ u, a @ v
    return math.atan2(a @ _cross(u, v), u @ v - au * av)


def _line_distance(p: np.ndarray, c: np.ndarray, a: np.ndarray) -> float:
    """Distance (m) from point p to the line through c along the unit vector a."""
    r = p - c
    return float(np.linalg.norm(r - (r @ a) * a))


@dataclass(frozen=True)
class URChain:
    """The constants of a UR-type chain, in the world frame of the arm's fixed base.

    c1, a1: a point on joint 1's axis and its direction; h0: joint 2's axis at q1 = 0;
    d4: h . (P - c1), constant; d5: the signed distance from joint 5's anchor to P along
    axis 5; p_site, z6_site, v_site: P, axis 6's direction and a unit vector perpendicular
    to it, in the site's frame.
    """

    c1: np.ndarray
    a1: np.ndarray
    h0: np.ndarray
    d4: float
    d5: float
    p_site: np.ndarray
    z6_site: np.ndarray
    v_site: np.ndarray

    @staticmethod
    def from_model(ik) -> URChain | None:
        """The chain of ``ik`` (a ``SiteIK``: model, private data, site, six hinge joints),
        or None when its geometry is not the UR's (checked at two configurations)."""
        if len(ik.qadr) != 6 or any(ik.m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in ik.jnt):
            return None
        chain = None
        for q in (np.zeros(6), np.array([0.3, -0.7, 1.1, -0.4, 0.9, -1.3])):
            anchors, axes, T = _frames(ik, q)
            a1, h = axes[0], axes[1]
            ok = (
                abs(a1 @ h) < _TOL
                and np.linalg.norm(_cross(h, axes[2])) < _TOL
                and np.linalg.norm(_cross(h, axes[3])) < _TOL
                and abs(axes[4] @ h) < _TOL
                and abs(axes[5] @ axes[4]) < _TOL
                and _line_distance(anchors[4], anchors[3], axes[3]) < _TOL  # W on axis 4
                and _line_distance(anchors[5], anchors[4], axes[4]) < _TOL  # P on axis 5
            )
            if not ok:
                return None
            R, t = T[:3, :3], T[:3, 3]
            z6_site = R.T @ axes[5]
            v = _cross(z6_site, np.array([1.0, 0.0, 0.0]))
            if np.linalg.norm(v) < 0.5:
                v = _cross(z6_site, np.array([0.0, 1.0, 0.0]))
            here = URChain(
                c1=anchors[0],
                a1=a1,
                h0=h,
                d4=float(h @ (anchors[5] - anchors[0])),
                d5=float((anchors[5] - anchors[4]) @ axes[4]),
                p_site=R.T @ (anchors[5] - t),
                z6_site=z6_site,
                v_site=v / np.linalg.norm(v),
            )
            if chain is not None and not (
                abs(here.d4 - chain.d4) < _TOL
                and abs(here.d5 - chain.d5) < _TOL
                and np.abs(here.p_site - chain.p_site).max() < _TOL
                and np.abs(here.z6_site - chain.z6_site).max() < _TOL
            ):
                return None
            chain = chain or here
        return chain


def _frames(ik, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward kinematics at joints q [6]: the joints' anchors [6,3] and unit axes [6,3]
    (world; copies) and the site's 4x4 pose. Uses ``ik.d`` (its other coordinates as they are)."""
    d = ik.d
    d.qpos[ik.qadr] = q
    mujoco.mj_kinematics(ik.m, d)  # also the joints' xanchor and xaxis
    T = np.eye(4)
    T[:3, :3] = d.site_xmat[ik.site].reshape(3, 3)
    T[:3, 3] = d.site_xpos[ik.site]
    return d.xanchor[ik.jnt], d.xaxis[ik.jnt], T


def _turn(v: np.ndarray, a: np.ndarray, t: float) -> np.ndarray:
    """v [3] or the columns of v [3,3] turned by t rad about the unit axis a (Rodrigues)."""
    c, s = math.cos(t), math.sin(t)
    if v.ndim == 1:
        return v * c + _cross(a, v) * s + a * ((a @ v) * (1 - c))
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return (np.eye(3) + s * K + (1 - c) * (K @ K)) @ v


def _wrap(x: float) -> float:
    return math.remainder(x, 2 * math.pi)


def solve(
    ik, chain: URChain, T_des: np.ndarray, tol_pos: float, tol_rot: float
) -> tuple[list[np.ndarray], list[tuple[int, int, int]], bool]:
    """Every configuration [6] (angles in (-pi, pi]) that puts the site at ``T_des`` [4,4]
    (world) to within ``tol_pos`` m and ``tol_rot`` rad, at most eight; joint ranges are the
    caller's (``in_range``). Returns (configurations, their branches, complete): a branch
    is (shoulder, wrist, elbow), each 0 or 1, the same along any motion that crosses no
    singularity; ``complete`` is False when a branch was dropped at a singularity or
    failed its check, so that numerical IK may still find what is missing; when True, the
    list is every solution there is (empty: out of reach)."""
    R_des = T_des[:3, :3]
    P = R_des @ chain.p_site + T_des[:3, 3]
    z6 = R_des @ chain.z6_site
    # 1. q1: h(q1) = cos q1 h0 + sin q1 (a1 x h0) with h0 the axis at q1 = 0
    h0 = chain.h0
    r = P - chain.c1
    A, B = h0 @ r, _cross(chain.a1, h0) @ r
    rho = math.hypot(A, B)
    if rho < _TOL:
        return [], [], False  # P on axis 1: q1 is free
    if rho < abs(chain.d4):
        return [], [], True
    base, off = math.atan2(B, A), math.acos(max(-1.0, min(1.0, chain.d4 / rho)))
    sols: list[np.ndarray] = []
    branches: list[tuple[int, int, int]] = []
    complete = True
    for b1, q1 in enumerate(dict.fromkeys((_wrap(base + off), _wrap(base - off)))):
        anchors, axes, _ = _frames(ik, np.array([q1, 0, 0, 0, 0, 0.0]))
        h, a2, a3 = axes[1], axes[1], axes[2]
        c2, c3, c4_0 = anchors[1], anchors[2], anchors[3]
        hz = _cross(h, z6)
        n_hz = np.linalg.norm(hz)
        if n_hz < _SINGULAR:
            complete = False
            continue
        u0, w0 = c3 - c2, c4_0 - c3
        u0, w0 = u0 - (u0 @ h) * h, w0 - (w0 @ h) * h
        L2, L3 = np.linalg.norm(u0), np.linalg.norm(w0)
        psi0 = _signed_angle(u0, w0, a3)
        for b5, s5 in enumerate((1.0, -1.0)):
            z5 = s5 * hz / n_hz
            W = P - chain.d5 * z5
            dW = W - c2
            dW = dW - (dW @ h) * h
            cos_psi = (dW @ dW - L2 * L2 - L3 * L3) / (2 * L2 * L3)
            if abs(cos_psi) > 1.0:
                continue
            for b3, s3 in enumerate((1.0, -1.0)):
                q3 = _wrap(s3 * math.acos(cos_psi) - psi0)
                c4 = c3 + _turn(c4_0 - c3, a3, q3)  # joint 4's anchor after joint 3 turned
                q2 = _signed_angle(c4 - c2, W - c2, a2)
                # the wrist's references at q4 = q5 = q6 = 0, then each turn applied to them
                q = np.array([q1, q2, q3, 0.0, 0.0, 0.0])
                _, axes, T = _frames(ik, q)
                a4, a5, a6, R = axes[3], axes[4], axes[5], T[:3, :3]
                q[3] = _signed_angle(a5, z5, a4)
                a6, R = _turn(a6, a4, q[3]), _turn(R, a4, q[3])
                q[4] = _signed_angle(a6, z6, z5)
                R = _turn(R, z5, q[4])
                q[5] = _signed_angle(R @ chain.v_site, R_des @ chain.v_site, z6)
                _, _, T = _frames(ik, q)
                if np.linalg.norm(T[:3, 3] - T_des[:3, 3]) < tol_pos and rotation_angle(R_des, T[:3, :3]) < tol_rot:
                    sols.append(q)
                    branches.append((b1, b5, b3))
                else:
                    complete = False
    return sols, branches, complete


def in_range(q: np.ndarray, near: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """The copy of q [6] (each angle plus a multiple of 2 pi) within [lo, hi] nearest to
    ``near`` joint by joint, or None when some joint has no copy in its range."""
    out = np.empty_like(q)
    two_pi = 2 * math.pi
    for i in range(len(q)):
        ks = range(math.ceil((lo[i] - q[i]) / two_pi - 1e-12), math.floor((hi[i] - q[i]) / two_pi + 1e-12) + 1)
        if not ks:
            return None
        v = min((q[i] + k * two_pi for k in ks), key=lambda x: abs(x - near[i]))
        out[i] = min(max(v, lo[i]), hi[i])
    return out
