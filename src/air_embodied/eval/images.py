"""Image metrics: PSNR, SSIM (3DGS-style), LPIPS-VGG when its weights are on disk."""

from __future__ import annotations

import numpy as np
import torch

from ..splat.losses import psnr as _psnr
from ..splat.losses import ssim as _ssim


def psnr(img: np.ndarray, ref: np.ndarray) -> float:
    return _psnr(torch.as_tensor(img), torch.as_tensor(ref))


def ssim(img: np.ndarray, ref: np.ndarray) -> float:
    return float(_ssim(torch.as_tensor(img, dtype=torch.float32), torch.as_tensor(ref, dtype=torch.float32)))


class LPIPS:
    """LPIPS-VGG via the ``lpips`` package (extra ``lpips``), only if it imports and the
    VGG16 ImageNet weights it builds on are on disk (no downloads). ``available`` is False
    otherwise and ``reason`` says why and what to do; callers record null, never a
    substitute value."""

    def __init__(self) -> None:
        self.model = None
        self.reason = ""
        try:
            import lpips
        except ImportError:
            self.reason = 'the lpips package is not installed (pip install -e ".[lpips]", keeping your torch version)'
            return
        except Exception as e:  # e.g. a torchvision built for another torch: "operator torchvision::nms does not exist"
            self.reason = (
                f"lpips does not import ({type(e).__name__}: {e}); install the torchvision built for this torch "
                f"({torch.__version__})"
            )
            return
        import os

        hub = os.path.join(torch.hub.get_dir(), "checkpoints")
        if not os.path.isdir(hub) or not any(f.startswith("vgg16") for f in os.listdir(hub)):
            self.reason = (
                f"the VGG16 ImageNet weights are not in {hub}; on a machine with internet, "
                "python -c 'import torchvision; torchvision.models.vgg16(weights=\"IMAGENET1K_V1\")' puts them there"
            )
            return
        try:
            self.model = lpips.LPIPS(net="vgg", verbose=False).eval()
        except Exception as e:  # weights present but unusable
            self.reason = f"lpips could not load ({type(e).__name__}: {e})"

    @property
    def available(self) -> bool:
        return self.model is not None

    @torch.no_grad()
    def __call__(self, img: np.ndarray, ref: np.ndarray) -> float | None:
        if self.model is None:
            return None
        t = lambda a: torch.as_tensor(a, dtype=torch.float32).permute(2, 0, 1)[None] * 2 - 1
        return float(self.model(t(img), t(ref)))


def average_contribution_rate(curve: list[float]) -> float:
    """ACR in %: the mean over added views of each view's relative improvement of the
    quality measure, (q_i - q_{i-1}) / q_{i-1} * 100, where ``curve`` is the measure after
    the initial views (first entry) and after each added view. 0 with no added views;
    NaN (not a number that looks like one) if any entry is not finite."""
    q = np.asarray(curve, dtype=np.float64)
    if len(q) < 2:
        return 0.0
    if not np.isfinite(q).all():
        return float("nan")
    return float(np.mean((q[1:] - q[:-1]) / np.abs(q[:-1])) * 100)
