"""Adam for the Gaussians' parameters, without ``torch.optim``.

Every method of a ``torch.optim`` optimizer is wrapped in ``torch._disable_dynamo``, whose
first call imports ``torch._dynamo`` (and sympy): constructing ``torch.optim.Adam`` took
3 s and 72 MB of peak memory in every process here, as much as importing torch itself
(docs/performance-notes.md). So the trainer has its own: the update of
``torch.optim.Adam`` without weight decay or AMSGrad,

    m <- m + (1 - beta1) (g - m)        v <- beta2 v + (1 - beta2) g^2
    p <- p - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

for each parameter with a gradient (t: that parameter's step count), in one compiled
pass per parameter for contiguous CPU tensors (``_update``) and with torch ops otherwise
(CUDA). Its ``state`` and ``state_dict`` have ``torch.optim.Adam``'s layout (per parameter
``step``, ``exp_avg``, ``exp_avg_sq``; groups with ``lr``, ``betas``, ``eps``), so a
checkpoint written by either loads in the other.
"""

from __future__ import annotations

import math

import numba
import torch
from torch import Tensor

# what a group of torch.optim.Adam can set that this update does not do
_UNSUPPORTED = {"weight_decay": 0.0, "amsgrad": False, "maximize": False}


# error_model="numpy": no zero-division check on the update's division, which had kept
# the loop from vectorising (the same bits, 7.4x faster at 45k floats: tools/perf/adam.py)
@numba.njit(cache=True, error_model="numpy")
def _update(p, g, m, v, step_size, bc2_sqrt, beta1, beta2, eps):
    """In place, one Adam step of the flat arrays p, m, v [n] with gradient g [n] (one
    dtype), the update's scalars rounded to that dtype so that the loop vectorises."""
    dt = p.dtype
    one_b1 = dt.type(1.0 - beta1)
    b2 = dt.type(beta2)
    one_b2 = dt.type(1.0 - beta2)
    ss = dt.type(step_size)
    bc = dt.type(bc2_sqrt)
    e = dt.type(eps)
    for i in range(p.shape[0]):
        gi = g[i]
        mi = m[i] + one_b1 * (gi - m[i])
        vi = b2 * v[i] + one_b2 * gi * gi
        m[i] = mi
        v[i] = vi
        p[i] -= ss * mi / (math.sqrt(vi) / bc + e)


def _compiled(p: Tensor, *others: Tensor) -> bool:
    return all(
        t.device.type == "cpu"
        and t.dtype == p.dtype
        and t.dtype in (torch.float32, torch.float64)
        and t.is_contiguous()
        for t in (p, *others)
    )


