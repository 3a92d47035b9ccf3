"""One sample's stored chunks, fetched and checksum-checked but not decoded: decoded whole, or only the pixels
a window keeps.

``ShardReader.fetch`` returns a ``FetchedSample``; ``ShardReader.read`` is ``fetch(...).decode()``. The loader
fetches (that is the I/O, done ahead in threads from an object store) and then decodes only what its crop and
resample keep (``datakit.format.window_decode``): the points at the kept source rows and columns, the image
window, the mask at the kept pixels. Arrays the direct reader does not handle (zarr-read layouts), format-1
chunks and fill-value chunks are decoded whole and then indexed, which gives the same values.

Finite check: ``decode`` rejects a sample with any non-finite point; ``points_window`` rejects one among
the points it decodes (a point outside the window never reaches a batch either way, and ``datakit verify``
decodes every sample whole).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datakit.format.array_passes import all_finite
from datakit.format.shard_direct import DirectArray, ShardCorruptError
from datakit.format.window_decode import (
    PointResiduals,
    check_window,
    decode_image_window,
    decode_points_window,
    point_residuals,
    resample_plane,
    window_of,
)


class FetchedSample:
    """(image, points, mask) chunks of one sample; ``where`` names it in errors (``root/shard[group][index]``).

    ``chunks[i]`` is a ``DirectArray``'s checked payload (or None: the fill value) or, for an array read through
    zarr, the decoded array itself."""

    def __init__(self, where: str, arrays: tuple[Any, Any, Any], index: int, chunks: list[Any]) -> None:
        self.where, self.arrays, self.index, self.chunks = where, arrays, int(index), chunks
        self._image: np.ndarray | None = None  # set by predecode
        self._residuals: PointResiduals | None = None
        self._mask: np.ndarray | None = None

    def predecode(self) -> FetchedSample:
        """Decode now what no window changes (read-ahead threads call it, so that decoding overlaps the
        batch's work as it did when they decoded whole samples): the image and the mask whole, the points'
        entropy stage with z's bits. Windows of it then read these, never change them (a row fetched ahead
        once may serve two positions). Damage raises here, as it would when decoding."""
        self._image, self._mask = self._whole(0), self._whole(2)
        a, c = self.arrays[1], self.chunks[1]
        if isinstance(a, DirectArray) and a.kind == "points" and c is not None:
            try:
                self._residuals = point_residuals(c, a.shape[1:], a.dtype, decode_z=True)
            except ValueError as exc:
                raise a.undecodable(self.index, exc) from exc
        return self

    @property
    def shapes(self) -> tuple[tuple[int, ...], ...]:
        return tuple(tuple(a.shape[1:]) for a in self.arrays)

    @property
    def dtypes(self) -> tuple[np.dtype, ...]:
        return tuple(np.dtype(a.dtype) for a in self.arrays)

    def _whole(self, i: int) -> np.ndarray:
        a, c = self.arrays[i], self.chunks[i]
        return a.decode_payload(self.index, c) if isinstance(a, DirectArray) else np.asarray(c)

    def _non_finite(self, bad: int) -> ShardCorruptError:
        return ShardCorruptError(f"{self.where}: {bad} points decode to non-finite values (damaged shard)")

    def decode(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image uint8 HxWx3, points HxWx3 as stored, mask uint8 HxW), every point checked finite."""
        image, points, mask = (self._whole(i) for i in range(3))
        if not all_finite(points):
            raise self._non_finite(int((~np.isfinite(points)).any(axis=-1).sum()))
        return image, points, mask

    def image_window(self, top: int, left: int, height: int, width: int) -> np.ndarray:
        """The image's (height, width, 3) window at (top, left), C-contiguous."""
        a, c = self.arrays[0], self.chunks[0]
        if self._image is not None:
            return window_of(self._image, top, left, height, width)
        if isinstance(a, DirectArray) and a.kind == "image" and c is not None:
            try:
                return decode_image_window(c, a.shape[1:], top, left, height, width)
            except ValueError as exc:
                raise a.undecodable(self.index, exc) from exc
        return window_of(self._whole(0), top, left, height, width)

    def points_window(self, top: int, left: int, side: int, size: int, flip: bool, out: np.ndarray) -> None:
        """``out`` (3, S, S) in the stored dtype = the points of the side x side window at (top, left),
        resampled to S x S by nearest neighbour, mirrored with X negated if ``flip``, channels first; a
        non-finite point among them is a ``ShardCorruptError``."""
        a, c = self.arrays[1], self.chunks[1]
        if isinstance(a, DirectArray) and a.kind == "points" and c is not None:
            source = self._residuals if self._residuals is not None else c
            try:
                decode_points_window(source, a.shape[1:], a.dtype, top, left, side, size, flip, out)
            except ValueError as exc:
                if "non-finite" in str(exc):
                    raise ShardCorruptError(f"{self.where}: {exc} (damaged shard)") from exc
                raise a.undecodable(self.index, exc) from exc
            return
        points = self._whole(1)
        ut = np.dtype(f"u{points.dtype.itemsize}")
        window = window_of(points.view(ut), top, left, side, side)  # bits: nearest neighbour copies them
        for p in range(3):
            resample_plane(np.ascontiguousarray(window[..., p]), size, flip, out.view(ut)[p])
        if not all_finite(out):
            raise self._non_finite(int((~np.isfinite(out)).any(axis=0).sum()))
        if flip:
            np.negative(out[0], out=out[0])

    def mask_window(self, top: int, left: int, side: int, size: int, flip: bool, out: np.ndarray) -> None:
        """``out`` (S, S) uint8 = the mask byte of the window, resampled and mirrored as ``points_window``."""
        mask = self._mask if self._mask is not None else self._whole(2)
        check_window(*mask.shape, top, left, side, side)
        resample_plane(mask[top : top + side, left : left + side], size, flip, out)


__all__ = ["FetchedSample"]
