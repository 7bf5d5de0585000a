"""Which code produced a result, and the bench's refusal to read back another code's episodes."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import pytest

from air_embodied.bench import BenchConfig, jobs_of, other_code, run_bench
from air_embodied.episode.loop import Episode
from air_embodied.provenance import code_version, same_code, source_digest


def test_the_source_digest_follows_the_files(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "prompts").mkdir()
    (tmp_path / "prompts" / "p.md").write_text("look\n")
    first = source_digest(tmp_path)
    source_digest.cache_clear()
    (tmp_path / "__pycache__").mkdir()
    (tmp_path / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"\0junk")
    (tmp_path / "notes.bin").write_bytes(b"not source")
    assert source_digest(tmp_path) == first  # caches and non-source files do not count
    source_digest.cache_clear()
    (tmp_path / "prompts" / "p.md").write_text("look closer\n")
    assert source_digest(tmp_path) != first
    source_digest.cache_clear()
    (tmp_path / "prompts" / "p.md").write_text("look\n")
    (tmp_path / "prompts" / "p.md").rename(tmp_path / "p.md")  # same bytes, another path
    assert source_digest(tmp_path) != first


def test_same_code_compares_package_and_source_only():
    now = code_version()
    assert len(now["source"]) == 16 and now["package"]
    assert same_code(now)
    assert same_code({**now, "torch": "0.0"})  # the dependencies are for the reader
    assert not same_code({**now, "source": "0" * 16})
    assert not same_code(None) and not same_code({})


def _finished(job, code):
    """A finished episode of ``job`` on disk, as run by ``code`` (None: unrecorded)."""
    out = Path(job.out)
    out.mkdir(parents=True)
    (out / "config.json").write_text(json.dumps(job.config))
    metrics = {
        "object": job.config["object"],
        "planner": job.config["planner"],
        "seed": job.config["seed"],
        "psnr": 25.0,
        "fscore_tau": 0.005,
        "curve": [{"n_views": 4, "psnr": 24.0}, {"n_views": 5, "psnr": 25.0}],
    }
    if code is not None:
        metrics["code"] = code
    (out / "metrics.json").write_text(json.dumps(metrics))


def test_the_bench_reads_back_only_what_this_code_ran(tmp_path):
    cfg = BenchConfig(objects=["tall_box"], planners=["uniform"], seeds=[0, 1], views=5, profile="smoke")
    a, b = jobs_of(cfg, tmp_path)
    _finished(a, code_version())
    _finished(b, {**code_version(), "source": "0123456789abcdef"})
    assert other_code([a, b]) == {b.out: "0123456789abcdef"}
    with pytest.raises(
        ValueError, match=r"1 of the 2 episodes .*seed1 \(source 0123456789abcdef\).*--reuse-other-code"
    ):
        run_bench(cfg, tmp_path)
    results = run_bench(BenchConfig(**{**asdict(cfg), "reuse_other_code": True}), tmp_path)
    assert [r["seed"] for r in results] == [0, 1]  # both read back, none run
    assert json.loads((tmp_path / "bench.json").read_text())["reused_other_code"] == {b.out: "0123456789abcdef"}


def test_an_episode_from_before_the_record_is_other_code(tmp_path):
    cfg = BenchConfig(objects=["tall_box"], planners=["uniform"], seeds=[0], views=5, profile="smoke")
    (job,) = jobs_of(cfg, tmp_path)
    _finished(job, None)
    assert other_code([job]) == {job.out: "unrecorded"}


def test_a_resumed_episode_records_the_code_that_started_it(tmp_path):
    said = []
    ep = SimpleNamespace(out=tmp_path, log=said.append)
    assert Episode._record_code(ep) is None  # a new run: code.json written
    assert same_code(json.loads((tmp_path / "code.json").read_text()))
    assert Episode._record_code(ep) is None and not said  # resumed by the same code
    old = {**code_version(), "source": "fedcba9876543210"}
    (tmp_path / "code.json").write_text(json.dumps(old))
    assert Episode._record_code(ep) == old
    assert "started by other code (source fedcba9876543210" in said[0]
