"""Compiling the CPU kernels before a first run, in parallel processes.

numba compiles a kernel at its first call, one function at a time per process, and keeps
it in its disk cache (``NUMBA_CACHE_DIR``, or ``__pycache__`` next to the source). A first
run on a machine therefore spends most of its time compiling, on one core (about 52 s of
the quick start's 64 s on 2 cores when measured). ``precompile`` calls every kernel an
episode uses on tiny inputs, split into parts run side by side: one in this process, the
others in child processes (``python -m air_embodied.precompile PART ...``), each writing
what it compiled to the shared cache. Later calls, in this process or any other, load
from the cache.

A part calls the same public functions as training and evaluation, with the same dtypes
and memory layouts, so that it compiles the signatures they use (numba compiles one
machine-code version per argument type signature). ``tests/test_precompile.py`` checks
that an episode after ``precompile`` compiles nothing more. A part whose process fails
costs only time: what it did not compile is compiled at its first call, as before.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def _cache_file():
    """numba's disk cache file of the compositing kernel (its index and data); None when
    this numba keeps its cache in a way we do not know."""
    from .splat import kernel

    return getattr(getattr(kernel._forward, "_cache", None), "_cache_file", None)


def cache_dir() -> str | None:
    """Where numba keeps the compiled kernels (None: unknown)."""
    index = getattr(_cache_file(), "_index_path", None)
    return os.path.dirname(index) if index else None


def cache_is_cold() -> bool:
    """Whether the disk cache holds no usable compiled compositing kernel: a first run,
    or the first after the kernels' source changed (numba's index then no longer matches
    the source's stamp). False when that cannot be told."""
    cf = _cache_file()
    try:
        return not os.path.exists(cf._index_path) or not cf._load_index()
    except Exception:  # another numba's cache layout, an unreadable index: leave it to numba
        return False


# A tiny scene: N Gaussians 1 m in front of a W x W pinhole camera at the origin (OpenCV).
_N, _W = 64, 32
_K = [[40.0, 0.0, _W / 2], [0.0, 40.0, _W / 2], [0.0, 0.0, 1.0]]


def _scene(requires_grad: bool):
    import torch

    gen = torch.Generator().manual_seed(0)
    means = torch.cat([(torch.rand(_N, 2, generator=gen) - 0.5) * 0.3, 1.0 + torch.rand(_N, 1, generator=gen) * 0.1], 1)
    quats = torch.randn(_N, 4, generator=gen)
    scales = torch.full((_N, 3), 0.02) * (0.5 + torch.rand(_N, 3, generator=gen))
    opacities = 0.2 + 0.7 * torch.rand(_N, generator=gen)
    colors = torch.rand(_N, 3, generator=gen)
    for t in (means, quats, scales, opacities, colors):
        t.requires_grad_(requires_grad)
    viewmat = torch.eye(4)
    return means, quats, scales, opacities, colors, viewmat, torch.tensor(_K)


def _compositing() -> None:
    """Binning and compositing, forward and backward (training's renders), without
    gradients (evaluation's, with and without depth and normals), and the exact Fisher
    diagonal's compositing; the projection and colours through torch ops, so that their
    kernels are left to ``_projection``."""
    import torch

    from .splat.kernel import composite_fisher, composite_forward
    from .splat.rasterize import _Composite, camera_inputs, sanitise

    means, quats, scales, opacities, colors, vm, K = _scene(True)
    bg = np.ones(3, np.float32)
    for grad, depth, normals in ((True, True, False), (False, True, True), (False, False, False)):
        with torch.set_grad_enabled(grad):
            s = sanitise(means, quats, scales, opacities, colors, None, None, compiled=False)
            proj, col, feats, bins = camera_inputs(s, vm, K, _W, _W, 0, 0.01, 1e10, 0.3, depth, normals, 16, False)
            out_f, out_a = _Composite.apply(
                proj.means2d, proj.conics, s.opacities, feats, bins, _W, _W, bg, 3 if depth else -1
            )
            if grad:
                (out_f.sum() + out_a.sum()).backward()
    with torch.no_grad():
        arrs = [np.ascontiguousarray(t.detach().numpy()) for t in (proj.means2d, proj.conics, s.opacities, col)]
        _, out_a, n_used, contribs = composite_forward(
            *arrs,
            bins.offsets,
            bins.gaussian_ids,
            _W,
            _W,
            bins.tiles_x,
            bins.tile_size,
            record=True,
            footprints=bins.footprints,
        )
        g_feat = np.ones((_W, _W, 3), np.float32)
        g_alpha = np.full((_W, _W), -3.0, np.float32)
        composite_fisher(
            *arrs,
            bins.offsets,
            bins.gaussian_ids,
            _W,
            _W,
            bins.tiles_x,
            bins.tile_size,
            out_a,
            n_used,
            g_feat,
            g_alpha,
            contribs,
        )


