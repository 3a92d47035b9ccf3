"""One writer per output: an exclusive lock on a conversion's ``--out`` for the whole run.

Why: the plan check (``plan.json``) is read-then-write, so two conversions started together on one output
could both pass it and interleave shards built with different options. The lock makes the second one fail
at once, with a message naming the holder (pid, host, start time, command).

* Local directory: ``fcntl.flock`` on ``OUT/.writer.lock``. The kernel drops the lock when the holder exits
  (even on ``kill -9``), so a local lock is never stale; the file's JSON content only names the holder.
  Over NFS, Linux emulates ``flock`` with POSIX byte-range locks, which the server arbitrates. With
  ``remove_empty``, a folder the lock created is removed with the lock file on release when nothing else
  was left in it (a conversion that failed before writing anything).
* Object store (``s3://...``): there is no flock, so the lock is an object created with a conditional put
  (``Store.create_exclusive``: "only if absent") holding pid, host, time and a random token. It is deleted
  when the run ends. A run killed with ``kill -9`` leaves it behind: a later run on the *same host* whose
  recorded pid is no longer alive breaks it by itself; otherwise ``datakit unlock OUT`` removes it (only do
  that when you know the holder is dead). Breaking is read, delete, create, which is not atomic: two
  processes that both saw the stale record could each delete what the other created. So a break is done
  only by the one process whose conditional put of that record's break marker succeeds (``_break``), with
  conditional puts alone, as S3 offers them.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from datakit.processes import pid_alive
from datakit.store.core import Store, is_url, open_store

LOCK_NAME = ".writer.lock"
_ATTEMPTS = 4  # looks at the lock before giving up (each after a release or a break raced ours)
_MAX_DEPTH = 3  # break markers of break markers: one more level per breaker that died mid-break


class OutputLocked(RuntimeError):
    """Another process holds the output's writer lock."""


def _holder_info(purpose: str) -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": " ".join(sys.argv)[:300] or purpose,
        "purpose": purpose,
        "token": uuid.uuid4().hex,
    }


def describe_holder(raw: bytes | str) -> str:
    """A one-line description of a lock's holder from its content (robust to garbage)."""
    try:
        h = json.loads(raw)
        return f"pid {h['pid']} on host {h['host']} since {h['started']} ({h.get('command', '?')})"
    except (ValueError, KeyError, TypeError):
        return "an unknown process (the lock holds no readable holder record)"


@contextmanager
def writer_lock(
    out: str | os.PathLike, purpose: str = "datakit convert", remove_empty: bool = False
) -> Iterator[dict]:
    """Hold the exclusive writer lock of ``out`` (a directory or an object-store URL) inside the block."""
    if is_url(out):
        with store_lock(open_store(out), purpose) as holder:
            yield holder
        return
    with _local_lock(Path(out), purpose, remove_empty) as holder:
        yield holder


