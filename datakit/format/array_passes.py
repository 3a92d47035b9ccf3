"""Exact, fast array passes for the shard decoders (``datakit.format.shard_codecs``, ``datakit.format.shard_direct``).

Each one replaces a plain numpy pass that profiling found slow, and each is bit-identical to that pass (the
tests compare them: tests/test_shard_decode.py): running sums along rows as compiled loops with four rows
side by side (``datakit.format.kernels``) instead of one latency-bound chain per row, float16 <-> float32
casts and the (3, H, W) -> (H, W, 3) interleave in cv2 (SIMD; numpy's float16 casts are scalar), zstd
decoded straight into the caller's array, and a one-pass finite check on float16 bits. Where cv2 cannot do
a cast exactly (an OpenCV without float16 arithmetic, which arrived in OpenCV 5), numpy's cast is used:
``_cv2_float16()`` checks once per process.
"""

from __future__ import annotations

import numpy as np


class ChunkDecodeError(ValueError):
    """A stored chunk does not decode to what its header says (a damaged or foreign chunk)."""


_CV2_F16: bool | None = None


def _cv2_float16() -> bool:
    """Whether cv2 casts float16 <-> float32 exactly as numpy does (checked once on ties, subnormals,
    overflow, infinities and quiet NaNs; False where this OpenCV has no float16 arithmetic)."""
    global _CV2_F16
    if _CV2_F16 is None:
        try:
            import cv2

            h = np.arange(2**16, dtype=np.uint32).astype(np.uint16).view(np.float16).reshape(256, 256)
            quiet = ~(np.isnan(h) & ((h.view(np.uint16) & 0x0200) == 0))
            f = h.astype(np.float32)
            with np.errstate(over="ignore", invalid="ignore"):
                ties = (f[:, :-1].astype(np.float64) + f[:, 1:]) / 2  # midpoints of neighbouring float16s
                t32 = np.nan_to_num(ties.astype(np.float32), nan=1.0)
                ok = np.array_equal(
                    cv2.multiply(h, 1.0, dtype=cv2.CV_32F).view(np.uint32)[quiet], f.view(np.uint32)[quiet]
                ) and np.array_equal(
                    cv2.multiply(t32, 1.0, dtype=cv2.CV_16F).view(np.uint16),
                    t32.astype(np.float16).view(np.uint16),
                )
            _CV2_F16 = bool(ok)
        except Exception:  # noqa: BLE001 - no float16 in this OpenCV: numpy's casts
            _CV2_F16 = False
    return _CV2_F16


