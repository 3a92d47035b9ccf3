"""``S3Store``: the ``datakit.store.core.Store`` interface over an S3-protocol object store (fsspec + s3fs).

Why s3fs and not obstore (``docs/decisions.md``, measured by ``pipelines/bench_object_store.py``): against
the local S3 server both spend about the same per ranged GET, but obstore's runtime hangs in a process
forked after the parent used it, which is exactly a DataLoader worker after the trainer read the
manifest; fsspec resets its event loop in a forked child.

Configuration is the standard environment only: ``AWS_ENDPOINT_URL`` (or ``AWS_ENDPOINT_URL_S3``),
``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION`` (and anything else botocore reads:
profiles, session tokens, instance roles).

Fork safety: the client is created lazily, per process (``os.getpid()`` is checked on every call), so a
store built in the trainer works unchanged in a forked or spawned DataLoader worker, and it pickles
(to Ray tasks, spawned workers) without its client. It is thread-safe: fsspec runs every request on its
own event-loop thread, so read-ahead threads share one connection pool.

Errors name the bucket and the key: a missing object (``FileNotFoundError``), a missing bucket, bad
credentials or a refused request ("access denied to bucket X ..."; ``PermissionError``).
"""

from __future__ import annotations

import os
import threading
from typing import Any

from datakit.store.keys import StoreError, check_key

_ENDPOINT_VARS = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")
_CONFIG_VARS = (
    *_ENDPOINT_VARS,
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_DEFAULT_REGION",
    "AWS_REGION",
    "AWS_PROFILE",
)


class ObjectNotFoundError(StoreError, FileNotFoundError):
    """No object at that key (the bucket exists)."""


class BucketNotFoundError(StoreError, FileNotFoundError):
    """The bucket itself does not exist."""


class AccessDeniedError(StoreError, PermissionError):
    """The store refused the request: bad or missing credentials, or no permission."""


def parse_s3_url(url: str) -> tuple[str, str]:
    """``s3://bucket/some/prefix`` -> (``bucket``, ``some/prefix``); the prefix may be empty."""
    scheme, sep, rest = str(url).partition("://")
    if not sep or scheme not in ("s3", "s3a"):
        raise ValueError(f"{url}: not an s3:// URL")
    bucket, _, prefix = rest.partition("/")
    if not bucket:
        raise ValueError(f"{url}: no bucket name (expected s3://bucket/prefix)")
    prefix = prefix.strip("/")
    return bucket, check_key(prefix) if prefix else ""


def endpoint_from_env() -> str | None:
    for var in _ENDPOINT_VARS:
        if os.environ.get(var):
            return os.environ[var]
    return None


_CLIENTS: dict[tuple, Any] = {}
_CLIENTS_LOCK = threading.Lock()


def _filesystem():
    """One s3fs filesystem per (process, configuration): building a client costs ~0.5 s (botocore loads
    its service model), and every manifest, mixture and shard location opens a store. The configuration
    (the standard environment) is part of the key, so changed credentials get a new client."""
    key = (os.getpid(), *(os.environ.get(v) for v in _CONFIG_VARS))
    with _CLIENTS_LOCK:
        fs = _CLIENTS.get(key)
        if fs is None:
            import s3fs

            for k in [k for k in _CLIENTS if k[0] != os.getpid()]:
                del _CLIENTS[k]  # a forked child drops its parent's clients (their event loop is gone)
            fs = _CLIENTS[key] = s3fs.S3FileSystem(
                endpoint_url=endpoint_from_env(),
                skip_instance_cache=True,  # never share a client across processes
                use_listings_cache=False,  # a store is written while it is read: no stale listings
            )
        return fs


