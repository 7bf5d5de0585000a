"""The compositing kernels against a C++ port of the same walk, one thread, side by side.

    python tools/perf/native.py [--scene raster|sphere] [--rounds 10] [--cxx g++]

The kernels stay in numba while they are within 1.3x of C++, because numba needs no
compiler at install (docs/splat.md). This measures it:
``native/kernels.cpp`` is the forward (recording its pairs, as training calls it) and the
backward (with the per-Gaussian reduction) of ``splat/kernel.py``, ported line by line to
C++, compiled here with ``--cxx -O3 -march=native -ffast-math`` into a temporary folder and
called through ctypes on the inputs that ``kernels.py`` captures for ``--scene`` (16 px
tiles, float32, at most 24 channels). It checks that both give the same outputs, then
times both in alternating blocks of 9 calls on one numba thread and prints the medians and
numba's time over C++'s. It exits with 1 when the outputs differ (the port must follow
every change to the kernels).
"""

from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
BACKWARD_RTOL = 1e-5  # the backward's float32 sums differ in order from numba's


def build(cxx: str) -> ctypes.CDLL:
    """native/kernels.cpp compiled with ``cxx`` into a temporary shared library, loaded."""
    if shutil.which(cxx) is None:
        sys.exit(f"--cxx {cxx}: no such compiler on PATH; install one (apt-get install g++) or name yours")
    folder = tempfile.mkdtemp(prefix="native-")
    obj, lib = os.path.join(folder, "kernels.o"), os.path.join(folder, "kernels.so")
    # compiled with -ffast-math but linked without it: linked with it, g++ adds crtfastmath.o,
    # whose constructor sets flush-to-zero for the whole process when the library loads
    # (it crashed scipy's cKDTree in a later test of the same process)
    for cmd in (
        [
            cxx,
            "-O3",
            "-march=native",
            "-ffast-math",
            "-fno-finite-math-only",
            "-fPIC",
            "-c",
            "-o",
            obj,
            os.path.join(HERE, "native", "kernels.cpp"),
        ],
        [cxx, "-shared", "-o", lib, obj],
    ):
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    loaded = ctypes.CDLL(lib)
    if np.float32(1e-40) * np.float32(1.0) == 0.0:
        sys.exit(f"loading {lib} turned on flush-to-zero in this process; its build must not link crtfastmath.o")
    return loaded


def _ptr(a: np.ndarray) -> ctypes.c_void_p:
    assert a.flags.c_contiguous, "the C++ kernels take C-contiguous arrays"
    return a.ctypes.data_as(ctypes.c_void_p)


def _i(v: int) -> ctypes.c_int64:
    return ctypes.c_int64(int(v))


def native_forward(lib, f: tuple):
    """The C++ forward on ``composite_forward``'s arguments ``f``: (out_feat, out_alpha,
    n_used, ent_lo, ent_hi, rec_p, rec_g), as ``kernel._forward`` returns them."""
    from air_embodied.splat import kernel

    means2d, conics, opac, feats, offsets, ids, width, height, tiles_x, tile = f[:10]
    n, k = feats.shape
    n_tiles = offsets.shape[0] - 1
    # the records' stretches as the numba forward lays them out (kernel._forward)
    _, box = kernel.footprint_boxes(means2d, conics, opac, width, height)
    base = np.zeros(n_tiles + 1, np.int64)
    base[1:] = np.cumsum(kernel._box_areas(offsets, ids, box, tiles_x, tile))

    def run():
        cut, box = np.empty(n, np.float32), np.empty((n, 4), np.int64)
        out_f, out_a = np.empty((height, width, k), np.float32), np.empty((height, width), np.float32)
        n_used = np.empty((height, width), np.int32)
        lo, hi = np.zeros(ids.shape[0], np.int64), np.zeros(ids.shape[0], np.int64)
        rp, rg = np.empty(base[n_tiles], np.uint16), np.empty(base[n_tiles], np.float32)
        lib.forward(
            _ptr(means2d),
            _ptr(conics),
            _ptr(opac),
            _ptr(feats),
            _i(n),
            _i(k),
            _ptr(offsets),
            _i(n_tiles),
            _ptr(ids),
            _i(width),
            _i(height),
            _i(tiles_x),
            _ptr(base),
            _ptr(cut),
            _ptr(box),
            _ptr(out_f),
            _ptr(out_a),
            _ptr(n_used),
            _ptr(lo),
            _ptr(hi),
            _ptr(rp),
            _ptr(rg),
        )
        return out_f, out_a, n_used, lo, hi, rp, rg

    return run


