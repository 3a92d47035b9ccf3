"""A node-local cache of objects read from a remote store: every DataLoader worker and every rank of a node
shares one directory, so the second epoch costs no object-store traffic (what MDS's ``cache_limit`` and
litdata's ``max_cache_size`` do).

Granularity: whole objects. A shard's array is one object (zarr's sharding codec packs every sample's chunk
of that array into one file with its index at the end), so an entry is one shard file: a few entries per
shard however many samples it holds, one GET per entry (large, sequential, efficient on an object store),
and LRU bookkeeping per file rather than per sample. Ranged reads (a sample's chunk, the index suffix) are
served from the entry with ``pread``. The price: a read of one sample fetches its whole shard file, so a
limit far below the data under a shuffled order refetches shard files (``pipelines/bench_object_store.py
--cache`` prints the bytes fetched per epoch); chunk entries would avoid that but cost three files and
three locks per sample.

Sharing, on one file system (``cache_dir``):

* an entry ``data/<2 hex>/<sha256 of the object's URL>`` is filled atomically: a temporary name beside it
  (``datakit.store.core.temp_path``), written, fsynced and renamed into place, so a reader opens a whole
  entry or none (no lock on the hit path);
* no two processes (or threads) fetch the same object at once: a fill holds an ``fcntl.flock`` on
  ``locks/<stripe>.lock`` (1024 stripes by hash), and whoever waited finds the entry there;
* space is accounted under one directory-wide lock, ``cache.lock``, whose content is the ledger (bytes in
  ``data/``, bytes and objects fetched by every process so far). A fill reserves its size there first (the
  temporary file is sized under the lock), evicting least-recently-used entries (oldest mtime) until it
  fits, so the directory never holds more than ``limit`` bytes; eviction also removes temporaries of dead
  processes and re-counts the directory;
* recency: a hit touches the entry's mtime (at most every ``touch_interval`` seconds), for every process.

Every wait is bounded (``lock_timeout``): a fill that cannot get its lock in time fetches without caching.
An object larger than the limit is never cached (read from the remote store, range by range). Integrity is
the reader's: shard chunks and indexes carry crc32c checksums that ``datakit.format`` checks on every read;
``CachedStore.refetch`` drops entries whose bytes failed them (``datakit.load.cached_shards`` calls it).
Entries are keyed by URL and shards are immutable once published: after converting again into the same
URL, empty the cache directory.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from datakit.processes import pid_alive
from datakit.store.core import Store, parse_temp_name, temp_path
from datakit.store.keys import StoreError, check_key

log = logging.getLogger(__name__)

STRIPES = 1024
HEADROOM = 0.05  # eviction frees this fraction of the limit beyond what a fill needs: fewer directory scans
STALE_TEMP_S = 60.0  # a dead writer's temporary younger than this is left alone (its pid may be reused)
_UNITS = {
    "": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
    "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40,
    "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40,
}  # fmt: skip
_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d*)?)\s*([a-zA-Z]*)\s*$")


def parse_byte_size(value: int | str | None, where: str = "cache_limit") -> int | None:
    """A byte count (``50000000000``, ``"50000000000"``) or a size with a unit (``"50GB"``, ``"512MiB"``;
    KB/MB/GB/TB are powers of 1000, KiB/MiB/GiB/TiB and K/M/G/T powers of 1024) as an int >= 1; None stays None."""
    if value is None:
        return None
    allowed = "a byte count >= 1 or a size such as '50GB' or '512MiB'"
    if isinstance(value, bool):
        raise ValueError(f"{where}={value!r}: expected {allowed}")
    if isinstance(value, int):
        n = value
    else:
        m = _SIZE_RE.match(str(value))
        unit = m.group(2).lower() if m else None
        if m is None or unit not in _UNITS:
            raise ValueError(f"{where}={value!r}: expected {allowed}")
        n = int(float(m.group(1)) * _UNITS[unit])
    if n < 1:
        raise ValueError(f"{where}={value!r}: expected {allowed}")
    return n


@dataclass
class CacheStats:
    """This process's traffic through one ``NodeCache`` (the ledger holds the node's totals)."""

    hits: int = 0  # reads served from an entry
    fills: int = 0  # objects fetched and cached by this process
    fetched_bytes: int = 0  # bytes this process fetched from the remote store (cached or not)
    uncached: int = 0  # reads that went to the remote store without caching (too big, lock timeout)
    evicted: int = 0  # entries this process removed to make room
    refetched: int = 0  # entries dropped after their bytes failed a checksum


@dataclass
class Ledger:
    """The directory-wide account kept in ``cache.lock`` (read and written under its lock)."""

    used: int = 0  # bytes of every file under data/ (entries and sized temporaries)
    fetched_bytes: int = 0  # from the remote store, by every process that used this directory (cached or not)
    fetched_objects: int = 0  # whole objects among them


class NodeCache:
    """The cache directory: entries by URL, fills, eviction and the ledger. Pickles as its settings (a
    DataLoader worker opens its own lock files: ``flock`` locks belong to an open file, so none is kept)."""

    def __init__(
        self,
        root: str | os.PathLike,
        limit: int | str | None = None,
        *,
        lock_timeout: float = 600.0,
        touch_interval: float = 2.0,
    ) -> None:
        self.root = Path(root).expanduser()
        self.limit = parse_byte_size(limit)
        self.lock_timeout = float(lock_timeout)
        self.touch_interval = float(touch_interval)
        self.stats = CacheStats()
        self._uncached: set[str] = (
            set()
        )  # URLs too big for the limit: read range by range, never fetched whole
        self._setup()

    def _setup(self) -> None:
        try:
            (self.root / "data").mkdir(parents=True, exist_ok=True)
            (self.root / "locks").mkdir(exist_ok=True)
            (self.root / "cache.lock").touch()
        except OSError as exc:
            raise StoreError(
                f"cache_dir={str(self.root)!r}: expected a writable directory ({exc.strerror or exc})"
            ) from None

    def __getstate__(self) -> dict:
        return {k: getattr(self, k) for k in ("root", "limit", "lock_timeout", "touch_interval")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.stats, self._uncached = CacheStats(), set()

    def __repr__(self) -> str:
        return f"NodeCache({str(self.root)!r}, limit={self.limit})"

    # -- where things are --------------------------------------------------------------------------------------

    def entry_path(self, url: str) -> Path:
        h = hashlib.sha256(url.encode()).hexdigest()[:40]
        return self.root / "data" / h[:2] / h

    def _stripe(self, path: Path) -> Path:
        return self.root / "locks" / f"{int(path.name[:8], 16) % STRIPES:04d}.lock"

    def has(self, url: str) -> bool:
        return self.entry_path(url).is_file()

    def entry_size(self, url: str) -> int | None:
        try:
            return self.entry_path(url).stat().st_size
        except FileNotFoundError:
            return None

    # -- reading -----------------------------------------------------------------------------------------------

    def read(
        self,
        url: str,
        start: int,
        length: int | None,
        fetch: Callable[[], bytes],
        direct: Callable[[], bytes],
    ) -> bytes:
        """``length`` bytes of the object at ``url`` from ``start`` (negative: from the end; None: to the end),
        from its entry, or after ``fetch()`` (the whole object) filled it. ``direct()`` reads the same range
        from the remote store, for objects that are not cached. A short answer is the caller's to report."""
        if url in self._uncached:
            self.stats.uncached += 1
            data = direct()
            self.stats.fetched_bytes += len(data)
            self._count(len(data), 0)
            return data
        path = self.entry_path(url)
        data = self._read_entry(path, start, length)
        if data is not None:
            self.stats.hits += 1
            return data
        with _flock(self._stripe(path), self.lock_timeout) as fd:
            if fd is not None:
                data = self._read_entry(path, start, length)  # filled while this one waited
                if data is not None:
                    self.stats.hits += 1
                    return data
            else:
                log.warning(
                    "%s: fill lock not free in %.0f s; reading %s uncached", self.root, self.lock_timeout, url
                )
            blob = fetch()
            self.stats.fetched_bytes += len(blob)
            if fd is None or not self._install(path, blob):
                if fd is None:
                    self._count(len(blob), 1)
                else:
                    self._uncached.add(url)
                self.stats.uncached += 1
            else:
                self.stats.fills += 1
        return _slice(blob, start, length)

    def _read_entry(self, path: Path, start: int, length: int | None) -> bytes | None:
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        try:
            st = os.fstat(fd)
            s = max(0, st.st_size + start) if start < 0 else start
            n = max(0, st.st_size - s) if length is None else max(0, min(length, st.st_size - s))
            parts, got = [], 0
            while got < n:
                part = os.pread(fd, n - got, s + got)
                if not part:
                    break
                parts.append(part)
                got += len(part)
            if time.time() - st.st_mtime > self.touch_interval:
                try:
                    os.utime(fd)  # recency for every process: eviction takes the oldest mtime first
                except OSError:
                    pass
            return parts[0] if len(parts) == 1 else b"".join(parts)
        finally:
            os.close(fd)

    # -- filling and evicting ----------------------------------------------------------------------------------

    def _install(self, path: Path, blob: bytes) -> bool:
        """Write ``blob`` as the entry ``path`` (caller holds its fill lock); False if it was not cached."""
        size = len(blob)
        if self.limit is not None and size > self.limit * (1 - HEADROOM):
            self._count(size, 1)
            return False
        path.parent.mkdir(exist_ok=True)
        tmp = temp_path(path)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        reserved = False
        try:
            with self._accounting() as ledger:
                if ledger is None:
                    return False
                ledger.fetched_bytes += size
                ledger.fetched_objects += 1
                if self.limit is not None and ledger.used + size > self.limit:
                    self._evict(ledger, size)
                    if ledger.used + size > self.limit:  # in-flight fills of others hold the rest
                        return False
                os.ftruncate(fd, size)  # the temporary counts in any re-count from now on
                ledger.used += size
                reserved = True
            view, done = memoryview(blob), 0
            while done < size:
                done += os.pwrite(fd, view[done:], done)
            os.fsync(fd)  # whole on disk before it has its name: a power cut cannot leave a short entry
            os.replace(tmp, path)
            reserved = False  # the reservation is the entry now
            return True
        finally:
            os.close(fd)
            if reserved:  # not renamed into place: give the space back
                with self._accounting() as ledger:
                    if ledger is not None:
                        ledger.used = max(0, ledger.used - size)
                    tmp.unlink(missing_ok=True)
            else:
                tmp.unlink(missing_ok=True)

    def _count(self, nbytes: int, objects: int) -> None:
        """Record bytes fetched without filling an entry (they count in the node's traffic all the same)."""
        with self._accounting() as ledger:
            if ledger is not None:
                ledger.fetched_bytes += nbytes
                ledger.fetched_objects += objects

    def _scan(self) -> tuple[int, list[tuple[int, str, Path, int]]]:
        """(bytes under data/, evictable entries as (mtime ns, name, path, size)); removes dead temporaries."""
        used, entries = 0, []
        now = time.time()
        for sub in os.scandir(self.root / "data"):
            if not sub.is_dir():
                continue
            for e in os.scandir(sub.path):
                try:
                    st = e.stat()
                except FileNotFoundError:
                    continue
                temp = parse_temp_name(e.name)
                if temp is not None:
                    if not pid_alive(temp[0]) and now - st.st_mtime > STALE_TEMP_S:
                        Path(e.path).unlink(missing_ok=True)
                        continue
                    used += st.st_size
                    continue
                used += st.st_size
                entries.append((st.st_mtime_ns, e.name, Path(e.path), st.st_size))
        return used, entries

    def _evict(self, ledger: Ledger, need: int) -> None:
        """Under the ledger's lock: remove the least recently used entries until ``need`` more bytes fit."""
        assert self.limit is not None
        used, entries = self._scan()
        target = self.limit - need - int(self.limit * HEADROOM)
        entries.sort()
        for _, _, path, size in entries:
            if used <= target:
                break
            try:
                path.unlink()
            except FileNotFoundError:
                continue
            used -= size
            self.stats.evicted += 1
        ledger.used = used

    def discard(self, url: str) -> bool:
        """Remove the entry of ``url`` (waiting for a fill in progress); True if there was one."""
        path = self.entry_path(url)
        with _flock(self._stripe(path), self.lock_timeout) as fd, self._accounting() as ledger:
            if fd is None or ledger is None:
                raise StoreError(f"{self.root}: cache locks not free in {self.lock_timeout:.0f} s ({url})")
            try:
                size = path.stat().st_size
                path.unlink()
            except FileNotFoundError:
                return False
            ledger.used = max(0, ledger.used - size)
            return True

    def usage(self) -> Ledger:
        """The ledger, re-counted from the directory (what ``limit`` bounds)."""
        with self._accounting() as ledger:
            if ledger is None:
                raise StoreError(f"{self.root}: cache.lock not free in {self.lock_timeout:.0f} s")
            ledger.used, _ = self._scan()
            return Ledger(ledger.used, ledger.fetched_bytes, ledger.fetched_objects)

    @contextmanager
    def _accounting(self) -> Iterator[Ledger | None]:
        """The ledger under the directory-wide lock (None if the lock was not free in time); written back."""
        with _flock(self.root / "cache.lock", self.lock_timeout) as fd:
            if fd is None:
                yield None
                return
            raw = os.pread(fd, 128, 0).decode("ascii", "replace").split()
            try:
                ledger = Ledger(*(int(v) for v in raw[:3])) if len(raw) >= 3 else None
            except ValueError:
                ledger = None
            if ledger is None:  # a new (or damaged) ledger: count the directory
                ledger = Ledger(self._scan()[0])
            before = Ledger(ledger.used, ledger.fetched_bytes, ledger.fetched_objects)
            try:
                yield ledger
            finally:
                if ledger != before or len(raw) < 3:
                    text = f"{ledger.used} {ledger.fetched_bytes} {ledger.fetched_objects}\n".encode()
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, text, 0)