class S3Store:
    """The objects under ``s3://bucket/prefix``; keys are relative to the prefix."""

    def __init__(self, url: str) -> None:
        self.bucket, self.prefix = parse_s3_url(url)
        self.url = f"s3://{self.bucket}" + (f"/{self.prefix}" if self.prefix else "")
        self._fs: Any = None
        self._pid = -1
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {"bucket": self.bucket, "prefix": self.prefix, "url": self.url}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._fs, self._pid, self._lock = None, -1, threading.Lock()

    def __repr__(self) -> str:
        return f"S3Store({self.url!r})"

    # -- the client, per process ---------------------------------------------------------------------------

    @property
    def fs(self):
        """This process's s3fs filesystem (re-created after a fork)."""
        if self._pid != os.getpid():
            with self._lock:
                if self._pid != os.getpid():
                    self._fs = _filesystem()
                    self._pid = os.getpid()
        return self._fs

    def _path(self, key: str) -> str:
        key = check_key(key)
        return f"{self.bucket}/{self.prefix}/{key}" if self.prefix else f"{self.bucket}/{key}"

    def join(self, key: str) -> str:
        return f"s3://{self._path(key)}"

    def _error(self, exc: BaseException, key: str, op: str) -> Exception:
        """A clear error naming the bucket and key, from whatever s3fs / botocore raised."""
        where = self.join(key) if key else self.url
        endpoint = endpoint_from_env() or "the default AWS endpoint"
        if isinstance(exc, PermissionError):
            return AccessDeniedError(
                f"access denied to bucket {self.bucket!r} ({op} {where} at {endpoint}): {exc}; check "
                "AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY and the bucket's permissions"
            )
        if isinstance(exc, FileNotFoundError):
            if not self._bucket_exists():
                return BucketNotFoundError(
                    f"bucket {self.bucket!r} does not exist at {endpoint} ({op} {where})"
                )
            return ObjectNotFoundError(f"{where}: no such object in bucket {self.bucket!r} ({op})")
        return StoreError(f"{op} {where} at {endpoint} failed: {type(exc).__name__}: {exc}")

    def _bucket_exists(self) -> bool:
        try:
            self.fs.call_s3("head_bucket", Bucket=self.bucket)
            return True
        except FileNotFoundError:
            return False
        except Exception:  # noqa: BLE001 - a refused HEAD says nothing about existence: assume it exists
            return True

    def _call(self, op: str, key: str, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (OSError, ValueError) as exc:
            if isinstance(exc, StoreError):
                raise
            raise self._error(exc, key, op) from exc

    # -- the Store interface -------------------------------------------------------------------------------

    def read_bytes(self, key: str) -> bytes:
        return self._call("GET", key, self.fs.cat_file, self._path(key))

    def read_range(self, key: str, start: int, length: int) -> bytes:
        if length <= 0:
            return b""
        data = self._call(
            "GET range", key, self.fs.cat_file, self._path(key), start=start, end=start + length
        )
        if len(data) != length:
            raise StoreError(f"{self.join(key)}: short read ({len(data)} of {length} bytes at {start})")
        return data

    def read_ranges(self, requests: list[tuple[str, int, int]]) -> list[bytes]:
        """Many ``(key, start, length)`` ranged GETs issued concurrently (one call, one round trip's wait)."""
        if not requests:
            return []
        paths = [self._path(k) for k, _, _ in requests]
        starts = [int(s) for _, s, _ in requests]
        ends = [int(s) + int(n) for _, s, n in requests]
        out = self._call(
            "GET ranges", requests[0][0], self.fs.cat_ranges, paths, starts, ends, on_error="return"
        )
        result = []
        for (key, start, n), data in zip(requests, out):
            if isinstance(data, BaseException):
                raise self._error(data, key, "GET range") from data
            if len(data) != n:
                raise StoreError(f"{self.join(key)}: short read ({len(data)} of {n} bytes at {start})")
            result.append(data)
        return result

    def read_suffix(self, key: str, length: int) -> bytes:
        data = self._call("GET suffix", key, self.fs.cat_file, self._path(key), start=-length)
        if len(data) != length:
            raise StoreError(f"{self.join(key)}: {len(data)} bytes, shorter than the {length} asked for")
        return data

    def size(self, key: str) -> int:
        info = self._call("HEAD", key, self.fs.info, self._path(key))
        if info.get("type") != "file":
            raise ObjectNotFoundError(f"{self.join(key)}: a prefix, not an object")
        return int(info["size"])

    def exists(self, key: str) -> bool:
        try:
            self.fs.call_s3("head_object", Bucket=self.bucket, Key=self._path(key).split("/", 1)[1])
            return True
        except FileNotFoundError:
            return False
        except OSError as exc:
            raise self._error(exc, key, "HEAD") from exc

    def write_bytes(self, key: str, data: bytes) -> None:
        # one PUT: S3 makes an object visible whole or not at all, so no temporary name is needed
        self._call("PUT", key, self.fs.pipe_file, self._path(key), bytes(data))

    def create_exclusive(self, key: str, data: bytes) -> bool:
        """A conditional PUT (``If-None-Match: *``): the store decides atomically who created the key."""
        try:
            self.fs.pipe_file(self._path(key), bytes(data), mode="create")
            return True
        except FileExistsError:
            return False
        except OSError as exc:
            # 409 ConditionalRequestConflict: a concurrent conditional PUT of the same key won the race
            if "ConditionalRequestConflict" in str(exc) or "conflicting operation" in str(exc):
                return False
            raise self._error(exc, key, "PUT If-None-Match") from exc

    def list(self, prefix: str = "") -> list[str]:
        base = self._path(prefix) if prefix else self.bucket + (f"/{self.prefix}" if self.prefix else "")
        root = self.bucket + (f"/{self.prefix}/" if self.prefix else "/")
        found = self._call("LIST", prefix, self.fs.find, base)
        return sorted(p[len(root) :] for p in found if p.startswith(root))

    def delete(self, key: str) -> None:
        try:
            self.fs.rm_file(self._path(key))
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise self._error(exc, key, "DELETE") from exc

    def close(self) -> None:
        """Nothing to release explicitly: the client belongs to the process."""
