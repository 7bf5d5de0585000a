"""SSIM loss, forward+backward: ours on CPU tensors (one compiled call, ``ssim_kernel``),
ours as torch ops (separable blur of the stacked moments, analytic gradient, the path CUDA
tensors take) and the textbook form (five 11x11 grouped convolutions, autograd), on
random images; value and gradient agreement and medians.

    python tools/perf/ssim.py [--sizes 128 256] [--threads 2]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys

import torch
import torch.nn.functional as F


def textbook(img, ref, window: int = 11, sigma: float = 1.5):
    x, y = img[None].permute(0, 3, 1, 2), ref[None].permute(0, 3, 1, 2)
    C = x.shape[1]
    a = torch.arange(window, dtype=x.dtype) - window // 2
    g = torch.exp(-(a**2) / (2 * sigma**2))
    g = g / g.sum()
    w = (g[:, None] * g[None, :]).expand(C, 1, window, window).contiguous()
    conv = lambda t: F.conv2d(t, w, padding=window // 2, groups=C)
    mu_x, mu_y = conv(x), conv(y)
    sxx, syy, sxy = conv(x * x) - mu_x**2, conv(y * y) - mu_y**2, conv(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    return (((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))).mean()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    import numba

    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    from air_embodied.splat.losses import _SSIM, _gauss_1d, ssim
    from air_embodied.timing import interleaved

    def torch_ops(img, ref):
        return _SSIM.apply(
            img[None].permute(0, 3, 1, 2), ref[None].permute(0, 3, 1, 2), _gauss_1d(11, 1.5, img.dtype, img.device)
        )

    for size in args.sizes:
        g = torch.Generator().manual_seed(0)
        a = torch.rand(size, size, 3, generator=g, requires_grad=True)
        b = torch.rand(size, size, 3, generator=g)
        ga = torch.autograd.grad(textbook(a, b), a)[0]
        gb = torch.autograd.grad(ssim(a, b), a)[0]
        ten = lambda fn: lambda: [fn(a, b).backward() for _ in range(10)]
        calls = {"textbook": ten(textbook), "torch ops": ten(torch_ops), "ours": ten(ssim)}
        res = {k: [t / 10 * 1e3 for t in v] for k, v in interleaved(calls, 6, warmup=0).items()}  # ms per call
        t, o, tops = (
            statistics.median(res["textbook"]),
            statistics.median(res["ours"]),
            statistics.median(res["torch ops"]),
        )
        print(
            f"{size}x{size}: value diff {abs(float(textbook(a, b).detach()) - float(ssim(a, b).detach())):.1e}, "
            f"gradient max diff {float((ga - gb).abs().max()):.1e} "
            f"(max |grad| {float(ga.abs().max()):.1e}); fwd+bwd textbook {t:.2f} ms, torch ops {tops:.2f} ms, ours "
            f"{o:.2f} ms: {t / o:.2f}x and {tops / o:.2f}x",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    if importlib.util.find_spec("air_embodied") is None:
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "src"))
    sys.exit(main())
