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

Errors name the bucket and the key: a missing object (``FileNotFoundError``), a missing bucket, bad or
missing credentials or a refused request ("access denied to bucket X ..."; ``PermissionError``), and a store
that does not answer (``StoreUnavailableError``, after the bounded retries of ``datakit.store.s3_retry``:
``DATAKIT_S3_TIMEOUT``, ``DATAKIT_S3_RETRIES``, ``DATAKIT_S3_BACKOFF``).
"""

from __future__ import annotations

import os
import threading
from typing import Any

from datakit.store.keys import StoreError, check_key
from datakit.store.s3_retry import ENV_VARS, S3Timeouts, is_transient, retrying

_ENDPOINT_VARS = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")
_CONFIG_VARS = (
    *_ENDPOINT_VARS,
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_DEFAULT_REGION",
    "AWS_REGION",
    "AWS_PROFILE",
    *ENV_VARS,
)


class ObjectNotFoundError(StoreError, FileNotFoundError):
    """No object at that key (the bucket exists)."""


class BucketNotFoundError(StoreError, FileNotFoundError):
    """The bucket itself does not exist."""


class AccessDeniedError(StoreError, PermissionError):
    """The store refused the request: bad or missing credentials, or no permission."""


class StoreUnavailableError(StoreError):
    """The store did not answer (refused, timed out or dropped connections) within the retry budget."""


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
            policy = S3Timeouts.from_env()
            fs = s3fs.S3FileSystem(
                endpoint_url=endpoint_from_env(),
                skip_instance_cache=True,  # never share a client across processes
                use_listings_cache=False,  # a store is written while it is read: no stale listings
                config_kwargs={
                    "connect_timeout": policy.timeout,
                    "read_timeout": policy.timeout,
                    "retries": {"total_max_attempts": 1},  # one retry policy: ours (datakit.store.s3_retry)
                },
            )
            fs.retries = 1  # s3fs's own retry loop off too (it would multiply botocore's and ours)
            _CLIENTS[key] = (fs, policy)
        return _CLIENTS[key]


class S3Store:
    """The objects under ``s3://bucket/prefix``; keys are relative to the prefix."""

    def __init__(self, url: str) -> None:
        self.bucket, self.prefix = parse_s3_url(url)
        self.url = f"s3://{self.bucket}" + (f"/{self.prefix}" if self.prefix else "")
        self._fs: Any = None
        self._policy = S3Timeouts()
        self._pid = -1
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {"bucket": self.bucket, "prefix": self.prefix, "url": self.url}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._fs, self._policy, self._pid, self._lock = None, S3Timeouts(), -1, threading.Lock()

    def __repr__(self) -> str:
        return f"S3Store({self.url!r})"

    # -- the client, per process ---------------------------------------------------------------------------

    @property
    def fs(self):
        """This process's s3fs filesystem (re-created after a fork)."""
        if self._pid != os.getpid():
            with self._lock:
                if self._pid != os.getpid():
                    self._fs, self._policy = _filesystem()
                    self._pid = os.getpid()
        return self._fs

    def _ready(self) -> S3Timeouts:
        """The retry policy of this process's client (building the client reads it from the environment)."""
        _ = self.fs
        return self._policy

    def _path(self, key: str) -> str:
        key = check_key(key)
        return f"{self.bucket}/{self.prefix}/{key}" if self.prefix else f"{self.bucket}/{key}"

    def join(self, key: str) -> str:
        return f"s3://{self._path(key)}"

    def _error(
        self, exc: BaseException, key: str, op: str, attempts: int = 1, seconds: float = 0.0
    ) -> BaseException:
        """A clear one-line error naming the bucket and key, from whatever s3fs / botocore raised."""
        from botocore.exceptions import NoCredentialsError, PartialCredentialsError

        if isinstance(exc, StoreError):
            return exc
        where = self.join(key) if key else self.url
        endpoint = endpoint_from_env() or "the default AWS endpoint"
        what = " ".join(f"{type(exc).__name__}: {exc}".split())  # botocore messages may span lines
        if is_transient(exc):
            return StoreUnavailableError(
                f"{op} {where}: no answer from {endpoint} after {attempts} attempt"
                f"{'s' if attempts != 1 else ''} in {seconds:.1f} s ({what}); the store is unreachable or "
                f"stalled ({self._policy.describe()})"
            )
        if isinstance(exc, (NoCredentialsError, PartialCredentialsError)):
            return AccessDeniedError(
                f"no usable credentials for bucket {self.bucket!r} ({op} {where} at {endpoint}): {what}; set "
                "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE)"
            )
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
        if not isinstance(exc, (OSError, ValueError)) and not type(exc).__module__.startswith("botocore"):
            return exc  # not a store fault (a bug): left as it is, with its traceback
        return StoreError(f"{op} {where} at {endpoint} failed: {what}")

    def _bucket_exists(self) -> bool:
        try:
            self.fs.call_s3("head_bucket", Bucket=self.bucket)
            return True
        except FileNotFoundError:
            return False
        except Exception:  # noqa: BLE001 - a refused HEAD says nothing about existence: assume it exists
            return True

    def _call(self, op: str, key: str, fn, *args, **kwargs):
        """``fn(*args, **kwargs)`` under the retry policy; a failure becomes one line naming op and key."""
        return retrying(
            lambda: fn(*args, **kwargs),
            self._ready(),
            lambda exc, attempts, seconds: self._error(exc, key, op, attempts, seconds),
        )

    # -- the Store interface -------------------------------------------------------------------------------

    def read_bytes(self, key: str) -> bytes:
        path = self._path(key)  # a bad key is refused before any request
        return self._call("GET", key, lambda: self.fs.cat_file(path))

    def read_range(self, key: str, start: int, length: int) -> bytes:
        if length <= 0:
            return b""
        path = self._path(key)
        data = self._call("GET range", key, lambda: self.fs.cat_file(path, start=start, end=start + length))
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
        failed: list[str] = [requests[0][0]]  # the key the error names: the first range that failed

        def fetch() -> list[bytes]:
            out = self.fs.cat_ranges(paths, starts, ends, on_error="return")
            for (key, _, _), data in zip(requests, out):
                if isinstance(data, BaseException):
                    failed[0] = key
                    raise data  # the whole batch is asked again (ranged GETs are idempotent)
            return out

        out = retrying(
            fetch,
            self._ready(),
            lambda exc, attempts, seconds: self._error(exc, failed[0], "GET range", attempts, seconds),
        )
        for (key, start, n), data in zip(requests, out):
            if len(data) != n:
                raise StoreError(f"{self.join(key)}: short read ({len(data)} of {n} bytes at {start})")
        return list(out)

    def read_suffix(self, key: str, length: int) -> bytes:
        path = self._path(key)
        data = self._call("GET suffix", key, lambda: self.fs.cat_file(path, start=-length))
        if len(data) != length:
            raise StoreError(f"{self.join(key)}: {len(data)} bytes, shorter than the {length} asked for")
        return data

    def size(self, key: str) -> int:
        path = self._path(key)
        info = self._call("HEAD", key, lambda: self.fs.info(path))
        if info.get("type") != "file":
            raise ObjectNotFoundError(f"{self.join(key)}: a prefix, not an object")
        return int(info["size"])

    def exists(self, key: str) -> bool:
        obj = self._path(key).split("/", 1)[1]

        def head() -> bool:
            try:
                self.fs.call_s3("head_object", Bucket=self.bucket, Key=obj)
                return True
            except FileNotFoundError:
                return False

        return self._call("HEAD", key, head)

    def write_bytes(self, key: str, data: bytes) -> None:
        # one PUT: S3 makes an object visible whole or not at all, so no temporary name is needed (and
        # asking again after a timeout writes the same bytes)
        data, path = bytes(data), self._path(key)
        self._call("PUT", key, lambda: self.fs.pipe_file(path, data))

    def create_exclusive(self, key: str, data: bytes) -> bool:
        """A conditional PUT (``If-None-Match: *``): the store decides atomically who created the key.

        Asked again after a timeout, the first PUT may have landed unseen: the key then exists, and it is
        ours exactly when it holds our bytes (callers put a unique token in them, as the writer lock does)."""
        data, path, attempts = bytes(data), self._path(key), [0]

        def put() -> bool:
            attempts[0] += 1
            try:
                self.fs.pipe_file(path, data, mode="create")
                return True
            except FileExistsError:
                return attempts[0] > 1 and self.fs.cat_file(path) == data
            except OSError as exc:
                # 409 ConditionalRequestConflict: a concurrent conditional PUT of the same key won the race
                if "ConditionalRequestConflict" in str(exc) or "conflicting operation" in str(exc):
                    return False
                raise

        return self._call("PUT If-None-Match", key, put)

    def list(self, prefix: str = "") -> list[str]:
        base = self._path(prefix) if prefix else self.bucket + (f"/{self.prefix}" if self.prefix else "")
        root = self.bucket + (f"/{self.prefix}/" if self.prefix else "/")
        found = self._call("LIST", prefix, lambda: self.fs.find(base))
        return sorted(p[len(root) :] for p in found if p.startswith(root))

    def delete(self, key: str) -> None:
        path = self._path(key)

        def rm() -> None:
            try:
                self.fs.rm_file(path)
            except FileNotFoundError:
                pass

        self._call("DELETE", key, rm)

    def close(self) -> None:
        """Nothing to release explicitly: the client belongs to the process."""
