"""Readers (and fixture writers) for array container files: HDF5 (Hypersim), MATLAB v5 / v7.3 (EDEN, NYUv2) and
PFM. Same contract as :mod:`datakit.raw.codecs` (which re-exports them): every failure is a :class:`CodecError`
naming the file; arrays come back C-contiguous, float16 as float32."""

from __future__ import annotations

import datetime as _dt
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import scipy.io

from datakit.raw.codec_base import CodecError, PathLike, require_file
from datakit.raw.codec_base import check_writer_array as _as_array
from datakit.raw.codec_base import ensure_parent as _ensure_parent
from datakit.raw.codec_base import read_bytes as _read_bytes

__all__ = ["read_hdf5", "read_mat", "read_pfm", "write_hdf5", "write_mat_v5", "write_mat_v73", "write_pfm"]


# ---------------------------------------------------------------------------------------------------------------
# HDF5 (Hypersim)


def read_hdf5(path: PathLike, key: str = "dataset") -> np.ndarray:
    """Dataset ``key`` of an HDF5 file; float16 (Hypersim ``depth_meters``/``color``) comes back float32."""
    p = require_file(path)
    try:
        with h5py.File(p, "r") as f:
            if key not in f:
                raise CodecError(path, f"missing HDF5 key {key!r}; available: {sorted(f.keys())}")
            node = f[key]
            if not isinstance(node, h5py.Dataset):
                raise CodecError(path, f"HDF5 key {key!r} is a group, not a dataset")
            arr = np.asarray(node[()])
    except CodecError:
        raise
    except Exception as e:
        raise CodecError(path, f"cannot read HDF5 (truncated, corrupt or not HDF5): {e}") from e
    if arr.dtype == np.float16:
        arr = arr.astype(np.float32)
    return np.ascontiguousarray(arr)


def write_hdf5(
    path: PathLike, arr: np.ndarray, key: str = "dataset", compression: str | None = "gzip"
) -> None:
    """Write one array under ``key`` (dtype kept: pass float16 to mimic Hypersim)."""
    p = _ensure_parent(path)
    a = np.asarray(arr)
    with h5py.File(p, "w") as f:
        f.create_dataset(key, data=a, compression=compression if a.ndim > 0 else None)


# ---------------------------------------------------------------------------------------------------------------
# MATLAB .mat (EDEN): v5 via scipy, v7.3 (HDF5 with a 512-byte MATLAB userblock) via h5py

_MAT_HEADER_LEN = 128
_MAT_USERBLOCK = 512
_HDF5_SIG = b"\x89HDF\r\n\x1a\n"

_MATLAB_CLASS = {
    np.dtype(np.float64): "double",
    np.dtype(np.float32): "single",
    np.dtype(np.int8): "int8",
    np.dtype(np.uint8): "uint8",
    np.dtype(np.int16): "int16",
    np.dtype(np.uint16): "uint16",
    np.dtype(np.int32): "int32",
    np.dtype(np.uint32): "uint32",
    np.dtype(np.int64): "int64",
    np.dtype(np.uint64): "uint64",
    np.dtype(bool): "logical",
}


def _mat_version(p: Path, head: bytes) -> str:
    """'7.3' (HDF5) or '5' (v5/v7, also tried for level-4 files, which have no header) from the header bytes,
    never from the extension."""
    if head.startswith(_HDF5_SIG):
        return "7.3"
    if len(head) >= _MAT_HEADER_LEN and head.startswith(b"MATLAB"):
        endian = head[126:128]
        if endian not in (b"IM", b"MI"):
            raise CodecError(p, f"unrecognised MAT header endian marker {endian!r}")
        v = int.from_bytes(head[124:126], "little" if endian == b"IM" else "big")
        if v == 0x0200:
            return "7.3"
        if v == 0x0100:
            return "5"
        raise CodecError(p, f"unsupported MAT version field 0x{v:04x}")
    if h5py.is_hdf5(p):  # HDF5 behind a non-MATLAB userblock
        return "7.3"
    return "5"


