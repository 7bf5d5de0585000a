"""Side-by-side timing for the benchmark and profiling scripts (``benchmarks/``,
``tools/perf/``): alternating rounds, so that a drift in the machine's speed (another
process, the CPU's clock) hits every variant alike, and the records written as JSON."""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path


def interleaved(
    fns: dict[str, Callable[[], object]], rounds: int, per_round: int = 1, warmup: int = 1
) -> dict[str, list[float]]:
    """Seconds per call of each callable: every round runs each callable in turn, first
    ``warmup`` untimed calls, then ``per_round`` timed ones. name -> [rounds * per_round] s."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            for _ in range(warmup):
                fn()
            for _ in range(per_round):
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
    return times


def medians(times: dict[str, list[float]]) -> dict[str, float]:
    """name -> the median of its times."""
    return {k: statistics.median(v) for k, v in times.items()}


def write_json(path: str | Path | None, records, indent: int = 1) -> None:
    """Write ``records`` to ``path`` as JSON (nothing when ``path`` is None or empty) and
    say where."""
    if not path:
        return
    Path(path).write_text(json.dumps(records, indent=indent))
    print(f"wrote {path}")


def median_times(
    fns: dict[str, Callable[[], object]], rounds: int, per_round: int = 1, warmup: int = 1
) -> dict[str, float]:
    """name -> median seconds per call, timed as ``interleaved``."""
    return medians(interleaved(fns, rounds, per_round, warmup))
