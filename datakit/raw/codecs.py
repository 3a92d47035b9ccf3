"""Readers (and fixture writers) for the raw on-disk encodings of the training datasets.

Every reader turns "the file is missing / truncated / not what the dataset promises" into a
:class:`CodecError` naming the file, so a converter crawling millions of frames fails with a message that says
*which* file broke instead of a bare ``NoneType`` from OpenCV or a libpng warning. The writers exist so tests can
author fixtures in exactly the dataset's own encoding (byte order, channel order, storage transposition).

Conventions: images come back in RGB(A) order (OpenCV's BGR is an implementation detail kept inside this module);
arrays are C-contiguous; float depth comes back as float32. Paths may be ``str`` or ``os.PathLike`` and may contain
non-ASCII characters (OpenCV's ``imread`` cannot open those on every platform, so files are read as bytes and
decoded with ``imdecode``). The array containers (HDF5, MATLAB, PFM) live in :mod:`datakit.raw.arrayfiles` and the
shared error and file checks in :mod:`datakit.raw.codec_base`; both are re-exported here, so ``datakit.raw.codecs`` stays
the one import for every reader.
"""

from __future__ import annotations

import gzip
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import OpenEXR

from datakit.raw.arrayfiles import (
    read_hdf5,
    read_mat,
    read_pfm,
    write_hdf5,
    write_mat_v5,
    write_mat_v73,
    write_pfm,
)
from datakit.raw.codec_base import CodecError, PathLike, require_file
from datakit.raw.codec_base import check_writer_array as _as_array
from datakit.raw.codec_base import ensure_parent as _ensure_parent
from datakit.raw.codec_base import read_bytes as _read_bytes
from datakit.raw.jpeg import decode_jpeg_bgr

__all__ = [
    "CodecError",
    "exr_channels",
    "read_exr",
    "read_exr_channel",
    "read_hdf5",
    "read_image_rgb",
    "read_json",
    "read_json_gz",
    "read_mat",
    "read_npy",
    "read_pfm",
    "read_png_float16",
    "read_png_float32_rgba",
    "read_png_labels_rgb",
    "read_png_rgb",
    "read_png_u8",
    "read_png_u16",
    "require_file",
    "write_exr",
    "write_hdf5",
    "write_json",
    "write_json_gz",
    "write_mat_v5",
    "write_mat_v73",
    "write_npy",
    "write_pfm",
    "write_png_float16",
    "write_png_float32_rgba",
    "write_png_rgb",
    "write_png_u8",
    "write_png_u16",
]


# ---------------------------------------------------------------------------------------------------------------
# PNG / JPEG via OpenCV

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_JPEG_SIG = b"\xff\xd8\xff"


def _decode_image(path: PathLike, data: bytes | None = None) -> tuple[np.ndarray, bytes]:
    """Decode with IMREAD_UNCHANGED: keeps bit depth and alpha, and ignores EXIF rotation so the pixel grid
    matches the depth map that was rendered for it."""
    if data is None:
        data = _read_bytes(path)
    if data.startswith(_JPEG_SIG):  # libjpeg's warnings are errors (datakit.raw.jpeg says why)
        return decode_jpeg_bgr(path, data), data
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        kind = "PNG" if data.startswith(_PNG_SIG) else "JPEG" if data.startswith(_JPEG_SIG) else "image"
        raise CodecError(path, f"cannot decode {kind} (truncated, corrupt or unsupported format)")
    return img, data


def _bgr_to_rgb(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3 and img.shape[2] == 3:
        return np.ascontiguousarray(img[..., ::-1])
    if img.ndim == 3 and img.shape[2] == 4:
        return np.ascontiguousarray(img[..., [2, 1, 0, 3]])
    return img


def _to_rgb3(path: PathLike, img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8:
        raise CodecError(
            path, f"expected an 8-bit image, got {img.dtype} (use read_png_u16 for 16-bit files)"
        )
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[..., None], 3, axis=2))
    if img.ndim == 3 and img.shape[2] == 1:
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return np.ascontiguousarray(img[..., 2::-1])  # BGR(A) -> RGB, alpha dropped
    raise CodecError(path, f"unexpected image shape {img.shape}")


