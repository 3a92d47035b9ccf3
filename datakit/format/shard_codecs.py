"""The chunk codecs of shard format 2: point maps and images in fewer bytes than their raw files.

Measured on 512x512 procedural samples (``pipelines/bench_convert.py``, docs/decisions.md): format 1 stored
points as interleaved float16 + zstd (1.03 MB a sample) and the image as raw bytes + zstd (0.64 MB), 2.7x the
raw PNGs. Both codecs here are lossless on what they are given (the float16 or float32 points, the uint8
image); each is a zarr v3 array -> bytes codec, registered with zarr under its name
(``register_zarr_codecs()``, and found by zarr itself through the ``zarr.codecs`` entry points in
pyproject.toml, so ``zarr.open_group`` reads a shard with no datakit import) so that zarr's own API reads the
same stores, and decoded with plain numpy + numcodecs by the direct reader (``datakit.format.shard_direct``).

``datakit.pointmap`` (chunk (..., H, W, 3), float16 or float32). Per coordinate plane, the float bits (as
unsigned integers of the same width) are predicted:

* z from its left neighbour (piecewise-smooth surfaces);
* x from ``z * rx[column]`` and y from ``z * ry[row]``: for a pinhole camera x / z depends on the column only
  and y / z on the row only, whatever the surface, so the prediction is right to a rounding step; the two
  ratio vectors (least squares over the chunk's points) are stored in the chunk. Any other camera only makes
  the residuals larger, never the result wrong: the decoder recomputes the same prediction bit for bit
  (IEEE float32 multiply and round-to-nearest-even to float16 are exact operations).

Residuals are zig-zag coded (small magnitude -> small unsigned) and compressed with Blosc-zstd: bit-shuffled
for x and y (residuals of a rounding step: only the low bit planes carry anything), byte-shuffled for z.
Measured: 111 kB against 1035 kB for format 1, 198 kB for plain delta + shuffle + zstd.

``datakit.image`` (chunk (..., H, W, C), uint8): ``lossless`` = left-neighbour delta per channel (wrapping
uint8, in the interleaved layout: no transposes) + zstd level 1 (446 kB; zstd level 3: 460 kB, cv2 PNG: 476 kB, WebP lossless: 392 kB at 100x the encode time);
``jpeg:Q`` = opt-in lossy JPEG at quality Q (87 kB at Q = 95).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from datakit.format.array_passes import (
    ChunkDecodeError,
    f16_to_f32,
    f32_to_f16,
    interleave3,
    row_cumsum,
    zstd_decode_into,
)

POINTMAP_CODEC = "datakit.pointmap"
IMAGE_CODEC = "datakit.image"
_PM_MAGIC = b"DKP1"
_IM_MAGIC = b"DKI1"
_PM_HEADER = struct.Struct("<4sBxxxII")  # magic, itemsize, pad, H, W
_IM_HEADER = struct.Struct("<4sBBxxIII")  # magic, mode (0 delta, 1 jpeg), quality, H, W, C
RATIO_LIMIT = 1.0e4  # |x / z| beyond this (a grazing ray) is predicted as 0: keeps the prediction finite
_UINT = {2: np.uint16, 4: np.uint32}
_INT = {2: np.int16, 4: np.int32}
_FLOAT = {2: np.float16, 4: np.float32}


# --- integer helpers ---------------------------------------------------------------------------------------


def _zigzag(r: np.ndarray) -> np.ndarray:
    """Wrapping residual (unsigned) -> zig-zag (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...)."""
    s = r.view(_INT[r.dtype.itemsize])
    n = r.dtype.itemsize * 8 - 1
    return ((s << 1) ^ (s >> n)).view(r.dtype)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    """Inverse of ``_zigzag``, in place on a writable ``z``."""
    one = z.dtype.type(1)
    sign = z & one
    np.negative(sign, out=sign)  # 0 or all ones (unsigned wrap)
    z >>= one
    z ^= sign
    return z


def _blosc(level: int, bit: bool):
    from numcodecs import Blosc, blosc

    # one thread per call: a loader runs one process per core, and Blosc's global thread pool does not
    # survive a fork (numcodecs issue 41); the planes are small, threads would not pay anyway
    blosc.use_threads = False
    return Blosc(cname="zstd", clevel=level, shuffle=Blosc.BITSHUFFLE if bit else Blosc.SHUFFLE, blocksize=0)


# --- point maps --------------------------------------------------------------------------------------------


def _ratios(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares x / z per column and y / z per row over the finite points with z != 0 (float32)."""
    if x.dtype == np.float16:  # exact casts (cv2: ~8x numpy's), so the same values and the same mask
        x, y, z = f16_to_f32(x), f16_to_f32(y), f16_to_f32(z)
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & (z != 0)
    z64 = np.where(ok, z, 0.0).astype(np.float64)
    x64, y64 = np.where(ok, x, 0.0).astype(np.float64), np.where(ok, y, 0.0).astype(np.float64)
    zz = z64 * z64
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        rx = (x64 * z64).sum(0) / np.maximum(zz.sum(0), 1e-300)
        ry = (y64 * z64).sum(1) / np.maximum(zz.sum(1), 1e-300)
    out = []
    for r in (rx, ry):
        r = np.nan_to_num(r, nan=0.0, posinf=0.0, neginf=0.0)
        out.append(np.where(np.abs(r) <= RATIO_LIMIT, r, 0.0).astype(np.float32))
    return out[0], out[1]


