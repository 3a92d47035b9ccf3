"""MoGe's affine-invariant alignment of a prediction to the ground truth (docs/metrics.md, sections 1.2-1.5).

* Solved on MoGe's 64 x 64 masked-nearest subsample of the valid pixels (``masked_nearest_resize_index``, a port of
  utils3d's ``masked_nearest_resize``); the metrics then use every valid full-resolution pixel.
* Points: one scale and an xyz shift minimising sum_i w_i |s p_i + t - q_i|_1 with w = 1/|q|; depth: scale and
  shift minimising sum_i w_i |a d_i + b - g_i| with w = 1/g. Both by MoGe's anchor search, solved exactly and
  fast in ``pointdit.evaluate.anchor_search``.

The public functions take numpy arrays or torch tensors and check them once; ``align_points`` / ``align_depth``
take checked samples (``lowres_samples``) and return tensors on their device, which is what the evaluator uses: on
a GPU the whole alignment runs there, with no host round trip beyond the few scalars that steer the search.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from pointdit.evaluate.anchor_search import RATIO_EPS, anchor_search, weighted_l1_scale
from pointdit.evaluate.metric_inputs import (
    ArrayLike,
    as_float64,
    as_tensor,
    checked_depth_pair,
    checked_point_pair,
    where,
)

__all__ = [
    "LOWRES_SIZE",
    "RATIO_EPS",
    "align_depth",
    "align_depth_affine",
    "align_points",
    "align_points_affine",
    "lowres_samples",
    "masked_nearest_resize_index",
    "weighted_l1_scale",
    "weighted_median",
]

LOWRES_SIZE = (64, 64)  # MoGe solves every alignment on at most 64 x 64 samples
# utils3d's receptive-field tolerance unit (it works in float32)
_F32_EPS = float(np.finfo(np.float32).eps)


# ---------------------------------------------------------------------------------------------------------------
# 64 x 64 masked-nearest subsample (utils3d.torch.masked_nearest_resize, return_index=True)
# ---------------------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _window_geometry(
    height: int, width: int, size: tuple[int, int], device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """The mask-independent part of the sample set: per cell, its window's flat pixel indices and squared distances
    to the cell centre (inf outside the image or the receptive field), each (h, w, kh * kw) in raster order.

    Cell (i, j) has center ((j + 0.5) W / w, (i + 0.5) H / h). Its window is ceil(H / h) x ceil(W / w) pixels
    starting at round(center - (H / h, W / w) / 2) (round half to even, as torch.round). A pixel is a candidate
    if its center (c + 0.5, r + 0.5) lies in the cell's receptive field (-f/2 + eps, f/2 + eps] around the cell
    center on both axes (eps = float32 eps * max(H, W); this restriction is in utils3d and only matters for
    non-integer ratios). Out-of-image window pixels are never candidates (utils3d pads with False).
    """
    th, tw = size
    fh, fw = height / th, width / tw
    kh, kw = math.ceil(fh), math.ceil(fw)
    eps = _F32_EPS * max(height, width)

    def axis(n_target: int, f: float, k: int, n_full: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        center = (torch.arange(n_target, dtype=torch.float64, device=device) + 0.5) * f
        start = torch.round(center - f / 2).to(torch.long)
        idx = start[:, None] + torch.arange(k, device=device)[None, :]  # (n_target, k)
        delta = idx.to(torch.float64) + 0.5 - center[:, None]
        ok = (idx >= 0) & (idx < n_full) & (delta > -f / 2 + eps) & (delta <= f / 2 + eps)
        return idx.clamp(0, n_full - 1), delta, ok

    rows, dy, ok_y = axis(th, fh, kh, height)  # (th, kh)
    cols, dx, ok_x = axis(tw, fw, kw, width)  # (tw, kw)
    # Window layout (th, tw, kh, kw) so that flattening the last two axes is the window's raster order.
    flat = (rows[:, None, :, None] * width + cols[None, :, None, :]).reshape(th, tw, kh * kw)
    ok = (ok_y[:, None, :, None] & ok_x[None, :, None, :]).reshape(th, tw, kh * kw)
    dist = (dy[:, None, :, None].square() + dx[None, :, None, :].square()).reshape(th, tw, kh * kw)
    return flat, torch.where(ok, dist, torch.inf)


def _lowres_index(mask: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(flat index, valid), each (h, w): the full-res pixel (row * W + col) chosen for every low-res cell and
    whether the cell has one: the nearest valid candidate of its window, ties to the first in raster order
    (torch.argmin)."""
    flat, dist = _window_geometry(*mask.shape, tuple(size), mask.device)
    ok = mask.reshape(-1)[flat] & torch.isfinite(dist)
    best = torch.where(ok, dist, torch.inf).argmin(dim=-1, keepdim=True)  # first minimum in raster order
    return flat.gather(-1, best)[..., 0], ok.any(dim=-1)


