"""Read-only numpy arrays in one shared memory file, so that every DataLoader worker reads the rank's copy.

Why: a stream's row index is the biggest thing a loader holds (6.2 M rows of the paper's stage-2 mixture:
about 400 MB), and every worker of every rank would otherwise hold it again: a spawned worker unpickles its
own copy, and a forked one slowly copies the pages that reference counts and the allocator touch. Here the
arrays live in one anonymous in-memory file (``memfd_create``; an unlinked temporary file where the platform
has none), mapped read-only with ``MAP_SHARED``. A forked worker inherits the mapping (nothing to copy, and
read-only pages are never copied on write); a spawned one receives the file descriptor while it is being
spawned (``multiprocessing.reduction.DupFd``: what ``multiprocessing`` itself does for its shared heap) and maps
the same pages. Pickled any other way (a checkpoint, ``copy.deepcopy``) the arrays travel by value and land
in a new file of their own.

``SharedArraysWriter`` writes the arrays one after another (one of them may be appended to in pieces, so a
column read in record batches is never held twice); ``StringColumn`` is a column of strings over two of them
(offsets + UTF-8 bytes), one ``str`` made per lookup and none held per row.
"""

from __future__ import annotations

import mmap
import os
import tempfile
import weakref
from typing import Any

import numpy as np

_ALIGN = 64


def _new_file(name: str) -> int:
    """An anonymous file in memory (Linux), else an unlinked temporary file; returns its descriptor."""
    if hasattr(os, "memfd_create"):
        try:
            return os.memfd_create(name, os.MFD_CLOEXEC)
        except OSError:
            pass  # e.g. a seccomp profile without memfd_create: a temporary file does the same job
    fd, path = tempfile.mkstemp(prefix=f"{name}-")
    os.unlink(path)
    return fd


class SharedArraysWriter:
    """Writes named arrays into a new shared file, in order; ``finish()`` maps them as ``SharedArrays``."""

    def __init__(self, name: str = "datakit-arrays") -> None:
        self._fd = _new_file(name)
        self._size = 0
        self._layout: dict[str, tuple[int, str, int]] = {}  # name -> (byte offset, dtype, count)
        self._open: str | None = None  # the array that ``extend`` appends to

    def _write(self, data: memoryview) -> None:
        done = 0
        while done < len(data):
            done += os.pwrite(self._fd, data[done:], self._size + done)
        self._size += len(data)

    def begin(self, name: str, dtype: np.dtype | type) -> None:
        """Start array ``name``: ``extend`` appends to it until the next ``begin`` or ``add``."""
        if name in self._layout:
            raise ValueError(f"array {name!r} written twice")
        pad = -self._size % _ALIGN
        if pad:
            self._write(memoryview(bytes(pad)))
        self._layout[name] = (self._size, np.dtype(dtype).str, 0)
        self._open = name

    def extend(self, values: np.ndarray) -> None:
        """Append ``values`` to the array begun last (converted to its dtype)."""
        if self._open is None:
            raise ValueError("extend() before begin()")
        offset, dtype, count = self._layout[self._open]
        arr = np.ascontiguousarray(values, dtype=np.dtype(dtype)).reshape(-1)
        self._write(memoryview(arr).cast("B"))
        self._layout[self._open] = (offset, dtype, count + arr.size)

    def add(self, name: str, values: np.ndarray) -> None:
        """Write the whole array ``name`` (1-D, its own dtype)."""
        self.begin(name, np.asarray(values).dtype)
        self.extend(values)
        self._open = None

    def finish(self) -> SharedArrays:
        self._open = None
        return SharedArrays(self._fd, self._layout, max(self._size, 1))


class SharedArrays:
    """Named read-only 1-D numpy arrays over one shared mapping (``arrays[name]``); see the module docstring."""

    def __init__(self, fd: int, layout: dict[str, tuple[int, str, int]], size: int) -> None:
        if os.fstat(fd).st_size < size:
            os.ftruncate(fd, size)  # the file is at least as long as the mapping (an empty last array)
        self._fd, self._layout, self._size = fd, dict(layout), size
        self._map = mmap.mmap(fd, size, flags=mmap.MAP_SHARED, prot=mmap.PROT_READ)
        weakref.finalize(self, os.close, fd)  # the mapping outlives the descriptor: views stay valid
        self.arrays: dict[str, np.ndarray] = {
            name: np.frombuffer(self._map, np.dtype(dtype), count, offset)
            for name, (offset, dtype, count) in self._layout.items()
        }

    @property
    def nbytes(self) -> int:
        return self._size

    def __reduce__(self) -> tuple[Any, tuple]:
        from multiprocessing import context, reduction

        if context.get_spawning_popen() is not None:  # a process being spawned: hand it the file itself
            return _attach, (reduction.DupFd(self._fd), self._layout, self._size)
        return _copy, ({name: np.array(a) for name, a in self.arrays.items()},)


def _attach(dup: Any, layout: dict[str, tuple[int, str, int]], size: int) -> SharedArrays:
    return SharedArrays(dup.detach(), layout, size)


def _copy(arrays: dict[str, np.ndarray]) -> SharedArrays:
    writer = SharedArraysWriter()
    for name, values in arrays.items():
        writer.add(name, values)
    return writer.finish()


class StringColumn:
    """Strings stored as offsets (n + 1) and UTF-8 bytes: ``column[i]`` makes one ``str``; no object per row."""

    def __init__(self, offsets: np.ndarray, data: np.ndarray) -> None:
        self.offsets, self.data = offsets, data

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> str:
        i = int(i)
        if not -len(self) <= i < len(self):
            raise IndexError(f"string {i} of a column of {len(self)}")
        i %= len(self)
        return self.data[self.offsets[i] : self.offsets[i + 1]].tobytes().decode()

    def __iter__(self):
        return (self[i] for i in range(len(self)))


__all__ = ["SharedArrays", "SharedArraysWriter", "StringColumn"]
