"""How many of numba's threads a compiled kernel call gets: small work runs on the
calling thread.

With passive OpenMP waiting (``parallel.thread_env``: what keeps two threads from
collapsing beside a busy process) every parallel region first wakes its sleeping
threads, ~0.1-0.2 ms here; on the few thousand Gaussians of an episode's model that is
more than the second thread saves. Measured (BENCHMARKS.md, "Training's own overhead"):
SH forward+backward at 5k Gaussians 0.34 ms on one thread, 0.69 ms on two; at 30k 6.3 and
4.1 ms; the projection's forward and backward cross over between 5k and 30k alike.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba

MIN_PARALLEL_GAUSSIANS = 10_000  # per-Gaussian kernels (projection, SH) below this: one thread
MIN_PARALLEL_PIXELS = 128 * 128 * 3  # image kernels (SSIM) below this many pixel-channels: one thread


@contextmanager
def serial_below(items: int, minimum: int) -> Iterator[None]:
    """Within the block, numba's kernels run on the calling thread when ``items`` <
    ``minimum``; otherwise on the threads ``numba.set_num_threads`` allows."""
    n = numba.get_num_threads()
    if items >= minimum or n == 1:
        yield
        return
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(n)
