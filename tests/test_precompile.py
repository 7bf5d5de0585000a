"""Compiling the kernels ahead of a first run, in parallel processes (``precompile``)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from air_embodied import precompile
from air_embodied.precompile import Part, split


def _noop() -> None:
    pass


def test_split_puts_each_part_once_onto_the_least_loaded_process():
    parts = tuple(Part(n, _noop, s) for n, s in (("a", 4.0), ("b", 20.0), ("c", 10.0), ("d", 11.0), ("e", 6.0)))
    groups = split(parts, 2)
    names = [[p.name for p in g] for g in groups]
    assert names == [["b", "e"], ["d", "c", "a"]]  # 20 | 11; 10 -> 21; 6 -> 26; 4 -> 25
    assert [sum(p.seconds for p in g) for g in groups] == [26.0, 25.0]
    assert [[p.name for p in g] for g in split(parts, 1)] == [["b", "d", "c", "e", "a"]]
    assert sorted(len(g) for g in split(parts, 9)) == [1] * 5  # no empty process


def _broken() -> None:
    raise RuntimeError("a kernel that does not compile")


def test_a_part_that_fails_is_reported_and_left_to_its_first_call(monkeypatch):
    """In a child (which does not know the part: exit 2) and in this process alike,
    precompile says which part failed and why, and returns."""
    monkeypatch.setattr(precompile, "PARTS", (Part("here", _broken, 2.0), Part("no-such-part", _noop, 1.0)))
    said: list[str] = []
    precompile.precompile(2, log=said.append)
    assert len(said) == 2
    assert "here failed (RuntimeError: a kernel that does not compile)" in said[0] and "first call" in said[0]
    assert "no-such-part failed" in said[1] and "exit 2" in said[1] and "first call" in said[1]
    assert "unknown precompile parts ['no-such-part']" in said[1]


def test_each_compiled_part_is_reported_as_it_finishes(monkeypatch):
    """A part compiled here and one compiled in a child each give one progress line, with
    the count of parts done; the failures' log stays empty."""
    monkeypatch.setattr(precompile, "PARTS", (Part("here", _noop, 2.0), Part("losses", precompile._losses, 1.0)))
    said: list[str] = []
    lines: list[str] = []
    precompile.precompile(2, log=said.append, progress=lines.append)
    assert said == []
    assert len(lines) == 2, lines
    assert {line.split()[1] for line in lines} == {"here", "losses"}
    assert "(1/2 parts" in lines[0] and "(2/2 parts" in lines[1]


_EPISODES_AFTER_PRECOMPILE = r"""
import json, sys
from numba.core.registry import CPUDispatcher
from air_embodied import precompile

def signatures():
    found = {}
    for name, mod in list(sys.modules.items()):
        if name.startswith("air_embodied"):
            for v in vars(mod).values():
                if isinstance(v, CPUDispatcher):
                    found[v.py_func.__module__ + "." + v.py_func.__qualname__] = {str(s) for s in v.signatures}
    return found

precompile.run_parts([p.name for p in precompile.PARTS])
before = signatures()
from air_embodied.episode import EpisodeConfig, run_episode
for planner in ("fisherrf", "uniform-knock"):
    cfg = EpisodeConfig(object="tall_box", planner=planner, views=6, seed=0, profile="smoke")
    run_episode(cfg, sys.argv[1] + "/" + planner, progress=False, log=lambda *a: None)
after = signatures()
new = {k: sorted(v - before.get(k, set())) for k, v in after.items() if v - before.get(k, set())}
print(json.dumps({"compiled_before": sum(bool(v) for v in before.values()), "new": new}))
"""


@pytest.mark.slow
def test_episodes_after_precompile_compile_no_kernel_of_their_own(tmp_path):
    """Every kernel signature that training, evaluation, the Fisher planner and a
    manipulation episode use is one that precompile's parts compiled: after the parts, in
    a fresh process, two smoke episodes add no signature to any dispatcher. (Were one
    missing, a first run would compile it in the middle of the episode, on one core.)"""
    r = subprocess.run(
        [sys.executable, "-c", _EPISODES_AFTER_PRECOMPILE, str(tmp_path)], capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["compiled_before"] >= 15  # the parts reached the top-level kernels
    assert out["new"] == {}