@contextmanager
def _flock(path: Path, timeout: float) -> Iterator[int | None]:
    """An exclusive ``flock`` on ``path`` (created if needed), polled until ``timeout``: the open descriptor,
    or None if it was not free in time. One open file per acquisition, so threads and forks exclude each
    other too."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline, delay = time.monotonic() + timeout, 0.0005
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    yield None
                    return
                time.sleep(delay)
                delay = min(2 * delay, 0.02)
        try:
            yield fd
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _slice(blob: bytes, start: int, length: int | None) -> bytes:
    s = max(0, len(blob) + start) if start < 0 else start
    return blob[s:] if length is None else blob[s : s + length]


class CachedStore:
    """A read-through ``Store`` in front of a remote one: reads are served from a ``NodeCache`` (whole objects,
    fetched once per node); writes, listings and deletions go to the remote store (a write or a deletion
    drops the entry). ``url`` and ``join`` are the remote's, so errors name the object, not the cache."""

    def __init__(self, remote: Store, cache: NodeCache) -> None:
        self.remote, self.cache = remote, cache
        self.url = remote.url
        self._refetched: set[str] = set()  # prefixes already refetched by this process
        self._refetch_lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {"remote": self.remote, "cache": self.cache}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["remote"], state["cache"])

    def __repr__(self) -> str:
        return f"CachedStore({self.remote!r}, {self.cache!r})"

    def join(self, key: str) -> str:
        return self.remote.join(key)

    def _read(self, key: str, start: int, length: int | None, direct: Callable[[], bytes]) -> bytes:
        key = check_key(key)
        return self.cache.read(
            self.remote.join(key), start, length, lambda: self.remote.read_bytes(key), direct
        )

    def read_bytes(self, key: str) -> bytes:
        return self._read(key, 0, None, lambda: self.remote.read_bytes(key))

    def read_range(self, key: str, start: int, length: int) -> bytes:
        if length <= 0:
            return b""
        data = self._read(key, start, length, lambda: self.remote.read_range(key, start, length))
        if len(data) != length:
            raise StoreError(f"{self.join(key)}: short read ({len(data)} of {length} bytes at {start})")
        return data

    def read_suffix(self, key: str, length: int) -> bytes:
        data = self._read(key, -length, length, lambda: self.remote.read_suffix(key, length))
        if len(data) != length:
            raise StoreError(f"{self.join(key)}: {len(data)} bytes, shorter than the {length} asked for")
        return data

    def size(self, key: str) -> int:
        n = self.cache.entry_size(self.remote.join(key))
        return n if n is not None else self.remote.size(key)

    def exists(self, key: str) -> bool:
        return self.cache.has(self.remote.join(key)) or self.remote.exists(key)

    def write_bytes(self, key: str, data: bytes) -> None:
        self.remote.write_bytes(key, data)
        self.cache.discard(self.remote.join(key))

    def create_exclusive(self, key: str, data: bytes) -> bool:
        return self.remote.create_exclusive(key, data)

    def list(self, prefix: str = "") -> list[str]:
        return self.remote.list(prefix)

    def delete(self, key: str) -> None:
        self.remote.delete(key)
        self.cache.discard(self.remote.join(key))

    def refetch(self, prefix: str) -> None:
        """Drop the cached entries of every object under ``prefix`` (a shard whose bytes failed a checksum:
        one LIST finds them all, the damaged one need not be the first read), once per prefix and process, so
        the next reads fetch them again. A read that fails after that has what the remote store holds (a
        damaged object). Threads wait for a drop in progress, so none reads an entry about to be dropped."""
        with self._refetch_lock:
            if prefix in self._refetched:
                return
            keys = self.remote.list(prefix)
            self.cache.stats.refetched += sum(self.cache.discard(self.remote.join(k)) for k in keys)
            self._refetched.add(prefix)

    def close_key(self, key: str) -> None:
        """Nothing to release: an entry is opened for each read (no descriptor outlives it)."""

    def close(self) -> None:
        """Nothing to release."""
