"""OpenCV's ``INTER_AREA`` downscale of a uint8 RGB image, bit for bit, in 0.6x of OpenCV's time.

Stage 2 resamples half of its 720 x 1280 windows from 720 x 720 to 512 x 512 by area (antialiased), and
OpenCV does that non-integer scale in scalar code (2.3 ms at 512, the loader's largest single step). This is
the same algorithm (OpenCV's ``resizeArea_``: per source pixel a float32 weight per overlapped output pixel
from ``computeResizeAreaTab``, a horizontal then a vertical weighted sum in float32, rounded half to even
and saturated) with the same operations in the same order, so every output byte is OpenCV's; it is faster
because each output pixel's two or three horizontal taps are unrolled (a tap of weight 0 adds an exact 0)
and each source row's horizontal sums are made once, not once per output row it overlaps (1.4 ms alone,
about 1.9 inside the loader where the caches are shared with the decoders).

OpenCV takes another algorithm for integer scale factors (``resizeAreaFast_``): those go to ``cv2.resize``,
as does everything when a once-per-process check finds this OpenCV's result differs on a probe image (a
newer OpenCV may change its algorithm; the loader then stays exactly OpenCV's, only slower).
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numba as nb
import numpy as np

_JIT = {"cache": True, "nogil": True, "boundscheck": False}


def _area_tab(ssize: int, dsize: int) -> list[tuple[int, int, np.float32]]:
    """(output index, source index, weight) in OpenCV's order (``computeResizeAreaTab``, scale in double)."""
    scale = 1.0 / (dsize / ssize)  # OpenCV: inv_scale = dsize / ssize, scale = 1 / inv_scale
    tab = []
    for dx in range(dsize):
        fsx1 = dx * scale
        fsx2 = fsx1 + scale
        cell = min(scale, ssize - fsx1)
        sx1, sx2 = math.ceil(fsx1), math.floor(fsx2)
        sx2 = min(sx2, ssize - 1)
        sx1 = min(sx1, sx2)
        if sx1 - fsx1 > 1e-3:
            tab.append((dx, sx1 - 1, np.float32((sx1 - fsx1) / cell)))
        for sx in range(sx1, sx2):
            tab.append((dx, sx, np.float32(1.0 / cell)))
        if fsx2 - sx2 > 1e-3:
            tab.append((dx, sx2, np.float32(min(min(fsx2 - sx2, 1.0), cell) / cell)))
    return tab


@lru_cache(maxsize=64)
def _x_taps(ssize: int, dsize: int) -> tuple[np.ndarray, np.ndarray]:
    """Per output column, its taps (source column x 3, weight), padded with weight-0 taps to a fixed count."""
    per: list[list[tuple[int, np.float32]]] = [[] for _ in range(dsize)]
    for dx, sx, a in _area_tab(ssize, dsize):
        per[dx].append((sx, a))
    n = max(len(p) for p in per)
    index, weight = np.zeros((n, dsize), np.int64), np.zeros((n, dsize), np.float32)
    for dx, p in enumerate(per):
        for k in range(n):
            sx, a = p[k] if k < len(p) else (p[-1][0], np.float32(0.0))
            index[k, dx], weight[k, dx] = 3 * sx, a
    return index, weight


