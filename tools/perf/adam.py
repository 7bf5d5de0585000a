"""The compiled Adam update with numba's two error models, side by side in one process.

    python tools/perf/adam.py [--n 45000] [--rounds 3]

``splat/adam.py`` compiles its update with ``error_model="numpy"``; numba's default
(``"python"``) checks every division for a zero divisor to raise ZeroDivisionError, and
that branch kept LLVM from vectorising the loop. Both versions run on the same inputs
(float32, n elements: 45k is the SH coefficients of 5k Gaussians at degree 1); prints the
medians of 200 calls per round, whether the results are the same bits, and whether the
compiled code holds packed (vector) square roots.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

import numba
import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=45_000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    from air_embodied.splat.adam import _update

    variants = {
        "python error model": numba.njit(error_model="python")(_update.py_func),
        "numpy error model (ours)": numba.njit(error_model="numpy")(_update.py_func),
    }

    def inputs():
        r = np.random.default_rng(1)
        return [r.standard_normal(args.n).astype(np.float32) for _ in range(2)] + [
            np.zeros(args.n, np.float32),
            np.abs(r.standard_normal(args.n)).astype(np.float32),
        ]

    results = {}
    for name, f in variants.items():
        a = inputs()
        f(*a, 1e-3, 0.5, 0.9, 0.999, 1e-15)
        results[name] = a
    same = all(np.array_equal(x, y) for x, y in zip(*results.values()))
    from air_embodied.timing import interleaved

    state = {name: inputs() for name in variants}
    calls = {name: (lambda f=f, a=state[name]: f(*a, 1e-3, 0.5, 0.9, 0.999, 1e-15)) for name, f in variants.items()}
    times: dict[str, list[float]] = {k: [] for k in variants}  # one median per round, in microseconds
    for _ in range(args.rounds):
        for k, v in interleaved(calls, 1, per_round=200, warmup=0).items():
            times[k].append(statistics.median(v) * 1e6)
    print(f"Adam update of {args.n} float32 parameters; same bits: {same}")
    for name, f in variants.items():
        asm = next(iter(f.inspect_asm().values()))
        print(
            f"  {name:26s} {statistics.median(times[name]):7.1f} us per call (rounds "
            f"{', '.join(f'{x:.1f}' for x in times[name])}); packed sqrt: {'vsqrtps' in asm}"
        )
    base, ours = (statistics.median(v) for v in times.values())
    print(f"  ratio {base / ours:.2f}x")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "src"))
    sys.exit(main())
