"""Edits of Gaussian parameters that keep the optimizer state consistent (as gsplat's
``strategy/ops.py`` does for adding, removing and splitting): here, a rigid motion.

Moving the model by T = (R, t) maps a Gaussian's mean m -> R m + t, its rotation
R_g -> R R_g (quaternion q -> q_R (x) q, a fixed orthogonal 4x4 map L), and its view-
dependent colour f(d) -> f(R^T d), i.e. every SH band l's coefficients c_l -> D_l c_l with
the real Wigner matrix D_l of R. Scales, opacities and the DC term do not change. Each
map is linear, so Adam's first moments move exactly with it (m -> M m); the second moments
(elementwise squares) move with M∘M, which is exact when M is a signed permutation (a
rotation by multiples of 90 degrees about the axes) and an approximation otherwise.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .adam import Adam
from .gaussians import Gaussians, rotmat_to_quat
from .sh import eval_sh, num_sh_bases


def quat_left_matrix(q: np.ndarray) -> np.ndarray:
    """[4,4] matrix L with L p = q (x) p (Hamilton product, w,x,y,z)."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def rotmat_to_quat_np(R: np.ndarray) -> np.ndarray:
    """[3,3] rotation -> unit quaternion (w,x,y,z), w >= 0."""
    return rotmat_to_quat(torch.as_tensor(R, dtype=torch.float64)[None])[0].numpy()


def sh_rotation(R: np.ndarray, degree: int) -> np.ndarray:
    """[K,K] block-diagonal matrix (K = (degree+1)^2) taking SH coefficients of a colour
    function f to those of f(R^T d), in the basis and order of ``eval_sh`` (3DGS's).

    Each band is solved by least squares from the basis evaluated on 64 fixed directions:
    the bands are rotation-invariant subspaces, so the fit is exact to rounding.
    """
    K = num_sh_bases(degree)
    d = torch.as_tensor(np.random.default_rng(0).normal(size=(64, 3)), dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    eye = torch.eye(K, dtype=torch.float64)[None].expand(64, K, K)  # one-hot coefficients
    Y = eval_sh(degree, eye, d)  # [64, K]: the basis functions at d
    Yr = eval_sh(degree, eye, d @ torch.as_tensor(R, dtype=torch.float64))  # at R^T d (rows d^T R)
    D = np.zeros((K, K))
    for l in range(degree + 1):
        s = slice(l * l, (l + 1) * (l + 1))
        D[s, s] = np.linalg.lstsq(Y[:, s].numpy(), Yr[:, s].numpy(), rcond=None)[0]  # Y(d) D = Y(R^T d)
    return D


def _maps(T: np.ndarray, sh_degree: int) -> dict[str, np.ndarray]:
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    return {"means": R, "quats": quat_left_matrix(rotmat_to_quat_np(R)), "shN": sh_rotation(R, sh_degree)[1:, 1:]}


def _apply(name: str, M: Tensor, x: Tensor) -> Tensor:
    """Apply a parameter's linear map M to a tensor shaped like that parameter."""
    if name == "shN":  # [N, K-1, 3]: mix coefficients, per colour channel
        return torch.einsum("ij,njc->nic", M, x)
    return x @ M.T  # [N, D]


def rigid_transform(g: Gaussians, T) -> Gaussians:
    """A copy of ``g`` moved by the 4x4 transform ``T`` (detached tensors)."""
    T = np.asarray(T.detach().cpu() if isinstance(T, Tensor) else T, dtype=np.float64)
    maps = _maps(T, g.sh_degree)
    out = {}
    for k, v in g.params().items():
        v = v.detach()
        if k in maps:
            v = _apply(k, torch.as_tensor(maps[k], dtype=v.dtype), v)
        if k == "means":
            v = v + torch.as_tensor(T[:3, 3], dtype=v.dtype)
        out[k] = v.clone()
    return Gaussians(**out)


def transform_moments(
    name: str, T, sh_degree: int, first: Tensor, second: Tensor | None = None
) -> tuple[Tensor, Tensor | None]:
    """Adam's (first, second) moments of parameter ``name`` after the model moved by ``T``."""
    maps = _maps(np.asarray(T, dtype=np.float64), sh_degree)
    if name not in maps:
        return first, second
    M = torch.as_tensor(maps[name], dtype=first.dtype)
    return _apply(name, M, first), None if second is None else _apply(name, M * M, second)


@torch.no_grad()
def transform_optimizer(opt: Adam, old: Gaussians, new: Gaussians, T, sh_degree: int) -> None:
    """Swap ``old``'s parameters for ``new``'s in ``opt`` (param groups named as
    ``PARAM_NAMES``), carrying Adam's state through the motion."""
    for group in opt.param_groups:
        k = group["name"]
        p_old, p_new = group["params"][0], getattr(new, k)
        st = opt.state.pop(p_old, None)
        if st:
            st["exp_avg"], st["exp_avg_sq"] = transform_moments(k, T, sh_degree, st["exp_avg"], st["exp_avg_sq"])
            opt.state[p_new] = st
        group["params"][0] = p_new