@lru_cache(maxsize=64)
def _y_tab(ssize: int, dsize: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tab = _area_tab(ssize, dsize)
    return (
        np.array([t[0] for t in tab], np.int64),
        np.array([t[1] for t in tab], np.int64),
        np.array([t[2] for t in tab], np.float32),
    )


@nb.njit(**_JIT)
def _row_sums(src_row: np.ndarray, index: np.ndarray, weight: np.ndarray, buf: np.ndarray) -> None:
    """One source row's horizontal weighted sums per output pixel and channel (OpenCV's order: first tap,
    then each further tap added). Two- and three-tap tables (every downscale by less than 2x and 3x) run as
    one unrolled loop per channel, which vectorises; any other as a loop over the taps."""
    n, dw = index.shape
    if n == 2 or n == 3:
        for c in range(3):
            for d in range(dw):
                b = np.float32(src_row[index[0, d] + c]) * weight[0, d]
                b = b + np.float32(src_row[index[1, d] + c]) * weight[1, d]
                if n == 3:
                    b = b + np.float32(src_row[index[2, d] + c]) * weight[2, d]
                buf[3 * d + c] = b
        return
    for d in range(dw):
        i, a = index[0, d], weight[0, d]
        b0 = np.float32(src_row[i]) * a
        b1 = np.float32(src_row[i + 1]) * a
        b2 = np.float32(src_row[i + 2]) * a
        for k in range(1, n):
            i, a = index[k, d], weight[k, d]
            b0 = b0 + np.float32(src_row[i]) * a
            b1 = b1 + np.float32(src_row[i + 1]) * a
            b2 = b2 + np.float32(src_row[i + 2]) * a
        buf[3 * d] = b0
        buf[3 * d + 1] = b1
        buf[3 * d + 2] = b2


@nb.njit(**_JIT)
def _store(acc: np.ndarray, out_row: np.ndarray) -> None:
    for k in range(acc.size):
        out_row[k] = min(255, max(0, np.int64(np.rint(acc[k]))))


@nb.njit(**_JIT)
def _area(src, xi, xw, yd, ys, yw, out) -> None:
    """``out`` (dh, dw, 3) = the area resample of ``src`` (h, w, 3), both uint8 C-contiguous."""
    n = out.shape[1] * 3
    buf = np.empty(n, np.float32)
    acc = np.zeros(n, np.float32)
    prev, cur = yd[0], -1
    for j in range(yd.size):
        beta, dy, sy = yw[j], yd[j], ys[j]
        if sy != cur:  # a source row overlapping two output rows is summed once
            _row_sums(src[sy].reshape(-1), xi, xw, buf)
            cur = sy
        if dy != prev:
            _store(acc, out[prev].reshape(-1))
            for k in range(n):
                acc[k] = beta * buf[k]
            prev = dy
        else:
            for k in range(n):
                acc[k] = acc[k] + beta * buf[k]
    _store(acc, out[prev].reshape(-1))


def _integer_scale(ssize: int, dsize: int) -> bool:
    scale = 1.0 / (dsize / ssize)
    return abs(scale - round(scale)) < np.finfo(float).eps


def _compiled_area(img: np.ndarray, height: int, width: int) -> np.ndarray:
    h, w = img.shape[:2]
    out = np.empty((height, width, 3), np.uint8)
    xi, xw = _x_taps(w, width)
    _area(img, xi, xw, *_y_tab(h, height), out)
    return out


_MATCHES_CV2: bool | None = None


def _matches_cv2() -> bool:
    """Whether this OpenCV's area resampling is the algorithm above (checked once per process on probes)."""
    global _MATCHES_CV2
    if _MATCHES_CV2 is None:
        rng = np.random.default_rng(0)
        ok = True
        for (h, w), (dh, dw) in (((97, 131), (64, 50)), ((720, 720), (512, 512)), ((45, 33), (32, 32))):
            probe = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            ref = cv2.resize(probe, (dw, dh), interpolation=cv2.INTER_AREA)
            ok = ok and np.array_equal(_compiled_area(probe, dh, dw), ref)
        _MATCHES_CV2 = bool(ok)
    return _MATCHES_CV2


def area_resize(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """``cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)`` for a uint8 (h, w, 3) image no
    smaller than the output: the same bytes (compiled where OpenCV's generic algorithm applies)."""
    h, w = img.shape[:2]
    generic = (
        img.ndim == 3
        and img.shape[2] == 3
        and img.dtype == np.uint8
        and h >= height
        and w >= width
        and (h, w) != (height, width)
        and not (_integer_scale(w, width) and _integer_scale(h, height))
    )
    if not generic or not _matches_cv2():
        return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return _compiled_area(np.ascontiguousarray(img), height, width)


__all__ = ["area_resize"]
