"""Augment a sample straight from its fetched chunks: decode only what its window keeps.

``augment_into`` (``datakit.load.augment``) takes whole decoded arrays, crops the window, resamples it and
splits it into the batch. Here the same values come from a ``FetchedSample`` (``datakit.format.fetched``):
the points and the mask byte of the window are decoded already resampled by nearest neighbour and mirrored,
straight into the batch's planes (``datakit.format.window_decode``), and only the image's window is decoded,
then resampled by area (or linear), mirrored and given its photometry as before. A test holds the two paths
equal over presets, dtypes, flips and window sizes.

At 512 from 720 x 1280 sources a window keeps a third of the pixels or less, so most of the points' work and
the crop and split copies are spared; ``pipelines/bench_loader.py`` measures it.
"""

from __future__ import annotations

import numpy as np

from datakit.format.fetched import FetchedSample
from datakit.load.augment import AugmentConfig, Window, image_into, plan_window, resample_image


def decode_window_into(
    fetched: FetchedSample, win: Window, size: int, out_points: np.ndarray, out_mask: np.ndarray
) -> np.ndarray:
    """Points (3,S,S) and mask byte (S,S) of ``win`` written into the batch slots; returns the image's window
    (side x side x 3, decoded, not resampled). Raises ``ShardCorruptError`` for damaged chunks and for a
    non-finite point among those kept."""
    where = (win.top, win.left, win.side, size, win.flip)
    stored = fetched.dtypes[1]
    if out_points.dtype == stored:
        fetched.points_window(*where, out_points)
    else:  # a float16 sample in a float32 batch: decoded as stored, then widened (exact)
        tmp = np.empty(out_points.shape, stored)
        fetched.points_window(*where, tmp)
        np.copyto(out_points, tmp)
    fetched.mask_window(*where, out_mask)
    return fetched.image_window(win.top, win.left, win.side, win.side)


def plan_fetched(
    fetched: FetchedSample, size: int, cfg: AugmentConfig, rng: np.random.Generator | None
) -> Window:
    """``plan_window`` for a fetched sample (its size from the stored arrays' shape: nothing is decoded)."""
    h, w = fetched.shapes[0][:2]
    return plan_window(h, w, size, cfg, rng)


def finish_image_into(
    image_window: np.ndarray,
    win: Window,
    size: int,
    cfg: AugmentConfig,
    rng: np.random.Generator | None,
    out_image: np.ndarray,
    photo_row: np.ndarray | None = None,
) -> None:
    """The image's resampling, mirroring and photometry into its (3,S,S) slot, as ``augment_into`` does them."""
    img = image_window if win.side == size and not win.flip else resample_image(image_window, win, size, cfg)
    image_into(img, cfg, rng, out_image, photo_row)


__all__ = ["decode_window_into", "finish_image_into", "plan_fetched"]