def row_cumsum(a: np.ndarray) -> np.ndarray:
    """Wrapping running sums along axis 1 of an unsigned (H, W) or (H, W, C) array: the result
    is bit-identical to ``np.cumsum(a, axis=1, dtype=a.dtype)`` (``a`` may be overwritten).

    Why not ``np.cumsum``: a running sum along a row is one dependency chain per row and channel through
    memory (~1.5 ns per element). The compiled loop (``datakit.format.kernels``) keeps each chain's sum in a
    register and walks four rows side by side: 5x on a 512 x 512 plane, 3x on an (H, W, 3) image. Other
    layouts (C != 3, not C-contiguous) take numpy's.
    """
    if a.flags.c_contiguous and a.dtype.kind == "u" and (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        from datakit.format.kernels import rows_cumsum

        return rows_cumsum(a)
    return np.cumsum(a, axis=1, dtype=a.dtype, out=a)


def f16_to_f32(a: np.ndarray) -> np.ndarray:
    """float16 -> float32, exact (cv2: ~8x numpy's cast). cv2 returns a signalling NaN quiet; the point
    decoder only multiplies the result, and a float32 multiply quiets it either way."""
    if not _cv2_float16():
        return a.astype(np.float32)
    import cv2

    return cv2.multiply(a, 1.0, dtype=cv2.CV_32F)


def f32_to_f16(a: np.ndarray) -> np.ndarray:
    """float32 -> float16, round to nearest even, bit-identical to numpy's ``astype`` on every quiet value
    (all 2^32 float32 patterns compared once: only the signalling NaNs differ, and a product is never one;
    the tests check ties, the subnormal range and the overflow edge); cv2 is ~8x numpy's cast."""
    if not _cv2_float16():
        with np.errstate(over="ignore", invalid="ignore"):
            return a.astype(np.float16)
    import cv2

    return cv2.multiply(a, 1.0, dtype=cv2.CV_16F)


def interleave3(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Three unsigned (H, W) planes -> (H, W, 3) interleaved (cv2.merge: a pure copy of the bits, ~4x
    numpy's stack and ~6x a compiled loop's strided stores); 32-bit words travel as int32, which cv2 moves
    untouched."""
    import cv2

    if x.itemsize == 2:
        return cv2.merge([x, y, z])
    return cv2.merge([x.view(np.int32), y.view(np.int32), z.view(np.int32)]).view(x.dtype)


def all_finite(points: np.ndarray) -> bool:
    """True if no coordinate is inf or NaN: the reader's guard against a damaged chunk. For float16, on the
    bits (exponent all ones = inf or NaN): ``max(bits & 0x7fff) < 0x7c00``, one compiled pass over a
    contiguous array (numpy's two passes otherwise, ~7x ``np.isfinite`` on float16); float32 uses
    ``np.isfinite``."""
    if points.dtype == np.float16:
        bits = points.view(np.uint16)
        if bits.size == 0:
            return True
        if bits.flags.c_contiguous:
            from datakit.format.kernels import max_magnitude_bits

            return max_magnitude_bits(bits) < 0x7C00
        return int(np.bitwise_and(bits, 0x7FFF).max()) < 0x7C00
    return bool(np.isfinite(points).all())


def zstd_decode_into(payload: bytes | memoryview, out: np.ndarray, what: str) -> np.ndarray:
    """A zstd frame decoded straight into ``out`` (no intermediate bytes object). The frame must hold
    exactly ``out.nbytes`` bytes (read from its header, where numcodecs writes it: decoding into a larger
    ``out`` would leave it partly unwritten, silently), else ``ChunkDecodeError`` naming ``what``."""
    from numcodecs import Zstd

    size = zstd_content_size(memoryview(payload))
    if size == -1:  # a frame without a content size (not numcodecs'): decode, then compare
        try:
            data = memoryview(Zstd().decode(payload)).cast("B")
        except (RuntimeError, ValueError) as exc:
            raise ChunkDecodeError(f"{what}: chunk does not decode ({exc})") from exc
        size = data.nbytes
        if size == out.nbytes:
            out.reshape(-1).view(np.uint8)[:] = np.frombuffer(data, np.uint8)
            return out
    if size != out.nbytes:
        raise ChunkDecodeError(f"{what}: chunk holds {size} bytes (zstd frame header), expected {out.nbytes}")
    try:
        Zstd().decode(payload, out=out)
    except (RuntimeError, ValueError) as exc:  # a damaged frame
        raise ChunkDecodeError(f"{what}: chunk does not decode ({exc})") from exc
    return out


def zstd_content_size(buf: memoryview) -> int:
    """The content size in a zstd frame header (RFC 8878 sec. 3.1.1.1); -1 if absent or not a frame."""
    if len(buf) < 6 or bytes(buf[:4]) != b"\x28\xb5\x2f\xfd":
        return -1
    fhd = buf[4]
    fcs_flag, single, dict_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    pos = 5 + (0 if single else 1) + (0, 1, 2, 4)[dict_flag]
    n = (1 if single else 0, 2, 4, 8)[fcs_flag]
    if n == 0 or len(buf) < pos + n:
        return -1
    v = int.from_bytes(buf[pos : pos + n], "little")
    return v + 256 if n == 2 else v
