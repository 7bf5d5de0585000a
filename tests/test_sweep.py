"""Benchmarks run in parallel: local worker processes with explicit thread counts, and a
real local Ray cluster that survives a worker killed mid-episode."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import assert_same_run


def _threads_seen(folder: str) -> dict:
    """The job's threads and process; it waits (up to 60 s) until jobs have started in two
    processes, so that the bench's own process and its spawned worker each take one."""
    import numba
    import torch

    Path(folder, str(os.getpid())).touch()
    deadline = time.time() + 60
    while len(os.listdir(folder)) < 2 and time.time() < deadline:
        time.sleep(0.05)
    return {
        "numba": numba.get_num_threads(),
        "torch": torch.get_num_threads(),
        "omp_wait": os.environ.get("OMP_WAIT_POLICY"),
        "pid": os.getpid(),
    }


def _fails_on_one(arg: int) -> int:
    if arg == 1:
        raise ValueError("job one is broken")
    return arg * 10


@pytest.mark.slow
def test_local_workers_share_the_cores_and_a_failure_stops_nothing(tmp_path, two_numba_threads):
    import numba
    import torch

    from air_embodied.parallel import run_local

    before = numba.get_num_threads(), torch.get_num_threads()
    seen = [p for _, ok, p in run_local(_threads_seen, [str(tmp_path)] * 4, workers=2) if ok]
    lanes = {int(p) for p in os.listdir(tmp_path)}
    # this process and one spawned worker
    assert len(seen) == 4 and {s["pid"] for s in seen} == lanes and len(lanes) == 2 and os.getpid() in lanes
    assert all(s["numba"] == 1 and s["torch"] == 1 for s in seen), seen  # 2 cores / 2 workers
    # set before the worker imported torch
    assert all(s["omp_wait"] == "PASSIVE" for s in seen if s["pid"] != os.getpid()), seen
    assert (numba.get_num_threads(), torch.get_num_threads()) == before  # the bench's own threads, as they were
    one = tmp_path / "one"
    one.mkdir()
    (one / "peer").touch()  # one process: nothing to wait for
    # torch: parallel.TORCH_THREADS
    assert {(s["numba"], s["torch"]) for _, _, s in run_local(_threads_seen, [str(one)], workers=1, threads=2)} == {
        (2, 1)
    }
    got = {i: (ok, p) for i, ok, p in run_local(_fails_on_one, [0, 1, 2], workers=2, threads=1)}
    assert got[0] == (True, 0) and got[2] == (True, 20)
    assert got[1][0] is False and "job one is broken" in got[1][1]
    runs = run_local(_fails_on_one, [0, 2, 3, 4, 5], workers=2, threads=1)
    first = next(runs)
    runs.close()  # a caller that stops reading (Ctrl-C) ends the pool; nothing hangs
    assert first[1] and (numba.get_num_threads(), torch.get_num_threads()) == before


@pytest.mark.slow
def test_bench_reports_failed_episodes_and_keeps_the_rest(tmp_path):
    from air_embodied.bench import BenchConfig, BenchError, run_bench

    with pytest.raises(BenchError, match=r"1 of 2 episodes failed.*no_such_object"):
        run_bench(
            BenchConfig(objects=["tall_box", "no_such_object"], planners=["uniform"], views=5, profile="smoke"),
            tmp_path,
        )
    record = json.loads((tmp_path / "bench.json").read_text())
    assert list(record["failed"]) == [str(tmp_path / "no_such_object" / "uniform" / "seed0")]
    assert record["execution"]["runner"] == "local" and record["execution"]["threads_per_episode"] >= 1
    assert (tmp_path / "tall_box" / "uniform" / "seed0" / "metrics.json").exists()
    assert "| tall_box | uniform |" in (tmp_path / "results.md").read_text()