class Adam:
    """Adam over groups of parameters: ``groups`` as for ``torch.optim.Adam`` (dicts with
    ``params``, a list of leaf tensors, and ``lr``; other keys, e.g. ``name``, are kept),
    ``betas`` and ``eps`` the defaults of every group. The subset of ``torch.optim.Adam``'s
    interface the trainer uses: ``param_groups``, ``state`` (keyed by parameter),
    ``zero_grad``, ``step``, ``state_dict``, ``load_state_dict``."""

    def __init__(self, groups: list[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.param_groups: list[dict] = []
        for i, g in enumerate(groups):
            if "params" not in g or "lr" not in g:
                raise ValueError(f"Adam: group {i} needs 'params' and 'lr', got keys {sorted(g)}")
            self.param_groups.append({"betas": tuple(betas), "eps": float(eps), **g, "params": list(g["params"])})
        self.state: dict[Tensor, dict[str, Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if set_to_none:
                    p.grad = None
                elif p.grad is not None:
                    p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                st = self.state.get(p)
                if not st:
                    st = self.state[p] = {
                        "step": torch.tensor(0.0),
                        "exp_avg": torch.zeros_like(p),
                        "exp_avg_sq": torch.zeros_like(p),
                    }
                st["step"] += 1
                t = float(st["step"])
                step_size = group["lr"] / (1.0 - beta1**t)
                bc2_sqrt = math.sqrt(1.0 - beta2**t)
                g, m, v = p.grad, st["exp_avg"], st["exp_avg_sq"]
                if _compiled(p, m, v):
                    flat = lambda x: x.detach().reshape(-1).numpy()
                    _update(
                        flat(p),
                        flat(g.contiguous().to(p.dtype)),
                        flat(m),
                        flat(v),
                        step_size,
                        bc2_sqrt,
                        beta1,
                        beta2,
                        group["eps"],
                    )
                else:
                    m.lerp_(g, 1.0 - beta1)
                    v.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
                    p.addcdiv_(m, (v.sqrt() / bc2_sqrt).add_(group["eps"]), value=-step_size)

    def state_dict(self) -> dict:
        """``{"state": {index: per-parameter state}, "param_groups": [group with "params":
        [indices]]}``, parameters numbered in group order, as ``torch.optim`` numbers them.
        The tensors are this optimizer's own, not copies."""
        index: dict[Tensor, int] = {}
        groups = []
        for group in self.param_groups:
            ids = [index.setdefault(p, len(index)) for p in group["params"]]
            groups.append({**_UNSUPPORTED, **{k: v for k, v in group.items() if k != "params"}, "params": ids})
        return {"state": {index[p]: dict(st) for p, st in self.state.items() if p in index}, "param_groups": groups}

    def load_state_dict(self, state: dict) -> None:
        """Load a ``state_dict`` of this class or of ``torch.optim.Adam`` over the same
        groups of parameters (shapes checked); the groups' ``lr``, ``betas`` and ``eps``
        come from it."""
        saved = state.get("param_groups") if isinstance(state, dict) else None
        if not isinstance(saved, list) or "state" not in state:
            raise ValueError("optimizer state: expected a dict with 'state' and 'param_groups' (an Adam state_dict)")
        if len(saved) != len(self.param_groups):
            raise ValueError(
                f"optimizer state: {len(saved)} parameter groups, this optimizer has {len(self.param_groups)}"
            )
        params: dict[int, Tensor] = {}
        for group, sg in zip(self.param_groups, saved):
            name = group.get("name", "?")
            if len(sg["params"]) != len(group["params"]):
                raise ValueError(
                    f"optimizer state: group {name!r} has {len(sg['params'])} parameters, this optimizer "
                    f"{len(group['params'])}"
                )
            for key, plain in _UNSUPPORTED.items():
                if sg.get(key, plain) != plain:
                    raise ValueError(
                        f"optimizer state: group {name!r} has {key}={sg[key]!r}; this Adam supports only "
                        f"{key}={plain!r}"
                    )
            params.update(zip(sg["params"], group["params"]))
        new_state: dict[Tensor, dict[str, Tensor]] = {}
        for i, st in state["state"].items():
            if i not in params:
                raise ValueError(f"optimizer state: state for parameter {i}, which no group holds")
            p = params[i]
            for key in ("exp_avg", "exp_avg_sq"):
                if tuple(st[key].shape) != tuple(p.shape):
                    raise ValueError(
                        f"optimizer state: parameter {i}'s {key} has shape {tuple(st[key].shape)}, the parameter "
                        f"{tuple(p.shape)}"
                    )
            new_state[p] = {
                "step": torch.as_tensor(st["step"], dtype=torch.float32).clone(),
                "exp_avg": st["exp_avg"].to(p).clone(),
                "exp_avg_sq": st["exp_avg_sq"].to(p).clone(),
            }
        for group, sg in zip(self.param_groups, saved):
            group["lr"] = float(sg["lr"])
            group["betas"] = tuple(float(b) for b in sg.get("betas", group["betas"]))
            group["eps"] = float(sg.get("eps", group["eps"]))
        self.state = new_state