def _predict(z32: np.ndarray, ratio: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """The bits of the prediction of x (ratio per column) or y (ratio per row, as a column vector)."""
    with np.errstate(over="ignore", invalid="ignore"):
        pred = z32 * ratio
    if dtype.itemsize == 2:
        pred = f32_to_f16(
            pred
        )  # bit-identical to numpy's astype on a product (see datakit.format.array_passes)
    return pred.view(_UINT[dtype.itemsize])


def encode_points(chunk: np.ndarray, level: int = 3) -> bytes:
    """One chunk of points (..., H, W, 3) -> bytes (see the module docstring)."""
    dtype = np.dtype(chunk.dtype)
    if dtype.kind != "f" or dtype.itemsize not in _UINT or chunk.ndim < 3 or chunk.shape[-1] != 3:
        raise ValueError(f"{POINTMAP_CODEC}: needs (..., H, W, 3) float16/float32, got {chunk.shape} {dtype}")
    h, w = chunk.shape[-3:-1]
    if int(np.prod(chunk.shape[:-3], dtype=np.int64)) != 1:
        raise ValueError(f"{POINTMAP_CODEC}: one point map per chunk, got shape {chunk.shape}")
    planes = np.ascontiguousarray(chunk.reshape(h, w, 3).transpose(2, 0, 1)).astype(dtype.newbyteorder("="))
    x, y, z = planes
    rx, ry = _ratios(x, y, z)
    u = planes.view(_UINT[dtype.itemsize])
    dz = u[2].copy()
    dz[:, 1:] -= u[2][:, :-1]
    z32 = f16_to_f32(z) if dtype.itemsize == 2 else z
    streams = [
        _blosc(level, True).encode(_zigzag(u[0] - _predict(z32, rx[None, :], dtype))),
        _blosc(level, True).encode(_zigzag(u[1] - _predict(z32, ry[:, None], dtype))),
        _blosc(level, False).encode(_zigzag(dz)),
    ]
    parts = [
        _PM_HEADER.pack(_PM_MAGIC, dtype.itemsize, h, w),
        rx.astype("<f4").tobytes(),
        ry.astype("<f4").tobytes(),
    ]
    for s in streams:
        parts += [struct.pack("<I", len(s)), bytes(s)]
    return b"".join(parts)


def decode_points(buf: bytes | memoryview, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """Inverse of ``encode_points``: bytes -> array of ``shape`` (..., H, W, 3) and ``dtype``.

    Decodes straight into the stored dtype (float16 stays float16) in a few passes over preallocated
    planes: the three Blosc streams into one (3, H, W) unsigned buffer; z's zig-zag and left delta undone
    in one compiled pass; the two predictions (the encoder's float32 products, cast by cv2); then one
    compiled pass per plane that undoes x's and y's zig-zag and adds their predictions
    (``datakit.format.kernels``), and one interleave (cv2). ``decode_points_reference`` is the plain version it is tested against.
    """
    from datakit.format.kernels import unzigzag_add, unzigzag_rows_cumsum

    dtype = np.dtype(dtype)
    buf = memoryview(buf)
    h, w, itemsize, pos = _pm_header(buf, shape, dtype)
    rx = np.frombuffer(buf, "<f4", w, pos)
    ry = np.frombuffer(buf, "<f4", h, pos + 4 * w)
    pos += 4 * (w + h)
    ut = _UINT[itemsize]
    planes = np.empty((3, h, w), ut)
    pos = _decode_streams(buf, pos, planes, h, w, itemsize)
    zb = unzigzag_rows_cumsum(planes[2])  # z: the bits were left-delta coded
    fdt = np.dtype(_FLOAT[itemsize])
    z = zb.view(fdt)
    z32 = f16_to_f32(z) if itemsize == 2 else z
    with np.errstate(over="ignore", invalid="ignore"):
        for i, ratio in ((0, rx[None, :]), (1, ry[:, None])):
            pred = np.multiply(z32, ratio, dtype=np.float32)  # the encoder's float32 product, bit for bit
            unzigzag_add(planes[i], (f32_to_f16(pred) if itemsize == 2 else pred).view(ut))
    out = interleave3(planes[0], planes[1], zb)
    return out.view(fdt).reshape(shape) if fdt == dtype else out.view(fdt).astype(dtype).reshape(shape)


def _pm_header(buf: memoryview, shape: tuple[int, ...], dtype: np.dtype) -> tuple[int, int, int, int]:
    """(H, W, itemsize, offset after the header) of a point chunk; ``ChunkDecodeError`` if it is not ours."""
    try:
        magic, itemsize, h, w = _PM_HEADER.unpack_from(buf, 0)
    except struct.error as exc:
        raise ChunkDecodeError(f"{POINTMAP_CODEC}: chunk of {len(buf)} bytes is too short") from exc
    if magic != _PM_MAGIC or itemsize != dtype.itemsize or (h, w) != tuple(shape[-3:-1]):
        raise ChunkDecodeError(
            f"{POINTMAP_CODEC}: chunk header {magic!r} itemsize {itemsize} {h}x{w} does not match "
            f"the array ({dtype}, {shape})"
        )
    if len(buf) < _PM_HEADER.size + 4 * (w + h):
        raise ChunkDecodeError(f"{POINTMAP_CODEC}: chunk of {len(buf)} bytes is too short for its ratios")
    return h, w, itemsize, _PM_HEADER.size


def _decode_streams(buf: memoryview, pos: int, planes: np.ndarray, h: int, w: int, itemsize: int) -> int:
    """The three Blosc residual streams (x, y, z) into ``planes[0..2]``; returns the offset after."""
    blosc = _blosc(0, False)  # decoding needs no parameters; this also pins one thread
    for i in range(3):
        if pos + 4 > len(buf):
            raise ChunkDecodeError(f"{POINTMAP_CODEC}: chunk of {len(buf)} bytes ends inside plane {i}")
        (n,) = struct.unpack_from("<I", buf, pos)
        pos += 4
        # Blosc's 16-byte header holds the decoded size (uint32 LE at byte 4) and its own compressed size (at
        # byte 12), which Blosc trusts as the buffer's end: both are checked before decoding into ``planes[i]``
        ok = n >= 16 and pos + n <= len(buf)
        nbytes, cbytes = struct.unpack_from("<III", buf, pos + 4)[::2] if ok else (-1, -1)
        if nbytes != h * w * itemsize:
            raise ChunkDecodeError(
                f"{POINTMAP_CODEC}: a plane holds {nbytes} bytes, expected {h * w * itemsize}"
            )
        if cbytes != n:
            raise ChunkDecodeError(
                f"{POINTMAP_CODEC}: plane {i}'s stream says it is {cbytes} bytes long, its chunk gives it {n}"
            )
        blosc.decode(buf[pos : pos + n], out=planes[i])
        pos += n
    return pos


def decode_points_reference(buf: bytes | memoryview, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """The straightforward decoder (numpy only, one step per line of the format): the reference that
    ``decode_points`` is tested against."""
    dtype = np.dtype(dtype)
    buf = memoryview(buf)
    h, w, itemsize, pos = _pm_header(buf, shape, dtype)
    rx = np.frombuffer(buf, "<f4", w, pos).astype(np.float32)
    ry = np.frombuffer(buf, "<f4", h, pos + 4 * w).astype(np.float32)
    pos += 4 * (w + h)
    ut = _UINT[itemsize]
    planes = np.empty((3, h, w), ut)
    _decode_streams(buf, pos, planes, h, w, itemsize)
    rx_, ry_, rz_ = (_unzigzag(p.copy()) for p in planes)
    fdt = np.dtype(_FLOAT[itemsize])
    zb = np.cumsum(rz_, axis=1, dtype=ut)
    z32 = zb.view(fdt).astype(np.float32)
    xb = rx_ + _predict(z32, rx[None, :], fdt)
    yb = ry_ + _predict(z32, ry[:, None], fdt)
    out = np.stack([xb, yb, zb], axis=-1).view(fdt)
    return out.astype(dtype, copy=False).reshape(shape)


# --- images ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImageCodecSpec:
    """``lossless`` (default) or ``jpeg:Q`` with 1 <= Q <= 100 (the ``--image-codec`` option)."""

    mode: str = "lossless"
    quality: int = 0

    @classmethod
    def parse(cls, text: str | ImageCodecSpec | None) -> ImageCodecSpec:
        if text is None:
            return cls()
        if isinstance(text, ImageCodecSpec):
            return text
        t = str(text).strip().lower()
        if t in ("", "lossless"):
            return cls()
        if t.startswith("jpeg:") or t == "jpeg":
            q = t.split(":", 1)[1] if ":" in t else "95"
            if not q.isdigit() or not 1 <= int(q) <= 100:
                raise ValueError(f"image codec {text!r}: JPEG quality must be an integer 1..100")
            return cls("jpeg", int(q))
        raise ValueError(f"image codec {text!r}: allowed are 'lossless' (default) and 'jpeg:Q' (Q in 1..100)")

    def __str__(self) -> str:
        return "lossless" if self.mode == "lossless" else f"jpeg:{self.quality}"


def encode_image(chunk: np.ndarray, spec: ImageCodecSpec = ImageCodecSpec()) -> bytes:
    """One image chunk (..., H, W, C) uint8 -> bytes."""
    if chunk.dtype != np.uint8 or chunk.ndim < 3:
        raise ValueError(f"{IMAGE_CODEC}: needs (..., H, W, C) uint8, got {chunk.shape} {chunk.dtype}")
    h, w, c = chunk.shape[-3:]
    img = chunk.reshape(h, w, c)
    if spec.mode == "jpeg":
        import cv2

        if c != 3:
            raise ValueError(f"{IMAGE_CODEC}: JPEG needs 3 channels, got {c}")
        ok, enc = cv2.imencode(
            ".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, spec.quality]
        )
        if not ok:
            raise ValueError(f"{IMAGE_CODEC}: JPEG encoding failed")
        return _IM_HEADER.pack(_IM_MAGIC, 1, spec.quality, h, w, c) + enc.tobytes()
    from numcodecs import Zstd

    d = np.ascontiguousarray(img).copy()
    d[:, 1:] -= img[:, :-1]
    return _IM_HEADER.pack(_IM_MAGIC, 0, 0, h, w, c) + bytes(Zstd(level=1).encode(d))


def decode_image(buf: bytes | memoryview, shape: tuple[int, ...]) -> np.ndarray:
    buf = memoryview(buf)
    try:
        magic, mode, _q, h, w, c = _IM_HEADER.unpack_from(buf, 0)
    except struct.error as exc:
        raise ChunkDecodeError(f"{IMAGE_CODEC}: chunk of {len(buf)} bytes is too short") from exc
    if magic != _IM_MAGIC or (h, w, c) != tuple(shape[-3:]) or mode not in (0, 1):
        raise ChunkDecodeError(
            f"{IMAGE_CODEC}: chunk header {magic!r} {h}x{w}x{c} mode {mode} != array {shape}"
        )
    payload = buf[_IM_HEADER.size :]
    if mode == 1:
        import cv2

        img = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape != (h, w, 3):
            raise ChunkDecodeError(f"{IMAGE_CODEC}: JPEG chunk does not decode to {h}x{w}x3")
        return np.ascontiguousarray(img[..., ::-1]).reshape(shape)
    raw = zstd_decode_into(payload, np.empty((h, w, c), np.uint8), IMAGE_CODEC)
    return row_cumsum(raw).reshape(shape)


# --- zarr v3 codecs ----------------------------------------------------------------------------------------


def _zarr_codecs() -> tuple[type, type]:
    """The zarr ArrayBytesCodec classes (built lazily: importing zarr starts nothing, but costs ~0.3 s)."""
    global _CODECS
    if _CODECS is not None:
        return _CODECS
    from zarr.abc.codec import ArrayBytesCodec
    from zarr.core.common import parse_named_configuration

    class _Base(ArrayBytesCodec):
        name = ""
        is_fixed_size = False

        def __init__(self, **config: Any) -> None:
            object.__setattr__(self, "config", dict(config))

        @classmethod
        def from_dict(cls, data):
            _, cfg = parse_named_configuration(data, cls.name, require_configuration=False)
            return cls(**(cfg or {}))

        def to_dict(self):
            return {"name": self.name, "configuration": dict(self.config)}

        def __eq__(self, other) -> bool:
            return type(self) is type(other) and self.config == other.config

        def __hash__(self) -> int:
            return hash((self.name, tuple(sorted(self.config.items()))))

        def compute_encoded_size(self, input_byte_length, _chunk_spec):
            raise NotImplementedError(f"{self.name} is variable-size")

        async def _decode_single(self, chunk_bytes, chunk_spec):
            arr = self._decode(chunk_bytes.as_numpy_array().tobytes(), chunk_spec)
            return chunk_spec.prototype.nd_buffer.from_ndarray_like(arr)

        async def _encode_single(self, chunk_array, chunk_spec):
            data = self._encode(chunk_array.as_ndarray_like())
            return chunk_spec.prototype.buffer.from_bytes(data)

    class PointMapCodec(_Base):
        name = POINTMAP_CODEC

        def _encode(self, arr):
            return encode_points(np.asarray(arr), int(self.config.get("level", 3)))

        def _decode(self, data, spec):
            return decode_points(data, spec.shape, spec.dtype.to_native_dtype())

    class ImageCodec(_Base):
        name = IMAGE_CODEC

        def _encode(self, arr):
            return encode_image(np.asarray(arr), ImageCodecSpec.parse(self.config.get("mode", "lossless")))

        def _decode(self, data, spec):
            return decode_image(data, spec.shape)

    # named as the entry points name them (module:attribute, see __getattr__)
    for cls in (PointMapCodec, ImageCodec):
        cls.__qualname__ = cls.__name__
    from zarr.registry import register_codec

    register_codec(POINTMAP_CODEC, PointMapCodec)
    register_codec(IMAGE_CODEC, ImageCodec)
    _CODECS = (PointMapCodec, ImageCodec)
    return _CODECS


_CODECS: tuple[type, type] | None = None
_CODEC_NAMES = ("PointMapCodec", "ImageCodec")


def __getattr__(name: str) -> type:
    """``PointMapCodec`` / ``ImageCodec``: the zarr codec classes, built on first use.

    The ``zarr.codecs`` entry points in pyproject.toml name them, so zarr finds the codecs of a format-2 shard
    where datakit is installed, without a datakit import by the user: zarr imports this module (numpy only:
    no zarr work, no torch, no OpenCV at import) and takes the attribute, which builds and registers the
    classes once. The entry point, ``register_zarr_codecs()`` and the shard writer all register the same two
    class objects under the same names, so zarr never sees two implementations of one codec."""
    if name in _CODEC_NAMES:
        return _zarr_codecs()[_CODEC_NAMES.index(name)]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def register_zarr_codecs() -> None:
    """Register ``datakit.pointmap`` and ``datakit.image`` with zarr, so that plain ``zarr.open_group`` reads
    format-2 shards (``datakit.format.shards`` does this itself before it hands a shard to zarr)."""
    _zarr_codecs()


def zarr_codecs(points_level: int = 3, image: ImageCodecSpec = ImageCodecSpec()) -> tuple[Any, Any]:
    """Registered codec instances (points, image) for ``create_array(serializer=...)``."""
    pm, im = _zarr_codecs()
    return pm(level=points_level), im(mode=str(image))
