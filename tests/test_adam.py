"""The trainer's Adam (splat/adam.py) against torch.optim.Adam, by hand, through its state
dict, and the reason it exists: training never imports torch._dynamo."""

from __future__ import annotations

import copy
import os
import subprocess
import sys

import pytest
import torch

from air_embodied.splat import adam as A

HERE = os.path.dirname(os.path.abspath(__file__))


def _params(seed: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return [
        torch.randn(40, 3, generator=g, dtype=dtype).requires_grad_(True),
        torch.randn(40, 15, 3, generator=g, dtype=dtype).requires_grad_(True),
        torch.randn(40, generator=g, dtype=dtype).requires_grad_(True),
    ]


def _rel(a, b) -> float:
    return float((a.detach() - b.detach()).abs().max() / b.detach().abs().max())


def _groups(params, lrs=(1e-2, 3e-3, 5e-2)):
    return [{"params": [p], "lr": lr, "name": f"p{i}"} for i, (p, lr) in enumerate(zip(params, lrs))]


def _steps(opt, params, steps: int, seed: int, skip=()):
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        for i, p in enumerate(params):
            grad = torch.randn(p.shape, generator=g, dtype=p.dtype) * 10.0 ** (i - 1)
            if i not in skip:
                p.grad = grad
        opt.step()


@pytest.mark.slow
@pytest.mark.parametrize("path", ["compiled", "torch ops"])
@pytest.mark.parametrize("eps", [1e-15, 1e-8])
def test_adam_follows_torch_optim_adam(path, eps, monkeypatch):
    if path == "torch ops":  # the path CUDA tensors take, here on CPU
        monkeypatch.setattr(A, "_compiled", lambda *t: False)
    ours, ref = _params(0), _params(0)
    o = A.Adam(_groups(ours), eps=eps)
    r = torch.optim.Adam(_groups(ref), eps=eps)
    _steps(o, ours, 30, seed=1, skip=(2,))
    _steps(r, ref, 30, seed=1, skip=(2,))
    # float32 rounding apart (the order of the operations differs): within a few ulps of
    # each tensor's largest entry
    for p, q in zip(ours, ref):
        assert _rel(p, q) < 1e-6
    for p, q in zip(ours[:2], ref[:2]):
        for key in ("exp_avg", "exp_avg_sq"):
            assert _rel(o.state[p][key], r.state[q][key]) < 1e-6
        assert float(o.state[p]["step"]) == float(r.state[q]["step"]) == 30
    # a parameter that never had a gradient has no state and did not move
    assert ours[2] not in o.state and torch.equal(ours[2].detach(), _params(0)[2])


def test_adam_first_step_by_hand():
    # t = 1: m = (1 - b1) g, v = (1 - b2) g^2, so the bias-corrected step is lr g / (|g| + eps)
    p = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64, requires_grad=True)
    opt = A.Adam([{"params": [p], "lr": 0.1}], eps=0.25)
    p.grad = torch.tensor([0.5, -1.0, 0.0], dtype=torch.float64)
    opt.step()
    assert torch.allclose(
        p.detach(),
        torch.tensor([1.0 - 0.1 * 0.5 / 0.75, -2.0 + 0.1 * 1.0 / 1.25, 0.5], dtype=torch.float64),
        rtol=0,
        atol=1e-15,
    )
    st = opt.state[p]
    assert torch.allclose(st["exp_avg"], torch.tensor([0.05, -0.1, 0.0], dtype=torch.float64), atol=1e-15)
    assert torch.allclose(st["exp_avg_sq"], torch.tensor([0.25e-3, 1e-3, 0.0], dtype=torch.float64), atol=1e-15)


def test_adam_state_dict_resumes_exactly_and_loads_torch_s():
    # ours -> ours: a resumed run is bit for bit the uninterrupted one
    a = _params(2)
    oa = A.Adam(_groups(a), eps=1e-15)
    _steps(oa, a, 12, seed=3)
    saved_p = [p.detach().clone() for p in a]
    saved = oa.state_dict()
    assert sorted(saved["state"]) == [0, 1, 2] and saved["param_groups"][1]["params"] == [1]
    saved = copy.deepcopy(saved)
    _steps(oa, a, 8, seed=4)
    b = [p.clone().requires_grad_(True) for p in saved_p]
    ob = A.Adam(_groups(b, lrs=(9.0, 9.0, 9.0)), eps=1.0)  # lr and eps come from the state
    ob.load_state_dict(saved)
    _steps(ob, b, 8, seed=4)
    for p, q in zip(a, b):
        assert torch.equal(p, q)
    # torch's -> ours: continues as torch's own Adam does
    c, d = _params(5), _params(5)
    oc = torch.optim.Adam(_groups(c), eps=1e-15, fused=True)
    _steps(oc, c, 10, seed=6)
    with torch.no_grad():
        for p, q in zip(d, c):
            p.copy_(q)
    od = A.Adam(_groups(d), eps=1e-15)
    od.load_state_dict(copy.deepcopy(oc.state_dict()))
    _steps(oc, c, 10, seed=7)
    _steps(od, d, 10, seed=7)
    for p, q in zip(c, d):
        assert _rel(p, q) < 1e-6


def test_adam_rejects_a_state_it_cannot_continue():
    p = _params(0)
    opt = A.Adam(_groups(p))
    _steps(opt, p, 2, seed=0)
    good = opt.state_dict()
    bad = {**good, "param_groups": [dict(good["param_groups"][0], weight_decay=0.01), *good["param_groups"][1:]]}
    with pytest.raises(ValueError, match="group 'p0' has weight_decay=0.01"):
        A.Adam(_groups(_params(0))).load_state_dict(bad)
    with pytest.raises(ValueError, match="2 parameter groups, this optimizer has 3"):
        A.Adam(_groups(_params(0))).load_state_dict({**good, "param_groups": good["param_groups"][:2]})
    other = _params(0)
    other[1] = torch.zeros(41, 15, 3, requires_grad=True)
    with pytest.raises(ValueError, match=r"parameter 1's exp_avg has shape \(40, 15, 3\), the parameter \(41, 15, 3\)"):
        A.Adam(_groups(other)).load_state_dict(good)
    with pytest.raises(ValueError, match="needs 'params' and 'lr'"):
        A.Adam([{"params": p[:1]}])


@pytest.mark.slow
def test_training_never_imports_torch_dynamo():
    # why the trainer has its own Adam: torch.optim's first call imports torch._dynamo
    code = (
        f"import sys; sys.path.insert(0, {HERE!r});"
        "from helpers import perturbed, render_views, ring_cameras, sphere_scene;"
        "from air_embodied.splat.trainer import Trainer;"
        "gt = sphere_scene(300); tr = Trainer(perturbed(gt)); tr.add_views(render_views(gt, ring_cameras(4), 32, 32));"
        "tr.train(3); tr.load_state_dict(tr.state_dict()); tr.train(1);"
        "print(sorted(m for m in ('torch._dynamo', 'sympy') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "NUMBA_NUM_THREADS": "1"},
    )
    assert out.stdout.split("\n")[-2] == "[]", out.stdout