def read_mat(path: PathLike, key: str | None = None) -> np.ndarray | dict[str, np.ndarray]:
    """Variables of a MATLAB file: ``key`` -> that array, ``None`` -> ``{name: array}`` of all variables.

    v7.3 files store arrays column-major, so h5py sees them transposed; they are transposed back so a v7.3 file
    and a v5 file holding the same MATLAB variable give the same (rows, cols) array. Arrays are at least 2-D
    (MATLAB's own shape; scipy's ``squeeze_me`` is not used, for the same reason).
    """
    p = require_file(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(_MAT_HEADER_LEN)
    except OSError as e:
        raise CodecError(path, f"cannot read file ({e})") from e
    if not head:
        raise CodecError(path, "file is empty")
    version = _mat_version(p, head)
    variables = _read_mat_v73(p, path) if version == "7.3" else _read_mat_v5(p, path)
    if key is None:
        return variables
    if key not in variables:
        raise CodecError(path, f"missing MAT variable {key!r}; available: {sorted(variables)}")
    return variables[key]


def _read_mat_v5(p: Path, path: PathLike) -> dict[str, np.ndarray]:
    try:
        raw = scipy.io.loadmat(p, squeeze_me=False, struct_as_record=True)
    except Exception as e:
        raise CodecError(
            path, f"cannot read MAT file as v4/v5 (truncated, corrupt or not a .mat): {e}"
        ) from e
    return {k: v for k, v in raw.items() if not k.startswith("__")}


def _read_mat_v73(p: Path, path: PathLike) -> dict[str, Any]:
    try:
        with h5py.File(p, "r") as f:
            return _h5_group_to_dict(f, path)
    except CodecError:
        raise
    except Exception as e:
        raise CodecError(path, f"cannot read MAT v7.3 / HDF5 (truncated or corrupt): {e}") from e


def _h5_group_to_dict(group: h5py.Group, path: PathLike) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, node in group.items():
        if name.startswith("#"):  # '#refs#', '#subsystem#': MATLAB internals
            continue
        if isinstance(node, h5py.Group):
            out[name] = _h5_group_to_dict(node, path)  # struct: fields as a dict
        else:
            out[name] = _h5_matlab_array(node)
    return out


def _attr_str(node: h5py.Dataset, name: str) -> str | None:
    v = node.attrs.get(name)
    if v is None:
        return None
    if isinstance(v, bytes | np.bytes_):
        return v.decode("ascii", "replace")
    return str(v)


def _h5_matlab_array(ds: h5py.Dataset) -> Any:
    cls = _attr_str(ds, "MATLAB_class")
    data = np.asarray(ds[()])
    if "MATLAB_empty" in ds.attrs and int(np.asarray(ds.attrs["MATLAB_empty"]).ravel()[0]):
        # empty arrays are stored as their (column-major) dims
        dims = tuple(int(d) for d in np.asarray(data).ravel()[::-1]) or (0, 0)
        return np.zeros(dims, dtype=np.float64)
    if data.dtype.names and set(data.dtype.names) == {"real", "imag"}:
        data = data["real"] + 1j * data["imag"]
    if data.ndim >= 2:
        data = data.T  # column-major storage -> MATLAB (row, col, ...) order
    elif data.ndim == 1:
        data = data[None, :]
    else:
        data = data.reshape(1, 1)
    if cls == "char":
        return "".join(chr(c) for c in np.asarray(data, dtype=np.uint16).ravel())
    if cls == "logical":
        data = data.astype(bool)
    return np.ascontiguousarray(data)


def write_mat_v5(path: PathLike, variables: Mapping[str, Any], compress: bool = False) -> None:
    """MATLAB v5 file via scipy (1-D arrays become 1xN rows, like MATLAB)."""
    p = _ensure_parent(path)
    scipy.io.savemat(p, dict(variables), format="5", do_compression=compress, oned_as="row")


def _mat73_header() -> bytes:
    now = _dt.datetime.now().strftime("%a %b %d %H:%M:%S %Y")
    text = f"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: {now} HDF5 schema 1.00 .".encode("ascii")
    text = text[:116].ljust(116, b" ")
    subsys = b"\x00" * 8
    version = (0x0200).to_bytes(2, "little")
    return (text + subsys + version + b"IM").ljust(_MAT_USERBLOCK, b"\x00")


def write_mat_v73(path: PathLike, variables: Mapping[str, Any]) -> None:
    """MATLAB v7.3 file: HDF5 with MATLAB's 512-byte header userblock, arrays stored transposed (column-major)
    with ``MATLAB_class`` attributes, as MATLAB's ``save -v7.3`` does for numeric and logical arrays."""
    p = _ensure_parent(path)
    with h5py.File(p, "w", userblock_size=_MAT_USERBLOCK, libver="earliest") as f:
        for name, value in variables.items():
            a = np.asarray(value)
            if a.dtype not in _MATLAB_CLASS:
                raise CodecError(path, f"write_mat_v73: variable {name!r} has unsupported dtype {a.dtype}")
            if a.ndim == 0:
                a = a.reshape(1, 1)
            elif a.ndim == 1:
                a = a[None, :]
            cls = _MATLAB_CLASS[a.dtype]
            stored = np.ascontiguousarray(a.T.astype(np.uint8) if cls == "logical" else a.T)
            ds = f.create_dataset(name, data=stored)
            ds.attrs["MATLAB_class"] = np.bytes_(cls)
            if cls == "logical":
                ds.attrs["MATLAB_int_decode"] = np.int32(1)
    with p.open("r+b") as fh:
        fh.write(_mat73_header())


# ---------------------------------------------------------------------------------------------------------------
# PFM

_PFM_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+([-+]?[0-9.]+(?:[eE][-+]?\d+)?)")


def read_pfm(path: PathLike) -> np.ndarray:
    """PFM as float32 (H, W) (``Pf``) or (H, W, 3) (``PF``), rows top-to-bottom.

    The sign of the scale field gives the byte order (negative = little-endian); PFM stores the bottom row
    first. The data offset is taken as ``file size - W*H*C*4`` and the gap after the header must be 1-2
    whitespace bytes, which accepts both ``\\n`` and ``\\r\\n`` writers and catches truncation exactly.
    """
    data = _read_bytes(path)
    m = _PFM_HEADER.match(data[:256])
    if m is None:
        raise CodecError(path, "not a PFM file (header must be 'PF'/'Pf', width, height, scale)")
    magic, w, h, scale_s = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4)
    try:
        scale = float(scale_s)
    except ValueError:
        raise CodecError(path, f"bad PFM scale field {scale_s!r}") from None
    if w <= 0 or h <= 0 or scale == 0.0:
        raise CodecError(path, f"bad PFM header: width={w} height={h} scale={scale}")
    c = 3 if magic == b"PF" else 1
    n_bytes = w * h * c * 4
    offset = len(data) - n_bytes
    gap = data[m.end() : offset] if offset >= m.end() else b""
    if offset < m.end() + 1:
        raise CodecError(path, f"truncated PFM: {len(data) - m.end()} bytes after header, need {n_bytes}+1")
    if not (1 <= len(gap) <= 2 and gap.isspace()):
        raise CodecError(path, f"PFM size mismatch: expected {n_bytes} data bytes for {w}x{h}x{c}")
    dtype = "<f4" if scale < 0 else ">f4"
    arr = np.frombuffer(data, dtype=dtype, count=w * h * c, offset=offset)
    arr = arr.reshape((h, w, c) if c == 3 else (h, w))[::-1]
    return np.ascontiguousarray(arr.astype(np.float32))


def write_pfm(path: PathLike, arr: np.ndarray, little_endian: bool = True) -> None:
    """Write float (H, W) or (H, W, 3) as PFM; scale magnitude 1."""
    a = _as_array(path, arr, None, (2, 3), "write_pfm")
    if a.ndim == 3 and a.shape[2] != 3:
        raise CodecError(path, f"write_pfm: expected (H, W) or (H, W, 3), got {a.shape}")
    h, w = a.shape[:2]
    magic = "PF" if a.ndim == 3 else "Pf"
    scale = -1.0 if little_endian else 1.0
    body = np.ascontiguousarray(a[::-1].astype("<f4" if little_endian else ">f4")).tobytes()
    p = _ensure_parent(path)
    p.write_bytes(f"{magic}\n{w} {h}\n{scale}\n".encode("ascii") + body)
