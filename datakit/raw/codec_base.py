"""What every file reader of datakit shares: the error that names the file, and the checks that give a missing
file's real cause. Kept apart so the codec modules (``datakit.raw.codecs``, ``datakit.raw.arrayfiles``) import it without
importing each other."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

PathLike = str | os.PathLike[str]

__all__ = ["CodecError", "PathLike", "check_writer_array", "ensure_parent", "read_bytes", "require_file"]


class CodecError(ValueError):
    """A file could not be decoded as the encoding the caller expected. ``str(err)`` is ``"<path>: <reason>"``."""

    def __init__(self, path: PathLike, reason: str) -> None:
        self.path = os.fspath(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self) -> tuple[Any, ...]:
        # Exceptions cross process boundaries (ray / multiprocessing workers); the default reduce would call
        # CodecError(message) with one argument and fail.
        return (type(self), (self.path, self.reason))


def read_bytes(path: PathLike) -> bytes:
    p = Path(path)
    try:
        data = p.read_bytes()
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        require_file(path)  # raises with the precise cause
        raise CodecError(path, "file not found") from None
    except OSError as e:
        raise CodecError(path, f"cannot read file ({e.strerror or e})") from e
    if not data:
        raise CodecError(path, "file is empty")
    return data


def require_file(path: PathLike) -> Path:
    """``path`` as a Path when it is a readable regular file; otherwise a :class:`CodecError` with the real
    cause (missing, a directory, a dangling link, a device or pipe), not a blanket "file not found"."""
    p = Path(path)
    if p.is_file():
        return p
    if p.is_dir():
        raise CodecError(path, "is a directory, expected a file")
    if p.is_symlink():
        raise CodecError(path, f"dangling symbolic link (points to {os.readlink(p)!r}, which does not exist)")
    if p.exists():
        raise CodecError(path, "not a regular file (a device, pipe or socket)")
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise CodecError(path, f"file not found: {parent} is a file, not a directory")
    raise CodecError(path, "file not found")


def ensure_parent(path: PathLike) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


def check_writer_array(
    path: PathLike, arr: Any, dtype: Any | None, ndims: tuple[int, ...], what: str
) -> np.ndarray:
    """Validate an array handed to a writer; writers must not silently change what the fixture encodes."""
    a = np.asarray(arr)
    if dtype is not None and a.dtype != np.dtype(dtype):
        raise CodecError(path, f"{what}: expected dtype {np.dtype(dtype)}, got {a.dtype}")
    if a.ndim not in ndims:
        raise CodecError(path, f"{what}: expected ndim in {ndims}, got shape {a.shape}")
    if a.size == 0:
        raise CodecError(path, f"{what}: empty array of shape {a.shape}")
    return np.ascontiguousarray(a)