def _running_episode_tasks() -> list[int]:
    """PIDs of Ray workers executing a bench task (Ray titles them ray::<function>)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "cmdline").read_bytes().startswith(b"ray::_local_job"):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


@pytest.fixture
def ray_head(tmp_path_factory):
    """A real Ray head node on 127.0.0.1 (2 CPUs, token authentication); yields its
    address and the environment a driver needs, and stops it."""
    pytest.importorskip("ray", reason="the ray tests need Ray: pip install -e '.[ray]'")
    exe = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    if exe is None:
        pytest.skip("the ray tests need the `ray` command (pip install -e '.[ray]')")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    start = [
        exe,
        "start",
        "--head",
        "--node-ip-address=127.0.0.1",
        f"--port={port}",
        "--num-cpus=2",
        "--include-dashboard=false",
        "--disable-usage-stats",
    ]
    subprocess.run(start, env=env, check=True, capture_output=True, timeout=120)
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([exe, "stop", "--force"], env=env, capture_output=True, timeout=120)


@pytest.mark.slow
@pytest.mark.ray
def test_ray_sweep_survives_a_killed_worker_and_matches_a_local_run(tmp_path, ray_head):
    address, env = ray_head
    sweep = [
        "--objects",
        "tall_box",
        "--planners",
        "uniform",
        "random",
        "--seeds",
        "0",
        "1",
        "--views",
        "6",
        "--profile",
        "smoke",
    ]
    cli = [sys.executable, "-m", "air_embodied.cli", "bench", *sweep]
    local = subprocess.run(
        [*cli, "--threads", "1", "--out", str(tmp_path / "local")], env=env, capture_output=True, text=True, timeout=900
    )
    assert local.returncode == 0, local.stderr[-3000:]
    proc = subprocess.Popen(
        [*cli, "--ray", address, "--out", str(tmp_path / "ray")],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    killed = None
    deadline = time.monotonic() + 600
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        # mid-episode: an episode has journaled a capture and is not finished
        started = [
            d
            for d in (tmp_path / "ray").glob("tall_box/*/seed*")
            if list(d.glob("journal/*capture*")) and not (d / "metrics.json").exists()
        ]
        pids = _running_episode_tasks()
        if started and pids:
            os.kill(pids[0], signal.SIGKILL)
            killed = pids[0]
        time.sleep(0.05)
    out, _ = proc.communicate(timeout=900)
    assert killed is not None, "no episode task was caught running"
    assert proc.returncode == 0, out[-3000:]
    record = json.loads((tmp_path / "ray" / "bench.json").read_text())
    assert record["failed"] == {} and record["execution"]["runner"] == "ray"
    for planner in ("uniform", "random"):
        for seed in (0, 1):
            a, b = (tmp_path / run / "tall_box" / planner / f"seed{seed}" for run in ("local", "ray"))
            assert_same_run(
                json.loads((a / "metrics.json").read_text()), json.loads((b / "metrics.json").read_text()), a, b
            )
    rows = lambda run: [line.split(",")[:3] for line in (tmp_path / run / "results.csv").read_text().splitlines()]
    assert rows("ray") == rows("local")  # the same table rows (objects, planners, counts)


def test_ray_without_a_cluster_is_a_clear_error(tmp_path):
    pytest.importorskip("ray", reason="the ray tests need Ray: pip install -e '.[ray]'")
    from air_embodied.cli import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert (
        main(
            [
                "bench",
                "--objects",
                "tall_box",
                "--planners",
                "uniform",
                "--views",
                "5",
                "--profile",
                "smoke",
                "--ray",
                f"127.0.0.1:{port}",
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )


@pytest.mark.slow
def test_local_workers_end_when_the_bench_process_is_killed(tmp_path):
    """`kill PID` of a bench reaches only its main process: its spawned workers notice and
    end instead of running on (they had gone on writing episodes nobody would gather)."""
    pids = tmp_path / "pids"
    script = (
        "import os, sys, time\n"
        "from air_embodied.parallel import run_local\n"
        "def job(path):\n"
        "    with open(path, 'a') as f: f.write(f'{os.getpid()}\\n')\n"
        "    time.sleep(120)\n"
        "if __name__ == '__main__':\n"
        f"    list(run_local(job, [{str(pids)!r}] * 2, workers=2, threads=1))\n"
    )
    (tmp_path / "bench_like.py").write_text(script)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1] / "src"), str(tmp_path)]),
    }
    parent = subprocess.Popen([sys.executable, str(tmp_path / "bench_like.py")], cwd=tmp_path, env=env)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
            time.sleep(0.5)
        lanes = [int(p) for p in pids.read_text().split()]
        workers = [p for p in lanes if p != parent.pid]  # the bench's own process runs a job too
        assert len(lanes) == 2 and len(workers) == 1, lanes
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.time() + 15
        alive = workers
        while alive and time.time() < deadline:
            time.sleep(0.5)
            alive = [
                p
                for p in alive
                if Path(f"/proc/{p}").exists() and "zombie" not in Path(f"/proc/{p}/status").read_text().lower()
            ]
        assert not alive, f"workers {alive} outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