def _encode_png(path: PathLike, img: np.ndarray) -> None:
    p = _ensure_parent(path)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise CodecError(path, "OpenCV failed to encode PNG")
    p.write_bytes(buf.tobytes())


def read_png_rgb(path: PathLike) -> np.ndarray:
    """8-bit colour image (PNG or JPEG) as uint8 (H, W, 3) RGB; grayscale is replicated, alpha dropped."""
    img, _ = _decode_image(path)
    return _to_rgb3(path, img)


def read_image_rgb(path: PathLike) -> np.ndarray:
    """Alias of :func:`read_png_rgb` for call sites that read JPEG photos (SceneNet ``photo/*.jpg``)."""
    return read_png_rgb(path)


def write_png_rgb(path: PathLike, rgb: np.ndarray) -> None:
    """Write uint8 (H, W, 3) RGB as PNG."""
    a = _as_array(path, rgb, np.uint8, (3,), "write_png_rgb")
    if a.shape[2] != 3:
        raise CodecError(path, f"write_png_rgb: expected (H, W, 3), got {a.shape}")
    _encode_png(path, np.ascontiguousarray(a[..., ::-1]))


def read_png_labels_rgb(path: PathLike) -> np.ndarray:
    """Class/instance colour map (e.g. VKITTI2 classSegmentation) as uint8 (H, W, 3) RGB.

    Same as :func:`read_png_rgb` but refuses JPEG (lossy colours would silently map to wrong classes) and a
    single-channel file (a class-id or grey map, not colours: replicated to grey RGB, no class colour matches).
    """
    img, data = _decode_image(path)
    if not data.startswith(_PNG_SIG):
        raise CodecError(path, "label colour maps must be lossless PNG; file is not a PNG")
    if img.ndim == 2 or img.shape[2] == 1:
        raise CodecError(
            path, f"label colour map has 1 channel (shape {list(img.shape)}); expected an RGB(A) colour PNG"
        )
    return _to_rgb3(path, img)


def _png_color_type(data: bytes) -> int | None:
    # IHDR is always the first chunk: 8 sig + 4 len + 4 type + 4 w + 4 h + 1 bit depth, then colour type.
    if data.startswith(_PNG_SIG) and len(data) > 25 and data[12:16] == b"IHDR":
        return data[25]
    return None


def read_png_u8(path: PathLike) -> np.ndarray:
    """8-bit label map / mask as uint8 (H, W) or (H, W, C) with channels in RGB(A) order.

    Palette PNGs return their palette *indices* (what a label map means), not the expanded colours OpenCV
    would give.
    """
    data = _read_bytes(path)
    if _png_color_type(data) == 3:
        return _read_palette_indices(path, data)
    img, _ = _decode_image(path, data)
    if img.dtype != np.uint8:
        raise CodecError(path, f"expected an 8-bit PNG, got {img.dtype}")
    return _bgr_to_rgb(img)


def _read_palette_indices(path: PathLike, data: bytes) -> np.ndarray:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - PIL ships with the venv
        raise CodecError(path, "palette PNG needs Pillow to read its indices") from None
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            if im.mode != "P":
                raise CodecError(path, f"expected palette PNG, Pillow reports mode {im.mode}")
            return np.ascontiguousarray(np.array(im, dtype=np.uint8))
    except CodecError:
        raise
    except Exception as e:
        raise CodecError(path, f"cannot decode palette PNG ({e})") from e