@contextmanager
def _local_lock(out: Path, purpose: str, remove_empty: bool = False) -> Iterator[dict]:
    import fcntl

    created = remove_empty and not os.path.lexists(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raw = os.pread(fd, 4096, 0)
            raise OutputLocked(
                f"{out} is being written by another conversion: {describe_holder(raw)}; "
                "wait for it to finish or use another --out"
            ) from None
        holder = _holder_info(purpose)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        try:
            yield holder
        finally:
            os.ftruncate(fd, 0)  # no holder named once released (the kernel releases the lock on close)
            if created and os.listdir(out) == [LOCK_NAME]:  # a folder made for a run that wrote nothing
                path.unlink()  # still holding the lock, so no other writer is inside
                out.rmdir()
    finally:
        os.close(fd)


@contextmanager
def store_lock(store: Store, purpose: str = "datakit convert") -> Iterator[dict]:
    """The object-store lock: a conditional put of ``.writer.lock``, deleted on release (see module doc)."""
    holder = _holder_info(purpose)
    data = json.dumps(holder).encode()
    _take(store, LOCK_NAME, data, depth=0)
    try:
        yield holder
    finally:
        # never delete a lock someone else took: ours is only ever broken as stale, and we are alive
        if _read(store, LOCK_NAME) == data:
            store.delete(LOCK_NAME)


def _read(store: Store, key: str) -> bytes | None:
    try:
        return store.read_bytes(key)
    except FileNotFoundError:
        return None


def _busy(store: Store, raw: bytes) -> OutputLocked:
    return OutputLocked(
        f"{store.url} is being written by another conversion: {describe_holder(raw)}; wait for it to "
        f"finish, or if that process is dead, remove the lock with `datakit unlock {store.url}`"
    )


def _take(store: Store, key: str, data: bytes, depth: int) -> None:
    """Create ``key`` holding ``data``, breaking it first when it names a dead process on this host; raise
    ``OutputLocked`` naming the holder otherwise. ``depth``: how many break markers deep this call is."""
    for _ in range(_ATTEMPTS):
        if store.create_exclusive(key, data):
            return
        raw = _read(store, key)
        if raw is None:
            continue  # released between our put and our read: put again
        if not _stale_here(raw):
            raise _busy(store, raw)
        if _break(store, key, raw, data, depth):
            return
    raise _busy(store, _read(store, key) or b"")


def _break(store: Store, key: str, raw: bytes, data: bytes, depth: int) -> bool:
    """Replace the stale record ``raw`` at ``key`` by ``data``; True if ours is then there.

    Read-delete-create is not atomic, so only one process may do it for one stale record: the one whose
    conditional put of the record's break marker (``key.broken-<hash of raw>``) succeeds. It re-reads ``key``
    while holding the marker and deletes it only if it still is ``raw`` (no other process deletes a record
    while its marker is held, and the owner of ``raw`` is dead), then puts its own (conditionally: a newcomer
    that saw the key absent may win, and then holds the lock). A marker left by a breaker that died is
    itself stale and is broken the same way, one level deeper."""
    if depth >= _MAX_DEPTH:
        raise _busy(store, raw)
    marker = f"{key}.broken-{hashlib.sha256(raw).hexdigest()[:16]}"
    try:
        _take(store, marker, data, depth + 1)
    except OutputLocked:
        raise OutputLocked(
            f"{store.url}: another process is breaking the stale writer lock of {describe_holder(raw)}; "
            "try again in a moment"
        ) from None
    try:
        if _read(store, key) != raw:
            return False  # another breaker replaced it before we held the marker: look again
        if depth == 0:
            print(
                f"datakit: breaking the stale writer lock of {store.url} ({describe_holder(raw)}: not running)",
                file=sys.stderr,
            )
        store.delete(key)
        return store.create_exclusive(key, data)
    finally:
        store.delete(marker)


def _stale_here(raw: bytes) -> bool:
    """True when the lock names a process on this host that no longer exists."""
    try:
        h = json.loads(raw)
        return h["host"] == socket.gethostname() and not pid_alive(int(h["pid"]))
    except (ValueError, KeyError, TypeError):
        return False


def break_lock(out: str | os.PathLike) -> str:
    """Remove an object-store writer lock left by a dead run; return what it named. Local locks are kernel
    locks that die with their process, so there is nothing to break (a live holder is reported)."""
    if is_url(out):
        store = open_store(out)
        if not store.exists(LOCK_NAME):
            return f"{out}: no writer lock"
        raw = _read(store, LOCK_NAME)
        if raw is None:
            return f"{out}: no writer lock"
        _unlock(store, raw)
        return f"{out}: removed the writer lock of {describe_holder(raw)}"
    if not Path(out).is_dir():
        return f"{out}: no such output directory"
    try:
        with _local_lock(Path(out), "datakit unlock"):
            pass
    except OutputLocked as exc:
        raise OutputLocked(f"{exc} (a local lock is held by a live process; it cannot be stale)") from None
    return f"{out}: not locked (local locks are released by the kernel when their holder exits)"


def _unlock(store: Store, raw: bytes) -> None:
    """Delete the record ``raw`` (a holder the user says is dead) under its break marker, so it cannot race a
    process breaking it as stale, nor delete a lock that replaced it meanwhile."""
    marker = f"{LOCK_NAME}.broken-{hashlib.sha256(raw).hexdigest()[:16]}"
    unlocker = json.dumps(_holder_info("datakit unlock")).encode()
    try:
        _take(store, marker, unlocker, depth=1)
    except OutputLocked:
        raise OutputLocked(
            f"{store.url}: another process is breaking the writer lock of {describe_holder(raw)} now"
        ) from None
    try:
        if _read(store, LOCK_NAME) == raw:
            store.delete(LOCK_NAME)
    finally:
        store.delete(marker)
