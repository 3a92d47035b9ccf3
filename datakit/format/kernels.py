"""Compiled loops (numba) for the format-2 decoders: the passes numpy can only do in several sweeps or as
one latency-bound chain per row (``datakit.format.array_passes`` wraps them; docs/decisions.md says why numba).

Every kernel works on unsigned words with wrapping arithmetic, so it is exact by construction: values are
widened to int64 inside the loop and truncated back to the array's width when stored, which is arithmetic
modulo 2^bits, the same as numpy's ``cumsum(..., dtype=a.dtype)`` and ``+`` on unsigned arrays. Running sums
keep their accumulator in a register and walk four rows side by side (four independent chains instead of one
load-add-store chain through memory): 5x numpy's cumsum on a 512 x 512 plane, 3x on an interleaved image.

``cache=True`` stores the machine code under ``__pycache__`` beside this file, so a process (a DataLoader
worker, a test run) loads it instead of compiling it; where that folder is read-only numba compiles in
memory instead (about a second per kernel and dtype, once per process).
"""

from __future__ import annotations

import numba as nb
import numpy as np

_JIT = {"cache": True, "nogil": True, "boundscheck": False}


@nb.njit(**_JIT)
def _rows_cumsum(a: np.ndarray) -> None:
    """In place, along axis 1 of an (H, W) unsigned array."""
    h, w = a.shape
    r = 0
    while r + 4 <= h:
        r0, r1, r2, r3 = a[r], a[r + 1], a[r + 2], a[r + 3]
        s0, s1, s2, s3 = np.int64(r0[0]), np.int64(r1[0]), np.int64(r2[0]), np.int64(r3[0])
        for j in range(1, w):
            s0 += r0[j]
            r0[j] = s0
            s1 += r1[j]
            r1[j] = s1
            s2 += r2[j]
            r2[j] = s2
            s3 += r3[j]
            r3[j] = s3
        r += 4
    while r < h:
        row = a[r]
        s = np.int64(row[0])
        for j in range(1, w):
            s += row[j]
            row[j] = s
        r += 1


@nb.njit(**_JIT)
def _rows_cumsum_rgb(a: np.ndarray) -> None:
    """In place, along axis 1 of an (H, W, 3) unsigned array, per channel (three register chains a row)."""
    h, w, _ = a.shape
    for r in range(h):
        row = a[r]
        s0, s1, s2 = np.int64(row[0, 0]), np.int64(row[0, 1]), np.int64(row[0, 2])
        for j in range(1, w):
            s0 += row[j, 0]
            row[j, 0] = s0
            s1 += row[j, 1]
            row[j, 1] = s1
            s2 += row[j, 2]
            row[j, 2] = s2


@nb.njit(**_JIT)
def _unzigzag_rows_cumsum(a: np.ndarray) -> None:
    """In place on an (H, W) unsigned plane of zig-zag left-delta residuals: the bits they code."""
    h, w = a.shape
    r = 0
    while r + 4 <= h:
        r0, r1, r2, r3 = a[r], a[r + 1], a[r + 2], a[r + 3]
        s0 = s1 = s2 = s3 = np.int64(0)
        for j in range(w):
            v0, v1, v2, v3 = np.int64(r0[j]), np.int64(r1[j]), np.int64(r2[j]), np.int64(r3[j])
            s0 += (v0 >> 1) ^ -(v0 & 1)
            r0[j] = s0
            s1 += (v1 >> 1) ^ -(v1 & 1)
            r1[j] = s1
            s2 += (v2 >> 1) ^ -(v2 & 1)
            r2[j] = s2
            s3 += (v3 >> 1) ^ -(v3 & 1)
            r3[j] = s3
        r += 4
    while r < h:
        row = a[r]
        s = np.int64(0)
        for j in range(w):
            v = np.int64(row[j])
            s += (v >> 1) ^ -(v & 1)
            row[j] = s
        r += 1


@nb.njit(**_JIT)
def _unzigzag_add(r: np.ndarray, p: np.ndarray) -> None:
    """r = unzigzag(r) + p, in place on flat unsigned arrays of one dtype (x's or y's residuals plus the
    bits of their prediction); a loop without a carried value, so it vectorises."""
    for i in range(r.size):
        v = np.int64(r[i])
        r[i] = ((v >> 1) ^ -(v & 1)) + p[i]


@nb.njit(**_JIT)
def _max_magnitude_bits(bits: np.ndarray) -> int:
    """max(bits & 0x7fff) over a flat uint16 array (float16 without its sign): one pass."""
    m = 0
    for i in range(bits.size):
        v = bits[i] & 0x7FFF
        if v > m:
            m = v
    return m


def rows_cumsum(a: np.ndarray) -> np.ndarray:
    """Wrapping running sums along axis 1 of a C-contiguous unsigned (H, W) or (H, W, 3) array, in place."""
    (_rows_cumsum if a.ndim == 2 else _rows_cumsum_rgb)(a)
    return a


def unzigzag_rows_cumsum(a: np.ndarray) -> np.ndarray:
    _unzigzag_rows_cumsum(a)
    return a


def unzigzag_add(r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """In place on C-contiguous ``r``: the bits coded as zig-zag residuals ``r`` of the prediction ``p``."""
    _unzigzag_add(r.reshape(-1), p.reshape(-1))
    return r


def max_magnitude_bits(bits: np.ndarray) -> int:
    return int(_max_magnitude_bits(bits.reshape(-1)))
