"""Compiled loops (numba) of the window decoders (``datakit.format.window_decode``): the running sums of the
format-2 codecs, run only over the rows a window keeps and only up to its last column.

A training sample at 512 from a 720 x 1280 source keeps a 720 x 720 window resampled to 512 x 512, or a
512 x 512 native crop: the running sums (left deltas of z and of the image) must start at column 0, but no
row outside the window and no column after it needs them. Both loops walk four rows side by side (four
register chains instead of one latency-bound chain through memory), as ``datakit.format.kernels`` does, and
are exact by construction: wrapping sums of unsigned words (int64 in the loop, truncated when stored).
"""

from __future__ import annotations

import numba as nb
import numpy as np

_JIT = {"cache": True, "nogil": True, "boundscheck": False}


@nb.njit(**_JIT)
def _unzigzag_cumsum_rows(plane: np.ndarray, rows: np.ndarray, ncols: int) -> None:
    """Undo zig-zag and left delta in place on ``plane[rows, :ncols]`` (rows sorted, distinct), four rows side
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
