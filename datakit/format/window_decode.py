"""Decode only what a window keeps: a format-2 chunk's square window, resampled by nearest neighbour to S x S.

The loader resamples each sample to S x S from a square source window (``datakit.load.augment``): a crop,
then nearest neighbour for the points and the mask (OpenCV's ``INTER_NEAREST_EXACT``), and area or linear
for the image. The whole-sample decoder (``decode_points``) undoes zig-zag, left delta and prediction on
every pixel, and the loader then crops, resamples and splits. Here the entropy-decoded residual planes are
resampled first (nearest neighbour moves values, so it commutes with every per-pixel step) and the
per-pixel steps run on the S x S kept pixels only; z's running sums, which need the columns left of a kept
one, run only on the kept rows up to the window's last column (``datakit.format.kernels``).

``decode_points_window(buf, ..., top, left, side, size, flip, out)`` is bit for bit ``decode_points``, the
window, ``cv2.resize(..., INTER_NEAREST_EXACT)``, a mirror with X negated if ``flip``, and the channels moved
first (the tests compare them). ``decode_image_window`` decodes the image's window into a contiguous array
(which OpenCV also resamples faster than a strided view). A non-finite point among those decoded is a
``ChunkDecodeError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from datakit.format.array_passes import (
    ChunkDecodeError,
    all_finite,
    f16_to_f32,
    f32_to_f16,
    zstd_decode_into,
)
from datakit.format.shard_codecs import (
    _IM_HEADER,
    _IM_MAGIC,
    IMAGE_CODEC,
    POINTMAP_CODEC,
    _decode_streams,
    _pm_header,
    decode_image,
)

_UINT = {2: np.uint16, 4: np.uint32}
_SIGN = {2: np.uint16(0x8000), 4: np.uint32(0x80000000)}
NEAREST = cv2.INTER_NEAREST_EXACT


@lru_cache(maxsize=256)
def nearest_index(side: int, size: int) -> np.ndarray:
    """The source index (0 .. side - 1) of each output index (0 .. size - 1) under ``INTER_NEAREST_EXACT``
    from ``side`` to ``size`` pixels: OpenCV's own map, read off a resized index vector (read-only)."""
    src = np.arange(side, dtype=np.int32)[None, :]
    idx = cv2.resize(src, (size, 1), interpolation=NEAREST)[0].astype(np.int64)
    idx.setflags(write=False)
    return idx


def check_window(h: int, w: int, top: int, left: int, height: int, width: int) -> None:
    if not (0 <= top and 0 <= left and height > 0 and width > 0 and top + height <= h and left + width <= w):
        raise ValueError(f"window {height}x{width} at ({top}, {left}) is not inside the {h}x{w} array")


def resample_plane(win: np.ndarray, size: int, flip: bool, out: np.ndarray) -> None:
    """``out`` (S x S) = one plane's side x side window ``win`` resampled by nearest neighbour, mirrored if
    ``flip``: what the loader does to the points and the mask."""
    if win.shape[0] != size:
        cv2.resize(win, (size, size), dst=out, interpolation=NEAREST)
    else:
        np.copyto(out, win)
    if flip:
        cv2.flip(out, 1, dst=out)


@dataclass
class PointResiduals:
    """A point chunk after its entropy decoding: the ratio vectors and the three residual planes (3, H, W),
    z's decoded to bits already when ``z_decoded`` (else its rows are decoded in place, as needed)."""

    rx: np.ndarray
    ry: np.ndarray
    planes: np.ndarray
    z_decoded: bool

    @property
    def itemsize(self) -> int:
        return self.planes.dtype.itemsize


def point_residuals(
    buf: bytes | memoryview, shape: tuple[int, ...], dtype: np.dtype, decode_z: bool = False
) -> PointResiduals:
    """The window-independent part of decoding a ``datakit.pointmap`` chunk (the loader's read-ahead threads
    do it): Blosc, and with ``decode_z`` z's zig-zag and running sums over the whole plane."""
    from datakit.format.kernels import unzigzag_rows_cumsum

    dtype = np.dtype(dtype)
    buf = memoryview(buf)
    h, w, itemsize, pos = _pm_header(buf, shape, dtype)
    rx = np.frombuffer(buf, "<f4", w, pos)
    ry = np.frombuffer(buf, "<f4", h, pos + 4 * w)
    planes = np.empty((3, h, w), _UINT[itemsize])
    _decode_streams(buf, pos + 4 * (w + h), planes, h, w, itemsize)
    if decode_z:
        unzigzag_rows_cumsum(planes[2])
    return PointResiduals(rx, ry, planes, decode_z)


