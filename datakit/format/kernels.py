"""Compiled loops (numba) for the format-2 decoders: the passes numpy can only do in several sweeps or as
one latency-bound chain per row (``datakit.format.array_passes`` wraps them; docs/decisions.md says why numba).

Every kernel works on unsigned words with wrapping arithmetic, so it is exact by construction: values are
widened to int64 inside the loop and truncated back to the array's width when stored, which is arithmetic
modulo 2^bits, the same as numpy's ``cumsum(..., dtype=a.dtype)`` and ``+`` on unsigned arrays. Running sums
keep their accumulator in a register and walk rows side by side (four for a plane, two for an interleaved
image: independent chains instead of one load-add-store chain through memory): 5x numpy's cumsum on a
512 x 512 plane, 3x on an interleaved image. The image's runs only over a window's rows and up to its last
column when asked (``datakit.format.window_decode``), and so does z's.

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
def _row_window_sums_rgb(row, o, left, end) -> None:
    s0, s1, s2 = np.int64(0), np.int64(0), np.int64(0)
    for j in range(left):
        s0 += row[j, 0]
        s1 += row[j, 1]
        s2 += row[j, 2]
    for j in range(left, end):
        s0 += row[j, 0]
        o[j - left, 0] = s0
        s1 += row[j, 1]
        o[j - left, 1] = s1
        s2 += row[j, 2]
        o[j - left, 2] = s2


@nb.njit(**_JIT)
def _window_rows_cumsum_rgb(delta, top, left, height, width, out) -> None:
    """``out`` (height, width, 3) = the running sums along rows of ``delta`` (H, W, 3) uint8 (the image's left
    deltas), on rows [top, top + height) and columns [left, left + width); sums start at column 0. Two rows
    side by side (six chains)."""
    end = left + width
    i = 0
    while i + 2 <= height:
        a, b = delta[top + i], delta[top + i + 1]
        oa, ob = out[i], out[i + 1]
        a0, a1, a2 = np.int64(0), np.int64(0), np.int64(0)
        b0, b1, b2 = np.int64(0), np.int64(0), np.int64(0)
        for j in range(left):
            a0 += a[j, 0]
            a1 += a[j, 1]
            a2 += a[j, 2]
            b0 += b[j, 0]
            b1 += b[j, 1]
            b2 += b[j, 2]
        for j in range(left, end):
            k = j - left
            a0 += a[j, 0]
            oa[k, 0] = a0
            a1 += a[j, 1]
            oa[k, 1] = a1
            a2 += a[j, 2]
            oa[k, 2] = a2
            b0 += b[j, 0]
            ob[k, 0] = b0
            b1 += b[j, 1]
            ob[k, 1] = b1
            b2 += b[j, 2]
            ob[k, 2] = b2
        i += 2
    if i < height:
        _row_window_sums_rgb(delta[top + i], out[i], left, end)


@nb.njit(**_JIT)
def _unzigzag_cumsum_rows(plane: np.ndarray, rows: np.ndarray, ncols: int) -> None:
    """Undo zig-zag and left delta in place on ``plane[rows, :ncols]`` (rows distinct), four rows side
    by side (four register chains instead of one latency-bound chain)."""
    n = rows.size
    g = 0
    while g + 4 <= n:
        a0, a1, a2, a3 = plane[rows[g]], plane[rows[g + 1]], plane[rows[g + 2]], plane[rows[g + 3]]
        s0 = s1 = s2 = s3 = np.int64(0)
        for j in range(ncols):
            v0, v1, v2, v3 = np.int64(a0[j]), np.int64(a1[j]), np.int64(a2[j]), np.int64(a3[j])
            s0 += (v0 >> 1) ^ -(v0 & 1)
            a0[j] = s0
            s1 += (v1 >> 1) ^ -(v1 & 1)
            a1[j] = s1
            s2 += (v2 >> 1) ^ -(v2 & 1)
            a2[j] = s2
            s3 += (v3 >> 1) ^ -(v3 & 1)
            a3[j] = s3
        g += 4
    while g < n:
        a = plane[rows[g]]
        s = np.int64(0)
        for j in range(ncols):
            v = np.int64(a[j])
            s += (v >> 1) ^ -(v & 1)
            a[j] = s
        g += 1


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
    if a.ndim == 2:
        _rows_cumsum(a)
    else:  # the window kernel over the whole image, in place (each sum is stored after its byte is read)
        _window_rows_cumsum_rgb(a, 0, 0, a.shape[0], a.shape[1], a)
    return a


def unzigzag_rows_cumsum(
    a: np.ndarray, rows: np.ndarray | None = None, ncols: int | None = None
) -> np.ndarray:
    """In place on an (H, W) unsigned plane of zig-zag left-delta residuals: the bits they code, on ``rows``
    (distinct; default every row) up to column ``ncols`` (default W)."""
    h, w = a.shape
    _unzigzag_cumsum_rows(a, np.arange(h) if rows is None else rows, w if ncols is None else int(ncols))
    return a


def unzigzag_add(r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """In place on C-contiguous ``r``: the bits coded as zig-zag residuals ``r`` of the prediction ``p``."""
    _unzigzag_add(r.reshape(-1), p.reshape(-1))
    return r


def max_magnitude_bits(bits: np.ndarray) -> int:
    return int(_max_magnitude_bits(bits.reshape(-1)))