def write_png_u8(path: PathLike, arr: np.ndarray) -> None:
    """Write uint8 (H, W), (H, W, 3) RGB or (H, W, 4) RGBA as PNG."""
    a = _as_array(path, arr, np.uint8, (2, 3), "write_png_u8")
    if a.ndim == 3 and a.shape[2] not in (1, 3, 4):
        raise CodecError(path, f"write_png_u8: unsupported channel count {a.shape[2]}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    _encode_png(path, np.ascontiguousarray(_bgr_to_rgb(a)))  # RGB<->BGR swap is its own inverse


def read_png_u16(path: PathLike, allow_u8: bool = False) -> np.ndarray:
    """16-bit single-channel PNG as uint16 (H, W) (VKITTI2 cm depth, SceneNet mm depth, OmniWorld depth).

    An 8-bit file is an error unless ``allow_u8`` (then values are kept, not rescaled): an 8-bit file where 16-bit
    depth is expected usually means a wrong folder, and rescaling would hide it.
    """
    img, _ = _decode_image(path)
    if img.ndim == 3:
        if img.shape[2] != 1:
            raise CodecError(path, f"expected a single-channel PNG, got {img.shape[2]} channels")
        img = img[..., 0]
    if img.dtype == np.uint8 and allow_u8:
        return img.astype(np.uint16)
    if img.dtype != np.uint16:
        raise CodecError(path, f"expected a 16-bit PNG, got {img.dtype}")
    return np.ascontiguousarray(img)


def write_png_u16(path: PathLike, arr: np.ndarray) -> None:
    """Write uint16 (H, W) as a 16-bit grayscale PNG."""
    a = _as_array(path, arr, np.uint16, (2,), "write_png_u16")
    _encode_png(path, a)


def read_png_float16(path: PathLike) -> np.ndarray:
    """Dynamic Replica depth: uint16 PNG whose values are float16 bit patterns -> float32 (H, W)."""
    raw = read_png_u16(path)
    return raw.astype("<u2", copy=False).view("<f2").astype(np.float32)


def write_png_float16(path: PathLike, arr: np.ndarray) -> None:
    """Inverse of :func:`read_png_float16` (values are rounded to float16)."""
    a = _as_array(path, arr, None, (2,), "write_png_float16")
    if not np.issubdtype(a.dtype, np.floating):
        raise CodecError(path, f"write_png_float16: expected a float array, got {a.dtype}")
    write_png_u16(path, np.ascontiguousarray(a.astype("<f2").view("<u2")).astype(np.uint16))


_BGRA = "bgra"


def _check_channel_order(path: PathLike, channel_order: str) -> str:
    order = channel_order.lower()
    if sorted(order) != sorted(_BGRA):
        raise CodecError(path, f"channel_order must be a permutation of 'rgba', got {channel_order!r}")
    return order


def read_png_float32_rgba(path: PathLike, channel_order: str = "bgra") -> np.ndarray:
    """TartanAir v2 / TartanGround depth: float32 packed in the 4 bytes of an RGBA8 PNG -> float32 (H, W).

    ``channel_order[i]`` names the PNG channel that holds byte ``i`` (least significant first) of the
    little-endian float. The default ``"bgra"`` is the datasets' own convention: their reader views OpenCV's
    BGRA buffer as ``'<f4'`` directly, so on disk B = byte 0, G = byte 1, R = byte 2, A = byte 3
    (float 1.5 = bytes 00 00 C0 3F is stored as R=C0, G=00, B=00, A=3F). ``"rgba"`` reads files that put the
    bytes in the PNG's own R, G, B, A order.
    """
    order = _check_channel_order(path, channel_order)
    img, _ = _decode_image(path)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 4:
        raise CodecError(path, f"expected an 8-bit 4-channel PNG, got {img.dtype} shape {img.shape}")
    idx = [_BGRA.index(c) for c in order]  # img is in OpenCV's B,G,R,A channel order
    packed = np.ascontiguousarray(img[..., idx])
    return packed.view("<f4")[..., 0].astype(np.float32)


def write_png_float32_rgba(path: PathLike, arr: np.ndarray, channel_order: str = "bgra") -> None:
    """Inverse of :func:`read_png_float32_rgba` (lossless, NaN/inf bit patterns kept)."""
    order = _check_channel_order(path, channel_order)
    a = _as_array(path, arr, None, (2,), "write_png_float32_rgba")
    if not np.issubdtype(a.dtype, np.floating):
        raise CodecError(path, f"write_png_float32_rgba: expected a float array, got {a.dtype}")
    le_bytes = np.ascontiguousarray(a.astype("<f4"))[..., None].view(np.uint8)  # (H, W, 4), byte 0 first
    bgra = np.empty_like(le_bytes)
    for byte_i, ch in enumerate(order):
        bgra[..., _BGRA.index(ch)] = le_bytes[..., byte_i]
    _encode_png(path, bgra)


# ---------------------------------------------------------------------------------------------------------------
# OpenEXR (python package >= 3.x, ``OpenEXR.File`` API)


def _open_exr(path: PathLike, header_only: bool = False) -> Any:
    p = require_file(path)
    try:
        # separate_channels=True: one 2-D array per channel name. The default packs R,G,B(,A) into one "RGB"/"RGBA"
        # entry, which would make channel look-ups depend on which other channels happen to exist.
        with p.open("rb") as fh:
            return OpenEXR.File(fh, separate_channels=True, header_only=header_only)
    except Exception as e:
        raise CodecError(path, f"cannot read EXR (truncated, corrupt or not an EXR file): {e}") from e


def exr_channels(path: PathLike, part: int = 0) -> list[str]:
    """Channel names of an EXR part, sorted (reads only the header)."""
    f = _open_exr(path, header_only=True)
    if part >= len(f.parts):
        raise CodecError(path, f"EXR has {len(f.parts)} part(s), part {part} requested")
    return sorted(c.name for c in f.parts[part].header["channels"])


def read_exr(path: PathLike, channels: Sequence[str] | None = None, part: int = 0) -> dict[str, np.ndarray]:
    """Channels of one EXR part as ``{name: (H, W) array}``; HALF/FLOAT channels come back float32.

    UINT channels (object ids) are returned as uint32 so large ids are not rounded by float32.
    ``channels=None`` returns all; a requested channel that is absent raises :class:`CodecError` listing the
    available names (e.g. Synscapes ``Z`` vs MVS-Synth ``Y``).
    """
    if isinstance(channels, str):
        channels = [channels]
    f = _open_exr(path)
    if part >= len(f.parts):
        raise CodecError(path, f"EXR has {len(f.parts)} part(s), part {part} requested")
    available = f.parts[part].channels
    names = sorted(available) if channels is None else list(channels)
    missing = [n for n in names if n not in available]
    if missing:
        raise CodecError(path, f"missing EXR channel(s) {missing}; available: {sorted(available)}")
    out: dict[str, np.ndarray] = {}
    for n in names:
        px = np.asarray(available[n].pixels)
        if px.ndim != 2:
            raise CodecError(path, f"EXR channel {n!r} has unexpected shape {px.shape}")
        if px.dtype.kind == "f":
            px = px.astype(np.float32, copy=False)
        out[n] = np.ascontiguousarray(px)
    return out


def read_exr_channel(path: PathLike, name: str, part: int = 0) -> np.ndarray:
    """One EXR channel as a 2-D array (float32 for HALF/FLOAT)."""
    return read_exr(path, [name], part=part)[name]


def write_exr(path: PathLike, channels: Mapping[str, np.ndarray], half: bool = False) -> None:
    """Write a single-part scanline EXR (ZIP) with arbitrary channel names.

    2-D float arrays are stored FLOAT (or HALF with ``half=True``); uint32 arrays are stored UINT. A 3-D array
    under ``"RGB"``/``"RGBA"`` (or ``"layer.RGB"``) is split into R, G, B(, A) channels, which is what the
    packed view of the OpenEXR package writes too.
    """
    if not channels:
        raise CodecError(path, "write_exr: no channels given")
    flat: dict[str, np.ndarray] = {}
    shape: tuple[int, ...] | None = None
    for name, arr in channels.items():
        a = np.asarray(arr)
        prefix, _, base = name.rpartition(".")
        if a.ndim == 3 and base in ("RGB", "RGBA") and a.shape[2] == len(base):
            for i, c in enumerate(base):
                flat[f"{prefix}.{c}" if prefix else c] = a[..., i]
            continue
        if a.ndim != 2:
            raise CodecError(path, f"write_exr: channel {name!r} must be 2-D, got shape {a.shape}")
        flat[name] = a
    for name, a in flat.items():
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise CodecError(path, f"write_exr: channel {name!r} has shape {a.shape}, expected {shape}")
        if a.dtype == np.uint32:
            flat[name] = np.ascontiguousarray(a)
        elif np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer) or a.dtype == bool:
            # contiguous copies: the package misreads strided arrays
            flat[name] = np.ascontiguousarray(a.astype(np.float16 if half else np.float32))
        else:
            raise CodecError(path, f"write_exr: channel {name!r} has unsupported dtype {a.dtype}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    p = _ensure_parent(path)
    try:
        OpenEXR.File(header, flat).write(str(p))
    except Exception as e:
        raise CodecError(path, f"cannot write EXR: {e}") from e


# ---------------------------------------------------------------------------------------------------------------
# NumPy


def read_npy(path: PathLike, mmap: bool = False) -> np.ndarray:
    """``.npy`` array (TartanAir v1 depth); pickled object arrays and ``.npz`` archives are refused.

    The payload must be exactly what the header promises: ``np.load`` ignores bytes after the array, so a file
    with extra (appended or mis-concatenated) data would otherwise load silently, and a short one fails with a
    reshape message that does not say "truncated".
    """
    p = require_file(path)
    _check_npy_size(p, path)
    try:
        arr = np.load(p, allow_pickle=False, mmap_mode="r" if mmap else None)
    except Exception as e:
        raise CodecError(path, f"cannot read .npy (truncated, corrupt or pickled): {e}") from e
    if not isinstance(arr, np.ndarray):
        if hasattr(arr, "close"):
            arr.close()
        raise CodecError(path, f"expected a single .npy array, got {type(arr).__name__} (an .npz archive?)")
    return arr


def _check_npy_size(p: Path, path: PathLike) -> None:
    """Header-declared payload size == bytes after the header (for non-object dtypes)."""
    try:
        with p.open("rb") as fh:
            if fh.read(6) != b"\x93NUMPY":
                return  # not an .npy (an .npz zip, garbage): np.load gives the precise error
            fh.seek(0)
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            else:  # 2.0 and 3.0 share the 4-byte header length
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            header_end = fh.tell()
    except Exception as e:  # noqa: BLE001 - any header problem is reported as one
        raise CodecError(path, f"cannot read .npy header (truncated or corrupt): {e}") from e
    if dtype.hasobject:
        return  # refused by np.load(allow_pickle=False) with its own message
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    actual = p.stat().st_size - header_end
    if actual < expected:
        raise CodecError(
            path,
            f"truncated .npy: header promises {dtype} {list(shape)} = {expected} bytes, file has {actual}",
        )
    if actual > expected:
        raise CodecError(
            path,
            f".npy has {actual - expected} bytes after its {dtype} {list(shape)} array "
            f"({expected} bytes): appended or corrupt data",
        )


def write_npy(path: PathLike, arr: np.ndarray) -> None:
    p = _ensure_parent(path)
    np.save(p, np.asarray(arr), allow_pickle=False)


# ---------------------------------------------------------------------------------------------------------------
# JSON


def read_json(path: PathLike) -> Any:
    """UTF-8 JSON file."""
    data = _read_bytes(path)
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CodecError(path, f"invalid JSON: {e}") from e


def read_json_gz(path: PathLike) -> Any:
    """Gzip-compressed JSON (Dynamic Replica ``frame_annotations_*.jgz``)."""
    data = _read_bytes(path)
    try:
        text = gzip.decompress(data)
    except (OSError, EOFError, gzip.BadGzipFile) as e:
        raise CodecError(path, f"invalid or truncated gzip stream: {e}") from e
    try:
        return json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CodecError(path, f"invalid JSON inside gzip: {e}") from e


def write_json(path: PathLike, obj: Any) -> None:
    p = _ensure_parent(path)
    p.write_text(json.dumps(obj, indent=1), encoding="utf-8")


def write_json_gz(path: PathLike, obj: Any) -> None:
    p = _ensure_parent(path)
    p.write_bytes(gzip.compress(json.dumps(obj).encode("utf-8")))