def decode_points_window(
    buf: bytes | memoryview | PointResiduals,
    shape: tuple[int, ...],
    dtype: np.dtype,
    top: int,
    left: int,
    side: int,
    size: int,
    flip: bool,
    out: np.ndarray,
) -> np.ndarray:
    """The points of a ``datakit.pointmap`` chunk (or of its ``point_residuals``, which are not changed) in
    the side x side window at (top, left), resampled to size x size by nearest neighbour and mirrored with X
    negated if ``flip``, into ``out`` (3, S, S) of the stored ``dtype``, channels first. Raises
    ``ChunkDecodeError`` for a chunk that is not ours or a non-finite point among the S x S."""
    from datakit.format.kernels import unzigzag_rows_cumsum

    dtype = np.dtype(dtype)
    res = buf if isinstance(buf, PointResiduals) else point_residuals(buf, shape, dtype)
    h, w = res.planes.shape[1:]
    itemsize = res.itemsize
    if itemsize != dtype.itemsize or (h, w) != tuple(shape[-3:-1]):
        raise ChunkDecodeError(f"{POINTMAP_CODEC}: residuals {res.planes.shape} do not match {shape} {dtype}")
    check_window(h, w, top, left, side, side)
    ut = _UINT[itemsize]
    if out.shape != (3, size, size) or out.dtype.itemsize != itemsize or not out.flags.c_contiguous:
        raise ValueError(
            f"out must be C-contiguous (3, {size}, {size}) of {dtype}, got {out.shape} {out.dtype}"
        )
    idx = nearest_index(side, size)
    rows, cols = top + idx, left + idx
    planes = res.planes
    if not res.z_decoded:  # our own planes: z's bits on the kept rows only, in place
        unzigzag_rows_cumsum(planes[2], np.unique(rows), left + side)
    bits = out.view(ut)
    for p in range(3):
        resample_plane(planes[p, top : top + side, left : left + side], size, flip, bits[p])
    _add_predictions(bits, res.rx[cols[::-1] if flip else cols], res.ry[rows], itemsize)
    finite = all_finite(out.view(np.float16 if itemsize == 2 else np.float32))
    if not finite:
        view = out.view(np.float16 if itemsize == 2 else np.float32)
        bad = int((~np.isfinite(view)).any(axis=0).sum())
        raise ChunkDecodeError(f"{POINTMAP_CODEC}: {bad} points decode to non-finite values")
    if flip:
        np.bitwise_xor(bits[0], _SIGN[itemsize], out=bits[0])
    return out


def _add_predictions(bits: np.ndarray, rx: np.ndarray, ry: np.ndarray, itemsize: int) -> None:
    """x and y from their zig-zag residuals (``bits[0]``, ``bits[1]``) plus their predictions from z
    (``bits[2]``, decoded): the encoder's float32 products ``z * rx[column]`` and ``z * ry[row]``, cast as it
    cast them (``datakit.format.shard_codecs``)."""
    from datakit.format.kernels import unzigzag_add

    z = bits[2].view(np.float16 if itemsize == 2 else np.float32)
    z32 = f16_to_f32(z) if itemsize == 2 else z
    with np.errstate(over="ignore", invalid="ignore"):
        for p, ratio in ((0, rx[None, :]), (1, ry[:, None])):
            pred = np.multiply(z32, ratio, dtype=np.float32)  # the encoder's float32 product, bit for bit
            unzigzag_add(bits[p], (f32_to_f16(pred) if itemsize == 2 else pred).view(bits.dtype))


def decode_image_window(
    buf: bytes | memoryview, shape: tuple[int, ...], top: int, left: int, height: int, width: int
) -> np.ndarray:
    """The (height, width, C) window at (top, left) of a ``datakit.image`` chunk, C-contiguous: the same
    values as ``decode_image(buf, shape)[top:top + height, left:left + width]``."""
    from datakit.format.kernels import _window_rows_cumsum_rgb

    buf = memoryview(buf)
    header = _IM_HEADER.unpack_from(buf, 0) if len(buf) >= _IM_HEADER.size else None
    if header is None or header[0] != _IM_MAGIC or header[1] != 0 or tuple(header[3:]) != tuple(shape[-3:]):
        # JPEG chunks and chunks that are not ours (decode_image says why)
        return window_of(decode_image(buf, shape).reshape(shape[-3:]), top, left, height, width)
    h, w, c = header[3:]
    check_window(h, w, top, left, height, width)
    if c != 3:
        return window_of(decode_image(buf, shape).reshape(shape[-3:]), top, left, height, width)
    delta = zstd_decode_into(buf[_IM_HEADER.size :], np.empty((h, w, c), np.uint8), IMAGE_CODEC)
    out = np.empty((height, width, c), np.uint8)
    _window_rows_cumsum_rgb(delta, top, left, height, width, out)
    return out


def window_of(img: np.ndarray, top: int, left: int, height: int, width: int) -> np.ndarray:
    """The window of a decoded (H, W, ...) array, as a contiguous copy."""
    h, w = img.shape[:2]
    check_window(h, w, top, left, height, width)
    return np.ascontiguousarray(img[top : top + height, left : left + width])


__all__ = [
    "PointResiduals",
    "decode_image_window",
    "decode_points_window",
    "nearest_index",
    "point_residuals",
    "resample_plane",
    "window_of",
]
