"""How many of numba's threads a compiled kernel call gets: small work runs on the
calling thread.

With passive OpenMP waiting (``parallel.thread_env``: what keeps two threads from
collapsing beside a busy process) every parallel region first wakes its sleeping
threads; on the smallest models that is more than the second thread saves. Measured
(``python tools/perf/threads.py --per-gaussian``, four processes), forward+backward on two
threads against one: the projection 0.89x at 2k, 1.04-1.06x at 3k, 1.21-1.67x at 5k; SH
0.67-0.69x at 3k, 0.88-1.32x at 5k, 1.13x at 7.5k. Before each kernel had parallel
regions only for its loops (its np.zeros had regions of their own), SH at 5k took 0.34 ms
on one thread and 0.69 ms on two, and the threshold was 10k.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba

MIN_PARALLEL_GAUSSIANS = 5_000  # per-Gaussian kernels (projection, SH) below this: one thread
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