def native_backward(lib, b: tuple):
    """The C++ backward and reduction on ``composite_backward``'s arguments ``b``: [N, 6+K],
    the columns of (g_means2d, g_conics, g_opacities, g_feats)."""
    (
        means2d,
        conics,
        opac,
        feats,
        offsets,
        ids,
        width,
        height,
        tiles_x,
        tile,
        out_alpha,
        n_used,
        g_feat,
        g_alpha,
        contribs,
    ) = b
    g_feat, g_alpha = np.ascontiguousarray(g_feat), np.ascontiguousarray(g_alpha)
    n, k = feats.shape

    def run():
        # buf: room for a row per list entry; the port takes one per entry with pairs, as numba does
        buf, out = np.empty((ids.shape[0], 6 + k), np.float32), np.empty((n, 6 + k), np.float32)
        lib.backward(
            _ptr(means2d),
            _ptr(conics),
            _ptr(opac),
            _ptr(feats),
            _i(n),
            _i(k),
            _ptr(offsets),
            _i(offsets.shape[0] - 1),
            _ptr(ids),
            _i(ids.shape[0]),
            _i(width),
            _i(height),
            _i(tiles_x),
            _ptr(out_alpha),
            _ptr(n_used),
            _ptr(g_feat),
            _ptr(g_alpha),
            _ptr(contribs.ent_lo),
            _ptr(contribs.ent_hi),
            _ptr(contribs.rec_p),
            _ptr(contribs.rec_g),
            _ptr(buf),
            _ptr(out),
        )
        return out

    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=["raster", "sphere"], default="raster")
    ap.add_argument("--rounds", type=int, default=10, help="0: only check that both compute the same outputs")
    ap.add_argument("--cxx", default=os.environ.get("CXX", "g++"))
    args = ap.parse_args(argv)
    if args.rounds < 0:
        ap.error(f"--rounds {args.rounds}: give 0 (check only) or more")
    lib = build(args.cxx)
    sys.path.insert(0, HERE)
    import numba
    from kernels import capture

    from air_embodied.splat import kernel
    from air_embodied.timing import median_times

    f, b, _ = capture(args.scene)
    if f[9] != 16 or f[3].dtype != np.float32 or f[3].shape[1] > 24:
        sys.exit(
            f"the C++ port takes 16 px tiles and at most 24 float32 channels; this scene has tile {f[9]}, "
            f"{f[3].shape[1]} {f[3].dtype} channels"
        )
    numba.set_num_threads(1)
    # composite_forward's own call, on one thread, with the footprints it finds itself as the C++ does
    nb_fwd = lambda: kernel._forward(*f[:10], 1, True, *kernel.footprint_boxes(*f[:3], f[6], f[7]))  # noqa: E731
    nb_bwd = lambda: kernel.composite_backward(*b)  # noqa: E731
    c_fwd, c_bwd = native_forward(lib, f), native_backward(lib, b)
    mine, theirs = nb_fwd(), c_fwd()
    # the records' filled positions
    used = np.concatenate([np.arange(lo, hi) for lo, hi in zip(mine[3], mine[4]) if hi > lo])
    same = all(np.array_equal(x, y) for x, y in zip(mine[:5], theirs[:5])) and all(
        np.array_equal(x[used], y[used]) for x, y in zip(mine[5:], theirs[5:])
    )
    g = np.concatenate([x.reshape(x.shape[0], -1) for x in nb_bwd()], axis=1)
    rel = float(np.abs(c_bwd() - g).max() / np.abs(g).max())
    print(
        f"outputs: forward {'the same bits' if same else 'DIFFERENT'} (features, alpha, n_used, the recorded pairs); "
        f"backward within {rel:.1e} (relative max)"
    )
    if not same or not rel <= BACKWARD_RTOL:
        print(
            f"the C++ port does not compute what splat/kernel.py computes (backward tolerance {BACKWARD_RTOL:g}); port "
            "the change to native/kernels.cpp"
        )
        return 1
    if args.rounds == 0:
        return 0
    fwd = median_times({"numba": nb_fwd, "C++": c_fwd}, args.rounds, 9)
    bwd = median_times({"numba": nb_bwd, "C++": c_bwd}, args.rounds, 9)
    for name, m in (("forward", fwd), ("backward", bwd)):
        print(
            f"{args.scene}, one thread: {name} numba {1e3 * m['numba']:.2f} ms, C++ {1e3 * m['C++']:.2f} ms, numba / "
            f"C++ {m['numba'] / m['C++']:.2f}x"
        )
    tot_n, tot_c = fwd["numba"] + bwd["numba"], fwd["C++"] + bwd["C++"]
    print(
        f"{args.scene}, one thread: forward+backward numba {1e3 * tot_n:.2f} ms, C++ {1e3 * tot_c:.2f} ms, numba / C++ "
        f"{tot_n / tot_c:.2f}x"
    )
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(HERE, "..", "..", "src"))
    sys.exit(main())