def masked_nearest_resize_index(
    mask: ArrayLike, size: tuple[int, int] = LOWRES_SIZE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MoGe's low-res sample set: (rows, cols, valid) of shape ``size``; samples are ``x[rows, cols][valid]``."""
    m = as_tensor(mask, "mask", None)
    if m.dtype != torch.bool or m.ndim != 2:
        raise ValueError(f"mask must be a 2-D bool array, got {tuple(m.shape)} {m.dtype}")
    flat, v = _lowres_index(m, size)
    width = m.shape[1]
    return (flat // width).cpu().numpy(), (flat % width).cpu().numpy(), v.cpu().numpy()


def lowres_samples(
    mask: torch.Tensor, *maps: torch.Tensor, size: tuple[int, int] = LOWRES_SIZE
) -> tuple[torch.Tensor, ...]:
    """Each map's values at the sample set, in low-res raster order (MoGe's ``x[lr_index][lr_mask]``)."""
    flat, v = _lowres_index(mask, size)
    picked = flat[v]
    return tuple(m.reshape(-1, *m.shape[2:]).index_select(0, picked) for m in maps)


def weighted_median(values: ArrayLike, weights: ArrayLike) -> float:
    """Lower weighted median: the first sorted value whose cumulative weight reaches half the total."""
    v = as_float64(values, "values", None).reshape(-1)
    wt = as_float64(weights, "weights", None).reshape(-1)
    a, _, _ = weighted_l1_scale(torch.ones_like(v), v, wt)
    return float(a)


# ---------------------------------------------------------------------------------------------------------------
# Alignment of checked samples (float64 tensors on one device, finite, |q| > 0 and g > 0)
# ---------------------------------------------------------------------------------------------------------------


def align_points(p_lr: torch.Tensor, q_lr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale 0-d, shift (3,)) from the (N, 3) samples, on their device; aligned = scale * p + shift."""
    return anchor_search(p_lr, q_lr, 1.0 / q_lr.norm(dim=-1), zero_denominator=1.0)


def align_depth(d_lr: torch.Tensor, g_lr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale 0-d, shift 0-d) from the (N,) samples, on their device; aligned = scale * d + shift."""
    scale, shift = anchor_search(d_lr[:, None], g_lr[:, None], 1.0 / g_lr, zero_denominator=1e-7)
    return scale, shift[0]


# ---------------------------------------------------------------------------------------------------------------
# Public alignment API (numpy or torch in, python floats / numpy out)
# ---------------------------------------------------------------------------------------------------------------


def align_points_affine(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> tuple[float, np.ndarray]:
    """One scale s and an xyz shift t minimising sum w_i ||s p_i + t - q_i||_1, w = 1/||q||, on the 64x64 set.

    The aligned prediction is ``s * pred + t``.
    """
    p_lr, q_lr = checked_point_pair(pred, gt, mask, sample_id, lowres_samples)
    if not bool((q_lr.norm(dim=-1) > 0).all()):
        raise ValueError(f"gt points at the camera centre (|q| = 0) inside the mask{where(sample_id)}")
    scale, shift = align_points(p_lr, q_lr)
    return float(scale), shift.cpu().numpy()


def align_depth_affine(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> tuple[float, float]:
    """Scale a and shift b minimising sum w_i |a d_i + b - g_i|, w = 1/g, on the 64x64 set (exact L1 optimum)."""
    d_lr, g_lr = checked_depth_pair(pred, gt, mask, sample_id, lowres_samples)
    scale, shift = align_depth(d_lr, g_lr)
    return float(scale), float(shift)
