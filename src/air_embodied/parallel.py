"""Running independent jobs (benchmark episodes) in parallel: local processes or Ray tasks.

Both runners take a picklable function and a list of arguments and yield
``(index, ok, payload)`` as jobs finish: ``payload`` is the function's result, or the
error's text when ``ok`` is False. A failed job never stops the others.

Threads: every job runs with an explicit thread count for numba's pool and one thread in
torch's (``set_threads``), so that K parallel jobs on C cores use C threads in all, not K x C.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing as mp
import os
import queue
import socket
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from typing import Any

import numba
import numpy as np

RAY_RETRIES = 3  # a job whose worker process or node dies is run again (and resumes) this often


def cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def threads_per_job(workers: int, threads: int = 0) -> int:
    """``threads`` if given, else this process's cores shared among ``workers`` (at least 1)."""
    if threads < 0 or workers < 1:
        raise ValueError(
            f"workers must be >= 1 and threads >= 0 (0 = cores / workers), got workers={workers}, threads={threads}"
        )
    return threads or max(1, cores() // workers)


TORCH_THREADS = 1  # torch's intra-op pool in a job, whatever its cores (``set_threads``)


def set_threads(n: int, torch_threads: int = TORCH_THREADS) -> dict:
    """Use ``n`` threads in numba's pool (the compiled kernels) and ``torch_threads`` in
    torch's intra-op pool in this process; returns what is in effect (numba's pool cannot
    grow past its size at import, ``NUMBA_NUM_THREADS``).

    Torch gets one thread by default: in training its ops are small (the losses, Adam, the
    autograd graph of SH and features on [N] tensors and 128^2 images), and with passive
    OpenMP waiting (``thread_env``) each parallel op pays for waking a sleeping thread.
    Measured (the commit that set it): a second torch thread made a
    default episode 1.5x slower and training slower at every size tried."""
    import torch

    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    torch.set_num_threads(max(1, min(torch_threads, n)))
    return {"threads": n, "numba_threads": numba.get_num_threads(), "torch_threads": torch.get_num_threads()}


@numba.njit(parallel=True, cache=True)
def _touch(a):
    for i in numba.prange(a.shape[0]):
        a[i] += 1.0


def threading_layer() -> str:
    """The threading layer numba's parallel kernels use in this process (``omp``,
    ``tbb`` or ``workqueue``; fixed at the first parallel call, made here if needed)."""
    try:
        return numba.threading_layer()
    except ValueError:  # no parallel kernel has run yet
        _touch(np.zeros(2))
        return numba.threading_layer()


def thread_env(n: int) -> dict[str, str]:
    """Environment for a child process that runs with ``n`` threads, set before its
    imports: OpenMP's team size (torch, and numba's omp layer) and a passive OpenMP wait
    policy. Spinning OpenMP threads collapse when another process takes a core
    (tools/perf/threads.py: 2 threads beside a busy process ran 2.4x slower than 1 thread,
    passive waiting removed the cliff)."""
    return {"OMP_NUM_THREADS": str(n), "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}


def _guarded(fn: Callable[[Any], Any], arg: Any) -> tuple[bool, Any]:
    try:
        return True, fn(arg)
    except Exception:  # a job's failure is reported with the others, never lost
        return False, traceback.format_exc()


def _local_job(packed: tuple) -> tuple[int, bool, Any]:
    fn, i, arg, threads = packed
    set_threads(threads)
    return (i, *_guarded(fn, arg))


PARENT_POLL_S = 1.0  # how often a worker process checks that the process that started it is alive


def _exit_with_parent(parent: int) -> None:
    """Pool initializer: end this worker soon after its parent dies. A pool's workers
    outlive a parent that is killed (``kill PID``, not Ctrl-C, which reaches the whole
    process group) and would go on writing episodes into run directories nobody reads;
    what an episode had captured is in its journal, and a rerun resumes it."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def run_local(
    fn: Callable[[Any], Any], args: list, workers: int = 1, threads: int = 0
) -> Iterator[tuple[int, bool, Any]]:
    """Jobs, ``workers`` at a time, each with ``threads`` threads (default: cores /
    workers); in order of completion. This process runs jobs itself, beside workers - 1
    spawned processes that take the next job as they finish one (none for ``workers`` =
    1). A spawned worker first pays ~3 s of CPU for its imports and more to load the
    compiled kernels; sparing one of them brought K = 2 level with K = 1 for short
    episodes beside a busy process (docs/sweeps.md).
    A worker's result that comes in while this process runs a job is yielded after that
    job. Spawned workers end within ``PARENT_POLL_S`` of this process's death."""
    n = threads_per_job(workers, threads)
    todo = collections.deque((fn, i, a, n) for i, a in enumerate(args))
    spawned = min(workers, len(todo)) - 1
    with _threads_kept():
        if spawned < 1:  # OpenMP read its environment when torch was imported (cli sets the wait policy first)
            yield from map(_local_job, todo)
        else:
            yield from _with_spawned(todo, spawned, n)


@contextlib.contextmanager
def _threads_kept() -> Iterator[None]:
    """This process's numba and torch thread counts, as they were, after the block."""
    import torch

    saved = numba.get_num_threads(), torch.get_num_threads()
    try:
        yield
    finally:
        numba.set_num_threads(saved[0])
        torch.set_num_threads(saved[1])


def _with_spawned(todo: collections.deque, spawned: int, n: int) -> Iterator[tuple[int, bool, Any]]:
    """``run_local``'s jobs ``todo`` in this process and in ``spawned`` worker processes."""
    env = thread_env(n)
    # spawn: a fresh interpreter per worker (no forked numba / OpenMP / EGL state); the
    # environment is in place before the worker imports torch
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    lock = threading.Lock()
    finished: queue.SimpleQueue = queue.SimpleQueue()

    def take() -> tuple | None:
        with lock:
            return todo.popleft() if todo else None

    try:
        with mp.get_context("spawn").Pool(spawned, initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:

            def submit() -> None:  # also from the pool's result thread, as a worker frees up
                job = take()
                if job is None:
                    return
                i = job[1]
                try:
                    pool.apply_async(
                        _local_job,
                        (job,),
                        callback=done,
                        error_callback=lambda e: done((i, False, "".join(traceback.format_exception(e)))),
                    )
                except ValueError:  # the pool is closing: the caller stopped reading (Ctrl-C)
                    pass

            def done(result: tuple) -> None:
                finished.put(result)
                submit()

            left = len(todo)
            for _ in range(spawned):
                submit()
            while left:
                job = None if not finished.empty() else take()
                left -= 1
                yield finished.get() if job is None else _local_job(job)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def ray_available() -> str | None:
    """None if Ray can be used, else why not."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return "Ray is not installed: pip install -e '.[ray]'"
    return None


def _reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast when nothing listens at ``host:port`` (ray.init would retry for minutes)."""
    if address in ("auto", "local") or address.startswith("ray://"):
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(
            f"--ray {address!r}: give host:port (the head's GCS port, 6379 unless `ray start --port` said otherwise) "
            "or auto"
        )
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise RuntimeError(
            f"--ray {address}: nothing answers there ({e}); start the head with `ray start --head --port {port}` "
            "(docs/sweeps.md)"
        ) from e


def run_ray(
    fn: Callable[[Any], Any], args: list, address: str, cpus_per_job: int = 1, env: dict[str, str] | None = None
) -> Iterator[tuple[int, bool, Any]]:
    """Each job as a Ray task on the cluster at ``address`` (``auto``: the one this machine
    belongs to) with ``cpus_per_job`` CPUs and as many numba threads; in order of completion.

    A task whose worker process or node dies is retried (``RAY_RETRIES`` times); an
    exception raised by ``fn`` is not (it would fail again), it is reported. ``env`` is
    set in every worker (e.g. ``MENAGERIE_ROOT``)."""
    why = ray_available()
    if why:
        raise RuntimeError(f"--ray: {why}")
    import ray

    if cpus_per_job < 1:
        raise ValueError(f"--cpus-per-episode must be >= 1, got {cpus_per_job}")
    _reachable(address)
    env = {**(env or {}), **thread_env(cpus_per_job)}
    try:
        ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=False)
    except ConnectionError as e:
        raise RuntimeError(
            f"--ray {address}: could not connect to a Ray cluster there ({e}); start one with `ray start --head` "
            "(docs/sweeps.md)"
        ) from e
    total = ray.cluster_resources().get("CPU", 0)
    if total < cpus_per_job:
        ray.shutdown()
        raise RuntimeError(
            f"--ray {address}: the cluster has {total:g} CPUs, fewer than --cpus-per-episode {cpus_per_job}; no "
            "episode could be scheduled"
        )
    return _ray_results(ray, fn, args, cpus_per_job)


def _ray_results(ray, fn: Callable[[Any], Any], args: list, cpus_per_job: int) -> Iterator[tuple[int, bool, Any]]:
    try:
        task = ray.remote(num_cpus=cpus_per_job, max_retries=RAY_RETRIES, retry_exceptions=False)(_local_job)
        pending = {task.remote((fn, i, a, cpus_per_job)): i for i, a in enumerate(args)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i = pending.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as e:  # the task's retries are spent (its worker or node kept dying)
                    yield i, False, f"Ray task failed after {RAY_RETRIES} retries: {e}"
    finally:
        ray.shutdown()
