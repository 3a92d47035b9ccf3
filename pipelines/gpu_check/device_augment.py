"""The photometric ops on the device (``data.photometric_on_device``): ms per batch at 256 and 512, CUDA only.

The draws are the loader's (stage-2 preset, ``augment_into`` with a ``photo_row``, per (seed, position, id)),
the images random uint8; the part times ``pointdit.train.device_augment.apply_photometric_batch`` on the widened
batch, synchronised, median of ``runs`` after a warm-up, and checks the first samples against the CPU path
(the same draws applied by cv2) bit for bit. On the CPU it times nothing (the loader's CPU side is
``pipelines/bench_loader.py --photometric-on-device``).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np
import torch

from pipelines.gpu_check.train_step import _sync

BATCHES = {256: 256, 512: 128}  # images per timed batch (the trainer's per-GPU batch order of magnitude)
CHECKED = 8  # samples compared with the CPU path


def loader_draws(n: int, size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images after the loader's CPU part, their draws, the CPU path's images), (n,3,S,S) uint8 / (n,19)."""
    from datakit.load.augment import PHOTO_COLUMNS, AugmentConfig, augment_into, sample_rng

    rng = np.random.default_rng(seed)
    cfg = AugmentConfig.stage2()
    side = size + size // 4
    src = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
    pts, msk = np.zeros((side, side, 3), np.float16), np.zeros((side, side), np.uint8)
    out_p, out_m = np.empty((3, size, size), np.float16), np.empty((size, size), np.uint8)
    shipped = np.empty((n, 3, size, size), np.uint8)
    cpu = np.empty((min(n, CHECKED), 3, size, size), np.uint8)
    rows = np.empty((n, len(PHOTO_COLUMNS)))
    for j in range(n):
        augment_into(src, pts, msk, cfg, sample_rng(seed, j, "gpu"), shipped[j], out_p, out_m, rows[j])
        if j < len(cpu):
            augment_into(src, pts, msk, cfg, sample_rng(seed, j, "gpu"), cpu[j], out_p, out_m)
    return shipped, rows, cpu


def bench_device_augment(dev: torch.device, runs: int) -> list[dict[str, Any]]:
    """Per resolution: batch, median / p90 ms per batch, us per sample, and the bit-exact check."""
    if dev.type != "cuda":
        return [{"note": "CUDA only: nothing timed on the CPU"}]
    from pointdit.train.batch import image_to_float
    from pointdit.train.device_augment import apply_photometric_batch

    out = []
    for size, n in BATCHES.items():
        shipped, rows, cpu = loader_draws(n, size)
        image = image_to_float(torch.from_numpy(shipped).to(dev))
        params = torch.from_numpy(rows)
        got = apply_photometric_batch(image[: len(cpu)], params[: len(cpu)])
        exact = bool(torch.equal((got * 255.0).round().to(torch.uint8).cpu(), torch.from_numpy(cpu)))
        for _ in range(2):
            apply_photometric_batch(image, params)
        times = []
        for _ in range(runs):
            _sync(dev)
            t0 = time.perf_counter()
            apply_photometric_batch(image, params)
            _sync(dev)
            times.append((time.perf_counter() - t0) * 1e3)
        times.sort()
        med = statistics.median(times)
        out.append(
            {
                "resolution": size,
                "batch": n,
                "on_device": int((rows[:, 0] == 1).sum()),
                "median_ms": round(med, 2),
                "p90_ms": round(times[min(len(times) - 1, int(0.9 * len(times)))], 2),
                "us_per_sample": round(1e3 * med / n, 1),
                "bit_exact_vs_cpu": exact,
            }
        )
        del image, got
    return out


__all__ = ["bench_device_augment", "loader_draws"]