def _projection() -> None:
    """The compiled rotations and projection, forward and backward."""
    import torch

    from .splat.projection_kernel import project_compiled, quat_to_rotmat

    means, quats, scales, _, _, vm, K = _scene(True)
    rotmats = quat_to_rotmat(quats)
    proj = project_compiled(means, rotmats, scales, torch.ones(_N, dtype=torch.bool), vm, K, _W, _W, 0.01, 1e10, 0.3)
    (proj.means2d.sum() + proj.conics.sum() + proj.depths.sum() + proj.normals.sum()).backward()


def _sh() -> None:
    """The compiled SH, forward and backward."""
    import torch

    from .splat.sh_kernel import eval_sh

    gen = torch.Generator().manual_seed(0)
    coeffs = torch.rand(_N, 16, 3, generator=gen).requires_grad_(True)
    eval_sh(3, coeffs, torch.randn(_N, 3, generator=gen)).sum().backward()


def _render_and_target():
    """A render's colour [H,W,3], depth [H,W] (strided views of one [H,W,4] block, as
    the rasterizer returns them) and alpha [H,W], requiring gradients, and a capture's
    colour, mask, depth and ignored pixels."""
    import torch

    gen = torch.Generator().manual_seed(0)
    block = torch.rand(_W, _W, 4, generator=gen).requires_grad_(True)
    alpha = torch.rand(_W, _W, generator=gen).requires_grad_(True)
    rgb = torch.rand(_W, _W, 3, generator=gen)
    mask = torch.rand(_W, _W, generator=gen) > 0.5
    return (
        block[..., :3],
        block[..., 3:4][..., 0],
        alpha,
        rgb,
        mask,
        torch.rand(_W, _W, generator=gen),
        torch.zeros(_W, _W, dtype=torch.bool),
    )


def _ssim() -> None:
    """SSIM of a render (with its gradient) and of two images (evaluation's)."""
    from .eval.images import ssim as image_ssim
    from .splat.losses import ssim

    img, _, _, rgb, _, _, _ = _render_and_target()
    (1 - ssim(img, rgb)).backward()
    image_ssim(rgb.numpy(), 0.5 * rgb.numpy())


def _losses() -> None:
    """The L1 terms of a render, Adam, TSDF fusion and the threading layer's probe."""
    import torch

    from .eval.geometry import tsdf_fusion
    from .parallel import threading_layer
    from .splat.adam import Adam
    from .splat.losses import view_l1

    img, depth, alpha, rgb, mask, ref_depth, ignore = _render_and_target()
    loss, _ = view_l1(img, alpha, depth, rgb, mask, ref_depth, ignore, torch.ones(3), 0.8, 0.1, 0.5)
    loss.backward()
    p = torch.zeros(10, requires_grad=True)
    p.grad = torch.ones(10)
    Adam([{"params": [p], "lr": 1e-3}]).step()
    tsdf_fusion([np.full((_W, _W), 1.0, np.float32)], [np.eye(4)], np.array(_K), np.array([0.0, 0.0, 1.0]), 0.1, 0.02)
    threading_layer()


@dataclass(frozen=True)
class Part:
    """A set of kernels compiled together; ``seconds``: its compile time on 2 cores with a
    cold cache (measured when written: git log), for splitting the parts among processes."""

    name: str
    run: Callable[[], None]
    seconds: float


