"""The trainer's L1 terms of one view, value and gradient, in one compiled call (numba, CPU).

Per view the trainer adds three L1 terms to SSIM: the colours against the capture over
the background, the rendered alpha against the object mask, and the depth against the
sensor's where it has data on the object. As torch ops that is ~25 small ops forward and
backward, 1.6 ms at 128^2 on one thread (measured when written: git log), for work that is one pass over
the pixels. ``losses.view_l1`` calls it on CPU tensors; its torch form
(``losses._view_l1_torch``) is the reference and the path for CUDA tensors.

The derivative of |e| at e = 0 is taken as 0, as torch's ``abs`` does; that is also why an
ignored pixel (its target is the model's own value) adds nothing but still counts in the
means.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _sign(e):
    return (e > 0.0) * 1.0 - (e < 0.0) * 1.0


@numba.njit(cache=True, fastmath=True)  # fastmath: the sums vectorise (2.3x here, measured when written: git log)
def view_l1_value_grad(img, alpha, depth, rgb, mask, ref_depth, ignore, background, w_rgb, w_mask, w_depth):
    """value = w_rgb mean_{pixels, channels} |img - target| + w_mask mean_pixels |alpha - mask|
    + w_depth mean_valid |depth - ref_depth|, and its gradients.

    Args:
        img [H,W,3], alpha [H,W], depth [H,W] (rendered; depth [0,0] when w_depth is 0).
        rgb [H,W,3] the capture; mask [H,W] bool (object pixels) or [0,0] for none;
        ref_depth [H,W] metres, 0 = no data, or [0,0]; ignore [H,W] bool or [0,0];
        background [3]: target = rgb on the mask, background off it (rgb without a mask).
        w_rgb, w_mask, w_depth: the terms' weights; a zero weight skips its term, and the
        mask term needs a mask, the depth term ref_depth. valid = ref_depth > 0, on the
        mask, not ignored; the depth term is 0 when no pixel is valid.

    Returns:
        (value as float64, g_img [H,W,3], g_alpha [H,W], g_depth [H,W] or [0,0], target
        [H,W,3]), in img's dtype but the value; target is the colours' target, img itself
        at ignored pixels (for SSIM). At ignored pixels every error is zero.
    """
    H, W = alpha.shape
    dt = img.dtype
    has_mask = mask.shape[0] > 0
    has_ignore = ignore.shape[0] > 0
    use_mask = w_mask != 0.0 and has_mask
    use_depth = w_depth != 0.0 and ref_depth.shape[0] > 0
    n_valid = 0
    if use_depth:
        for i in range(H):
            for j in range(W):
                n_valid += (
                    (ref_depth[i, j] > 0.0) and (not has_mask or mask[i, j]) and (not has_ignore or not ignore[i, j])
                )
    use_depth = use_depth and n_valid > 0
    k_rgb = w_rgb / (3.0 * H * W)
    k_mask = w_mask / (H * W)
    k_depth = w_depth / max(n_valid, 1)
    g_img = np.zeros((H, W, 3), dt)
    g_alpha = np.zeros((H, W), dt)
    g_depth = np.zeros((H, W) if use_depth else (0, 0), dt)
    target = np.empty((H, W, 3), dt)
    s_rgb = 0.0
    s_mask = 0.0
    s_depth = 0.0
    for i in range(H):
        for j in range(W):
            if has_ignore and ignore[i, j]:
                for ch in range(3):
                    target[i, j, ch] = img[i, j, ch]
                continue
            on = not has_mask or mask[i, j]
            for ch in range(3):
                t = dt.type(rgb[i, j, ch] if on else background[ch])
                target[i, j, ch] = t
                e = img[i, j, ch] - t  # in img's dtype, as torch
                s_rgb += abs(e)
                g_img[i, j, ch] = k_rgb * _sign(e)
            if use_mask:
                e = alpha[i, j] - dt.type(1.0 if on else 0.0)
                s_mask += abs(e)
                g_alpha[i, j] = k_mask * _sign(e)
            if use_depth and on and ref_depth[i, j] > 0.0:
                e = depth[i, j] - dt.type(ref_depth[i, j])
                s_depth += abs(e)
                g_depth[i, j] = k_depth * _sign(e)
    return k_rgb * s_rgb + k_mask * s_mask + k_depth * s_depth, g_img, g_alpha, g_depth, target
