"""Timing and budget: the devices' bf16 peaks, MFU arithmetic, the largest-batch search, the OOM guard and
the wall-clock budget every part asks before it starts (pure parts, tested without a device)."""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

# Dense bf16 tensor-core peaks (TFLOP/s, no sparsity) of the devices we rent, matched on the CUDA device name.
# Names not listed (H100 PCIe / NVL, H200 NVL, anything else) get no peak and an MFU of n/a, not a guess.
# (label, name contains, name must not contain, TFLOP/s); the SXM H100 calls itself "NVIDIA H100 80GB HBM3".
PEAK_BF16_TFLOPS: tuple[tuple[str, str, tuple[str, ...], float], ...] = (
    ("H100 SXM", "H100", ("PCIE", "NVL"), 989.0),  # PCIe / NVL parts run lower clocks: not this peak
    ("H200", "H200", ("NVL",), 989.0),
    ("A100", "A100", (), 312.0),  # SXM and PCIe alike
)


def peak_tflops(device_name: str) -> tuple[str | None, float | None]:
    """(table entry, dense bf16 peak TFLOP/s) for a CUDA device name, or (None, None) if it is not in the table."""
    upper = device_name.upper()
    for label, needle, unless, peak in PEAK_BF16_TFLOPS:
        if needle in upper and not any(tag in upper for tag in unless):
            return label, peak
    return None, None


def mfu(achieved_tflops: float, peak: float | None) -> float | None:
    """Model FLOP utilisation: achieved / peak, both in TFLOP/s; None without a peak."""
    if peak is None or not peak > 0:
        return None
    return achieved_tflops / peak


def achieved_tflops(samples_per_s: float, flops_per_sample: float) -> float:
    return samples_per_s * flops_per_sample / 1e12


@dataclass
class BatchSearch:
    batch: int  # the largest batch that fitted (0: not even the first one)
    tried: list[tuple[int, bool]] = field(default_factory=list)
    how: str = ""


def find_max_batch(
    fits: Callable[[int], bool],
    start: int = 1,
    limit: int = 1024,
    deadline: float | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> BatchSearch:
    """The largest batch for which ``fits(batch)`` is True: double from ``start`` up to ``limit`` until it fails,
    then bisect between the last fit and the first failure down to a step of 1/8 of the fit (at most 12.5 %
    below the true largest). ``fits`` returns False on OOM (see ``oom_guard``). At ``deadline`` the search
    stops with the best batch so far and says so."""
    tried: list[tuple[int, bool]] = []

    def attempt(b: int) -> bool:
        ok = bool(fits(b))
        tried.append((b, ok))
        return ok

    def late() -> bool:
        return deadline is not None and clock() >= deadline

    if not attempt(start):
        return BatchSearch(0, tried, f"batch {start} does not fit")
    lo, hi = start, None
    while hi is None:
        if lo * 2 > limit:
            return BatchSearch(lo, tried, f"doubling from {start} reached the cap {limit} without OOM")
        if late():
            return BatchSearch(lo, tried, f"doubling from {start} stopped by the time guard at {lo}")
        if attempt(lo * 2):
            lo *= 2
        else:
            hi = lo * 2
    while hi - lo > max(1, lo // 8):
        if late():
            return BatchSearch(lo, tried, f"bisection [{lo}, {hi}) stopped by the time guard")
        mid = (lo + hi) // 2
        if attempt(mid):
            lo = mid
        else:
            hi = mid
    return BatchSearch(
        lo,
        tried,
        f"doubling from {start}, then bisection to within {max(1, lo // 8)} (fits {lo}, OOM at {hi})",
    )


def free_memory() -> None:
    """Return a failed or finished part's device memory to the allocator's pool (a no-op without CUDA)."""
    if torch.cuda.is_available():
        gc.collect()  # reference cycles can hold tensors; costs ~0.1 s, so not on the CPU
        torch.cuda.empty_cache()


def oom_guard(fn: Callable[[int], Any]) -> Callable[[int], bool]:
    """``fn(batch)`` -> True, or False when it runs out of device memory (memory freed before returning: the
    exception's frames, which hold the failed step's tensors, are gone by then)."""

    def fits(batch: int) -> bool:
        ok = True
        try:
            fn(batch)
        except torch.OutOfMemoryError:
            ok = False
        free_memory()
        return ok

    return fits


class Budget:
    """Wall-clock budget of the whole check; parts ask before they start."""

    def __init__(self, total_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock, self.start, self.total = clock, clock(), total_s
        self.skipped: list[str] = []

    def left(self) -> float:
        return self.total - (self.clock() - self.start)

    def allows(self, what: str, need_s: float) -> bool:
        if self.left() >= need_s:
            return True
        self.skipped.append(
            f"{what}: skipped, needs ~{need_s:.0f} s and {max(self.left(), 0):.0f} s were left"
        )
        return False

    def deadline(self, share_s: float) -> float:
        """A part's own deadline: ``share_s`` from now, never past the end of the budget."""
        return self.clock() + min(share_s, max(self.left(), 0.0))
