"""How long an ``S3Store`` request may wait on the object store, and how often it is asked again.

Why one policy of our own: botocore retries a request, s3fs retries the call around it, and the two multiply
(5 x 5 attempts of a 15 s read timeout: a paused server held a client for minutes with nothing said). The
client is built with both switched off (one attempt each, ``datakit.store.s3``) and every store operation goes
through ``retrying`` here: a bounded number of attempts with exponential backoff, on transient faults only
(a refused or timed-out connection, a read timeout, a dropped connection, a 5xx or throttling answer), then
one line naming the endpoint, the operation and the key. A stall shorter than the budget is invisible: the
operation simply finishes later, with the same bytes.

Configured by the environment (read when a client is built; defaults in ``S3Timeouts``):

* ``DATAKIT_S3_TIMEOUT`` -- seconds to connect, and seconds any one read of a response may wait (default 20);
* ``DATAKIT_S3_RETRIES`` -- attempts after the first (default 4; 0 = no retry);
* ``DATAKIT_S3_BACKOFF`` -- the first wait between attempts in seconds, doubled each time, at most 8 s
  (default 0.5).

With the defaults an unreachable store is reported after at most about 5 x 20 + 7.5 = 107.5 s.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TypeVar

from datakit.fields import Rule, parse_text

T = TypeVar("T")

TIMEOUT_VAR, RETRIES_VAR, BACKOFF_VAR = "DATAKIT_S3_TIMEOUT", "DATAKIT_S3_RETRIES", "DATAKIT_S3_BACKOFF"
ENV_VARS = (TIMEOUT_VAR, RETRIES_VAR, BACKOFF_VAR)
MAX_WAIT = 8.0  # the backoff never waits longer than this between two attempts
_RETRY_CODES = {"SlowDown", "Throttling", "ThrottlingException", "RequestTimeout", "InternalError"}
_RETRY_CODES |= {"ServiceUnavailable", "RequestTimeTooSkewed"}


@dataclass(frozen=True)
class S3Timeouts:
    """Per-request timeout, retries after the first attempt, first backoff wait (seconds)."""

    timeout: float = 20.0
    retries: int = 4
    backoff: float = 0.5

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> S3Timeouts:
        """The policy the environment asks for; a bad value is one line naming the variable and the value."""
        env = os.environ if environ is None else environ
        d = cls()
        timeout, retries, backoff = d.timeout, d.retries, d.backoff
        if env.get(TIMEOUT_VAR, "").strip():
            timeout = parse_text(env[TIMEOUT_VAR], float, Rule(gt=0), TIMEOUT_VAR)
        if env.get(RETRIES_VAR, "").strip():
            retries = parse_text(env[RETRIES_VAR], int, Rule(ge=0, le=100), RETRIES_VAR)
        if env.get(BACKOFF_VAR, "").strip():
            backoff = parse_text(env[BACKOFF_VAR], float, Rule(ge=0, le=MAX_WAIT), BACKOFF_VAR)
        return cls(float(timeout), int(retries), float(backoff))

    def wait(self, attempt: int) -> float:
        """Seconds to wait after failed attempt number ``attempt`` (0-based) before the next one."""
        return min(self.backoff * 2.0**attempt, MAX_WAIT)

    def budget(self) -> float:
        """About the longest an unreachable store is waited on for one operation (each attempt's timeout plus
        every backoff wait)."""
        return (self.retries + 1) * self.timeout + sum(self.wait(i) for i in range(self.retries))

    def describe(self) -> str:
        return (
            f"each request waits {TIMEOUT_VAR}={self.timeout:g} s, retried {RETRIES_VAR}={self.retries} "
            f"times with backoff from {BACKOFF_VAR}={self.backoff:g} s"
        )


def _exception_chain(exc: BaseException) -> list[BaseException]:
    seen: list[BaseException] = []
    cur: BaseException | None = exc
    while cur is not None and all(cur is not s for s in seen) and len(seen) < 16:
        seen.append(cur)
        cur = cur.__cause__ or cur.__context__
    return seen


def is_transient(exc: BaseException) -> bool:
    """True for a fault that asking again may cure: no connection, a timeout, a dropped connection, a 5xx or
    throttling answer. Missing objects, refused credentials and bad requests are never retried."""
    from botocore import exceptions as bx

    transient: tuple[type[BaseException], ...] = (
        bx.ConnectionError,  # refused, connect timeout, closed, proxy
        bx.HTTPClientError,  # read timeout and other transport faults
        bx.ResponseStreamingError,
        TimeoutError,  # asyncio.TimeoutError is TimeoutError
        ConnectionError,  # the built-in: reset, aborted, refused
    )
    try:
        import aiohttp

        transient += (aiohttp.ClientConnectionError, aiohttp.ClientPayloadError)
    except ImportError:  # pragma: no cover - s3fs depends on aiohttp
        pass
    try:
        from fsspec.exceptions import FSTimeoutError

        transient += (FSTimeoutError,)
    except ImportError:  # pragma: no cover
        pass
    for e in _exception_chain(exc):
        if isinstance(e, (FileNotFoundError, PermissionError, FileExistsError)):
            return False
        if isinstance(e, transient):
            return True
        response = getattr(e, "response", None)
        if isinstance(response, dict):
            status = response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0
            code = response.get("Error", {}).get("Code", "")
            if int(status) >= 500 or code in _RETRY_CODES:
                return True
    return False


def retrying(
    fn: Callable[[], T],
    policy: S3Timeouts,
    fail: Callable[[BaseException, int, float], BaseException],
    sleep: Callable[[float], None] = time.sleep,
) -> T:
    """``fn()``, asked again after a transient fault up to ``policy.retries`` times with exponential backoff;
    any other fault, or the last transient one, is raised as ``fail(exc, attempts, seconds)`` (which may
    return ``exc`` itself: it is then re-raised as it is)."""
    started = time.monotonic()
    attempt = 0
    while True:
        try:
            return fn()
        except Exception as exc:  # noqa: BLE001 - classified here; the caller decides what it becomes
            if is_transient(exc) and attempt < policy.retries:
                sleep(policy.wait(attempt))
                attempt += 1
                continue
            err = fail(exc, attempt + 1, time.monotonic() - started)
            if err is exc:
                raise
            raise err from exc