PARTS = (
    Part("compositing", _compositing, 20.0),
    Part("projection", _projection, 11.0),
    Part("sh", _sh, 6.0),
    Part("ssim", _ssim, 10.0),
    Part("losses", _losses, 4.0),
)


def split(parts: tuple[Part, ...], processes: int) -> list[list[Part]]:
    """The parts in at most ``processes`` groups of near-equal compile time (longest first,
    each onto the least loaded group); empty groups dropped."""
    groups: list[list[Part]] = [[] for _ in range(max(1, processes))]
    load = [0.0] * len(groups)
    for part in sorted(parts, key=lambda p: -p.seconds):
        i = load.index(min(load))
        groups[i].append(part)
        load[i] += part.seconds
    return [g for g in groups if g]


def run_parts(names: list[str], done: Callable[[str], None] = lambda name: None) -> None:
    """Compile the named parts in this process, in order; ``done(name)`` after each."""
    by_name = {p.name: p for p in PARTS}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"unknown precompile parts {unknown}; choose from {sorted(by_name)}")
    for n in names:
        by_name[n].run()
        done(n)


def default_processes() -> int:
    """One process per core this process may use, at most one per part."""
    from .parallel import cores

    return min(cores(), len(PARTS))


def precompile(
    processes: int = 2, log: Callable[[str], None] = print, progress: Callable[[str], None] = lambda line: None
) -> float:
    """Compile every kernel an episode uses, the parts split among ``processes`` processes
    (this one and children); returns the wall time in seconds. Each part compiled, here or
    in a child, is reported through ``progress`` as it finishes (a first compile takes a
    minute or more on a loaded machine). A part that fails is reported through ``log`` and
    its kernels are left to their first call; Ctrl-C ends the children too."""
    t0 = time.perf_counter()
    groups = split(PARTS, processes)
    finished: list[str] = []
    lock = threading.Lock()

    def done(name: str) -> None:
        with lock:
            finished.append(name)
            progress(f"  compiled {name} ({len(finished)}/{len(PARTS)} parts, {time.perf_counter() - t0:.0f} s)")

    # the children import this same tree (its kernels' cache is keyed by their source files)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.pathsep.join(d for d in (here, os.environ.get("PYTHONPATH", "")) if d)
    env = {**os.environ, "PYTHONPATH": path, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    children = [
        (
            g,
            subprocess.Popen(
                [sys.executable, "-m", "air_embodied.precompile", *[p.name for p in g]],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            ),
        )
        for g in groups[1:]
    ]
    # a child prints each part's name when it is compiled; its stderr is read once it ends
    readers = [threading.Thread(target=_report, args=(child.stdout, done), daemon=True) for _, child in children]
    for r in readers:
        r.start()
    try:
        run_parts([p.name for p in groups[0]], done)
    except Exception as e:  # a part that fails costs only time, as in a child
        log(
            f"precompiling {', '.join(p.name for p in groups[0])} failed ({type(e).__name__}: {e}); those kernels "
            "compile at their first call instead"
        )
    except BaseException:  # Ctrl-C: the children's work is moot
        for _, child in children:
            child.kill()
            child.communicate()
        raise
    for (g, child), reader in zip(children, readers):
        err = child.stderr.read()
        child.wait()
        reader.join()
        if child.returncode != 0:
            tail = "\n".join(err.strip().splitlines()[-5:])
            log(
                f"precompiling {', '.join(p.name for p in g)} failed in a child process (exit {child.returncode}); "
                f"those kernels compile at their first call instead:\n{tail}"
            )
    return time.perf_counter() - t0


def _report(stream, done: Callable[[str], None]) -> None:
    """``done(name)`` for each part name a child prints (one a line)."""
    names = {p.name for p in PARTS}
    for line in stream:
        if line.strip() in names:
            done(line.strip())


def main(argv: list[str] | None = None) -> int:
    names = list(sys.argv[1:] if argv is None else argv) or [p.name for p in PARTS]
    try:
        run_parts(names, lambda name: print(name, flush=True))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
