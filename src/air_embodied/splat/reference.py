"""Pure-PyTorch alpha compositing, autograd end to end: the test reference.

Same tile lists and numerics as the compiled kernel (``kernel.py``), written as dense
tensor algebra per tile so that autograd, not hand-derived code, gives the gradients.
Slow and memory-hungry; use it to check the fast backends, not to train.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .binning import TileBins
from .kernel import ALPHA_MAX, ALPHA_MIN, T_MIN


def composite_reference(
    means2d: Tensor, conics: Tensor, opacities: Tensor, feats: Tensor, bins: TileBins, width: int, height: int
) -> tuple[Tensor, Tensor]:
    """Returns (out_feat [H,W,K], out_alpha [H,W]) like ``kernel.composite_forward``."""
    K = feats.shape[1]
    ts = bins.tile_size
    offs = bins.offsets
    ids_all = torch.from_numpy(bins.gaussian_ids)
    rows = []
    for ty in range(bins.tiles_y):
        row_f, row_a = [], []
        for tx in range(bins.tiles_x):
            t = ty * bins.tiles_x + tx
            ids = ids_all[offs[t] : offs[t + 1]]
            if ids.numel() == 0:
                row_f.append(feats.new_zeros(ts, ts, K))
                row_a.append(feats.new_zeros(ts, ts))
                continue
            v, u = torch.meshgrid(
                torch.arange(ty * ts, (ty + 1) * ts, dtype=feats.dtype) + 0.5,
                torch.arange(tx * ts, (tx + 1) * ts, dtype=feats.dtype) + 0.5,
                indexing="ij",
            )
            pix = torch.stack([u.reshape(-1), v.reshape(-1)], -1)  # [P,2]
            d = means2d[ids][None, :, :] - pix[:, None, :]  # [P,n,2]
            c = conics[ids]
            sigma = 0.5 * (c[:, 0] * d[..., 0] ** 2 + c[:, 2] * d[..., 1] ** 2) + c[:, 1] * d[..., 0] * d[..., 1]
            alpha = torch.clamp(opacities[ids] * torch.exp(-sigma), max=ALPHA_MAX)
            alpha = torch.where((alpha >= ALPHA_MIN) & (sigma >= 0), alpha, torch.zeros_like(alpha))
            one_minus = 1.0 - alpha
            T_after = torch.cumprod(one_minus, dim=1)
            T_before = torch.cat([torch.ones_like(T_after[:, :1]), T_after[:, :-1]], dim=1)
            include = (T_after >= T_MIN).to(alpha.dtype).detach()
            w = alpha * T_before * include
            row_f.append((w @ feats[ids]).reshape(ts, ts, K))
            row_a.append(w.sum(1).reshape(ts, ts))
        rows.append((torch.cat(row_f, 1), torch.cat(row_a, 1)))
    out_f = torch.cat([r[0] for r in rows], 0)[:height, :width]
    out_a = torch.cat([r[1] for r in rows], 0)[:height, :width]
    return out_f, out_a
