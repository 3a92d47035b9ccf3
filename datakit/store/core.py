"""Where bytes live: one small interface over a local directory and an object store (``s3://bucket/prefix``).

Every datakit reader and writer that touches shards, manifests or mixtures goes through a ``Store`` so that
the same code serves a laptop's disk and a cluster's object store. Paths inside a store are relative,
``/``-separated keys (``shards/shard_00003.zarr/r512x512/points/c/0/0/0/0``); a key that would leave the
store's root (``..``, an absolute path, a backslash) is refused once, for every caller (``datakit.store.keys``).

The interface is deliberately the object store's, not the file system's: whole-object writes, ranged reads,
listing by prefix, deletion. There is no rename: publishing is "write the objects, then a small commit
object" (see ``datakit.convert.engine``), which works the same on both.

Object stores are configured by the standard environment alone (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``); no project-specific flag is needed.
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Protocol, runtime_checkable

from datakit.store.keys import StoreError, check_key, is_url

__all__ = [
    "LocalStore",
    "Store",
    "StoreError",
    "atomic_dir",
    "atomic_write",
    "check_key",
    "is_url",
    "join_location",
    "open_store",
    "parse_temp_name",
    "publish_shard",
    "split_location",
    "temp_path",
]


# -- atomic local writes: one temporary-name scheme for every file and directory written in place --------------
# ``.tmp-<pid>-<8 hex>-<final name>`` in the final name's own directory: unique per writer and per call (two
# threads of one process never collide), on the same file system (so the rename is atomic), and parseable, so
# every stale-temporary clean-up (the trainer's checkpoints, the conversion's shards and parts) recognises the
# same names and can tell whose writer it was. Names of the form ``.tmp-<pid>-<final name>`` (written before
# the uuid part) parse too, with an empty uuid.
TEMP_PREFIX = ".tmp-"
_TEMP_RE = re.compile(r"^\.tmp-(\d+)-(?:([0-9a-f]{8})-)?(.+)$")


def temp_path(path: str | os.PathLike) -> Path:
    """A fresh temporary name beside ``path`` (``.tmp-<pid>-<uuid>-<name>``); nothing is created."""
    path = Path(path)
    return path.with_name(f"{TEMP_PREFIX}{os.getpid()}-{uuid.uuid4().hex[:8]}-{path.name}")


def parse_temp_name(name: str) -> tuple[int, str] | None:
    """(writer pid, final name) of a temporary name of this scheme, else None."""
    m = _TEMP_RE.match(name)
    return (int(m.group(1)), m.group(3)) if m else None


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], fsync: bool = True) -> Path:
    """Write ``path`` whole or not at all: ``write(f)`` fills a temporary file beside it, which is flushed
    (and fsynced: a power cut cannot leave an empty file under the real name) and renamed into place. On any
    failure the temporary file is removed and the old ``path``, if any, is untouched."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


@contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """A directory written whole or not at all: fill the yielded temporary directory (same naming scheme,
    beside ``path``); on a clean exit it replaces ``path`` (an existing one is removed first), on an error it
    is removed. Readers see the old directory or the new one, never a half-written one."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@runtime_checkable
class Store(Protocol):
    """A root (a local directory or ``s3://bucket/prefix``) holding objects under relative keys."""

    url: str

    def read_bytes(self, key: str) -> bytes: ...

    def read_range(self, key: str, start: int, length: int) -> bytes: ...

    def read_suffix(self, key: str, length: int) -> bytes: ...

    def size(self, key: str) -> int: ...

    def exists(self, key: str) -> bool: ...

    def write_bytes(self, key: str, data: bytes) -> None: ...

    def create_exclusive(self, key: str, data: bytes) -> bool:
        """Write ``key`` only if it does not exist; True if this call created it (a lock's primitive)."""
        ...

    def list(self, prefix: str = "") -> list[str]: ...

    def delete(self, key: str) -> None: ...

    def join(self, key: str) -> str: ...


class LocalStore:
    """A local directory. Writes go to a temporary file in the same directory and are renamed into place,
    so a reader never sees half an object; ranged reads are ``pread`` on a cached descriptor."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.url = str(self.root)
        self._fds: dict[str, int] = {}

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def join(self, key: str) -> str:
        return str(self._path(key))

    def read_bytes(self, key: str) -> bytes:
        path = self._path(key)
        try:
            return path.read_bytes()
        except IsADirectoryError as exc:
            raise StoreError(f"{path}: is a directory, expected a file") from exc

    def _fd(self, key: str) -> int:
        fd = self._fds.get(key)
        if fd is None:
            fd = os.open(self._path(key), os.O_RDONLY)
            self._fds[key] = fd
        return fd

    def read_range(self, key: str, start: int, length: int) -> bytes:
        data = os.pread(self._fd(key), length, start)
        if len(data) != length:
            raise StoreError(f"{self._path(key)}: short read ({len(data)} of {length} bytes at {start})")
        return data

    def read_suffix(self, key: str, length: int) -> bytes:
        size = self.size(key)
        if size < length:
            raise StoreError(f"{self._path(key)}: {size} bytes, shorter than the {length} asked for")
        return self.read_range(key, size - length, length)

    def size(self, key: str) -> int:
        fd = self._fds.get(key)
        return os.fstat(fd).st_size if fd is not None else self._path(key).stat().st_size

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def write_bytes(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda f: f.write(data), fsync=False)  # many small objects: no fsync each

    def create_exclusive(self, key: str, data: bytes) -> bool:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return True

    def list(self, prefix: str = "") -> list[str]:
        base = self._path(prefix) if prefix else self.root
        if base.is_file():
            return [check_key(prefix)]
        if not base.exists():
            return []
        out = [p.relative_to(self.root).as_posix() for p in base.rglob("*") if p.is_file()]
        return sorted(out)

    def delete(self, key: str) -> None:
        self.close_key(key)
        self._path(key).unlink(missing_ok=True)

    def close_key(self, key: str) -> None:
        fd = self._fds.pop(key, None)
        if fd is not None:
            os.close(fd)

    def close(self) -> None:
        for key in list(self._fds):
            self.close_key(key)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: os may already be gone
            pass


def open_store(root: str | os.PathLike) -> Store:
    """The store for a local directory or an object-store URL (``s3://bucket/prefix``)."""
    root = str(root)
    if root.startswith("file://"):
        return LocalStore(root[len("file://") :])
    if not is_url(root):
        return LocalStore(root)
    scheme = root.split("://", 1)[0]
    if scheme in ("s3", "s3a"):
        from datakit.store.s3 import S3Store

        return S3Store(root)
    raise StoreError(f"{root}: unsupported storage scheme {scheme}:// (datakit reads local paths and s3://)")


def split_location(location: str | os.PathLike) -> tuple[Store, str]:
    """(the store of a file's folder, the file's key): ``s3://b/p/manifest.parquet`` -> (S3 ``s3://b/p``,
    ``manifest.parquet``). How manifests, mixtures and provenance files are read and written by location."""
    loc = str(location)
    if is_url(loc):
        head, _, name = loc.rstrip("/").rpartition("/")
        if "://" not in head or head.endswith("://") or not name:
            raise ValueError(f"{loc}: expected a URL of a file inside a bucket (scheme://bucket/key)")
        return open_store(head), name
    p = Path(loc)
    return LocalStore(p.parent), p.name


def join_location(root: str | os.PathLike, rel: str) -> str:
    """``root`` (a folder or a URL) joined with the relative key ``rel``, as a location string."""
    root = str(root)
    if is_url(root):
        return root.rstrip("/") + "/" + check_key(rel)
    return str(Path(root) / check_key(rel))


def publish_shard(store: Store, local_dir: str | os.PathLike, key_prefix: str, threads: int = 8) -> list[str]:
    """Upload every file under ``local_dir`` to ``key_prefix/<relative path>`` (in parallel); return the keys.

    The publish step of a shard on a store without rename: the caller writes the shard's commit object
    (the conversion's part record) only after this returns, and readers only follow committed shards, so
    a crash mid-upload leaves orphan objects that the rerun overwrites, never a half-visible shard.
    """
    from concurrent.futures import ThreadPoolExecutor

    base = Path(local_dir)
    files = sorted(p for p in base.rglob("*") if p.is_file())
    head = f"{key_prefix.strip('/')}/" if key_prefix.strip("/") else ""
    keys = [check_key(head + p.relative_to(base).as_posix()) for p in files]
    if isinstance(store, LocalStore):
        for p, k in zip(files, keys):
            store.write_bytes(k, p.read_bytes())
        return keys
    with ThreadPoolExecutor(max(1, min(threads, len(files)))) as pool:
        list(pool.map(lambda pk: store.write_bytes(pk[1], pk[0].read_bytes()), zip(files, keys)))
    return keys
