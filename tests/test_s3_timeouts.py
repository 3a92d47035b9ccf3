"""An object store that does not answer, run as a user runs it: `datakit` in a subprocess, one line, bounded time.

The stall tests freeze a moto server of their own (SIGSTOP, ``S3Server.pause``), never the session's shared
one, so other tests are not stalled. The retry policy comes from the environment (``datakit.store.s3_retry``):
small values keep every case to seconds.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.s3server import S3Server, free_port

DATAKIT = str(Path(sys.executable).with_name("datakit"))
FAST = {"DATAKIT_S3_TIMEOUT": "1", "DATAKIT_S3_RETRIES": "2", "DATAKIT_S3_BACKOFF": "0.1"}


def _env(extra: dict[str, str], drop: tuple[str, ...] = ()) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("AWS_", "DATAKIT_S3_"))}
    env.update(AWS_EC2_METADATA_DISABLED="true", AWS_CONFIG_FILE="/nonexistent", NO_PROXY="127.0.0.1")
    env.update(AWS_SHARED_CREDENTIALS_FILE="/nonexistent")
    env.update(extra)
    for k in drop:
        env.pop(k, None)
    return env


def _datakit(
    args: list[str], env: dict[str, str], timeout: float = 120
) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    proc = subprocess.run([DATAKIT, *args], env=env, capture_output=True, text=True, timeout=timeout)
    return proc, time.monotonic() - t0


def _one_line(proc: subprocess.CompletedProcess, *expected: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1, err
    for text in expected:
        assert text in err, err
    return err


@pytest.fixture(scope="module")
def stall_server(tmp_path_factory):
    """A server of this module's own, holding one converted procedural dataset at s3://stall/ds."""
    pytest.importorskip("moto.server")
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    server = S3Server(bucket="stall").start()
    raw = tmp_path_factory.mktemp("stall") / "raw"
    write_raw(raw, SynthConfig(n=3, size=24, seed=0), progress=False)
    with server.environment():
        convert(
            ConvertConfig("procedural", raw, "s3://stall/ds", use_ray=False, progress=False, shard_size=2)
        )
    yield server
    server.stop()


def test_an_endpoint_with_nothing_listening_is_one_line() -> None:
    endpoint = f"http://127.0.0.1:{free_port()}"
    env = _env({"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "k", "AWS_SECRET_ACCESS_KEY": "s", **FAST})
    proc, seconds = _datakit(["inspect", "s3://bucket/ds"], env)
    _one_line(proc, "datakit inspect: error:", endpoint, "GET s3://bucket/ds/manifest.parquet", "3 attempts")
    assert seconds < 30


def test_missing_credentials_is_one_line(s3_server) -> None:
    env = _env({"AWS_ENDPOINT_URL": s3_server.endpoint, "AWS_DEFAULT_REGION": "us-east-1", **FAST})
    proc, _ = _datakit(["inspect", f"s3://{s3_server.bucket}/nothing"], env)
    _one_line(proc, "no usable credentials", f"s3://{s3_server.bucket}/nothing", "AWS_ACCESS_KEY_ID")


def test_a_bad_timeout_setting_names_the_variable(s3_server) -> None:
    env = _env({**s3_server.env(), "DATAKIT_S3_TIMEOUT": "soon"})
    proc, _ = _datakit(["inspect", f"s3://{s3_server.bucket}/nothing"], env)
    _one_line(proc, "DATAKIT_S3_TIMEOUT='soon': expected a number > 0")


def test_a_stall_longer_than_the_budget_is_one_line_in_bounded_time(stall_server) -> None:
    env = _env({**stall_server.env(), **FAST})
    stall_server.pause()
    try:
        proc, seconds = _datakit(["inspect", "s3://stall/ds"], env, timeout=60)
    finally:
        stall_server.resume()
    err = _one_line(proc, stall_server.endpoint, "s3://stall/ds/", "no answer", "DATAKIT_S3_TIMEOUT=1")
    assert "GET" in err or "HEAD" in err, err
    # 3 attempts of 1 s plus 0.1 + 0.2 s of backoff, plus the interpreter's start: far below a hang
    assert 3.0 <= seconds < 20, seconds


def test_a_short_stall_finishes_with_identical_output(stall_server) -> None:
    env = _env({**stall_server.env(), "DATAKIT_S3_TIMEOUT": "1", "DATAKIT_S3_RETRIES": "6"})
    env["DATAKIT_S3_BACKOFF"] = "0.2"  # budget: 7 x 1 s + 0.2 + 0.4 + ... + 6.4 s, well over the stall
    quiet, _ = _datakit(["verify", "s3://stall/ds", "--quiet"], env)
    assert quiet.returncode == 0, quiet.stderr[-3000:]
    assert "OK: 3 samples checked" in quiet.stdout
    stall_server.pause()
    try:
        t0 = time.monotonic()
        proc = subprocess.Popen(
            [DATAKIT, "verify", "s3://stall/ds", "--quiet"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(4.0)  # the command's first requests wait on the frozen server
    finally:
        stall_server.resume()
    out, err = proc.communicate(timeout=120)
    seconds = time.monotonic() - t0
    assert proc.returncode == 0, err[-3000:]
    assert out == quiet.stdout
    assert seconds >= 4.0  # it did wait out the stall (and did not fail through it)


# ------------------------------------------------------------------------------------------------ the policy


def test_policy_defaults_and_budget() -> None:
    from datakit.store.s3_retry import S3Timeouts

    p = S3Timeouts.from_env({})
    assert (p.timeout, p.retries, p.backoff) == (20.0, 4, 0.5)
    assert [p.wait(i) for i in range(6)] == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0]
    assert p.budget() == pytest.approx(5 * 20 + 0.5 + 1 + 2 + 4)
    q = S3Timeouts.from_env(
        {"DATAKIT_S3_TIMEOUT": "2.5", "DATAKIT_S3_RETRIES": "0", "DATAKIT_S3_BACKOFF": "0"}
    )
    assert (q.timeout, q.retries, q.backoff) == (2.5, 0, 0.0)


def test_retrying_asks_again_only_after_transient_faults() -> None:
    from botocore.exceptions import EndpointConnectionError

    from datakit.store.s3_retry import S3Timeouts, retrying

    policy, waits = S3Timeouts(timeout=1, retries=3, backoff=0.25), []
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise EndpointConnectionError(endpoint_url="http://x")
        return "ok"

    assert retrying(flaky, policy, lambda e, n, s: RuntimeError(n), sleep=waits.append) == "ok"
    assert waits == [0.25, 0.5]

    calls.clear()

    def missing():
        calls.append(1)
        raise FileNotFoundError("gone")

    with pytest.raises(RuntimeError, match="^1$"):
        retrying(missing, policy, lambda e, n, s: RuntimeError(n), sleep=waits.append)
    assert len(calls) == 1  # a missing object is never asked for again

    def down():
        raise EndpointConnectionError(endpoint_url="http://x")

    with pytest.raises(RuntimeError, match="^4$"):  # 1 + 3 retries, then the caller's one line
        retrying(down, policy, lambda e, n, s: RuntimeError(n), sleep=lambda s: None)


class _LostAnswerFS:
    """A conditional PUT that lands but whose answer is lost (a read timeout), then the retry sees the key."""

    def __init__(self, stored: bytes | None = None) -> None:
        self.objects: dict[str, bytes] = {}
        self.preset = stored

    def pipe_file(self, path: str, data: bytes, mode: str = "overwrite") -> None:
        from botocore.exceptions import ReadTimeoutError

        if path in self.objects:
            raise FileExistsError(path)
        self.objects[path] = self.preset if self.preset is not None else data
        raise ReadTimeoutError(endpoint_url="http://x")

    def cat_file(self, path: str) -> bytes:
        return self.objects[path]


@pytest.mark.parametrize("theirs, expected", [(None, True), (b"someone else", False)])
def test_create_exclusive_after_a_lost_answer_is_ours_only_with_our_bytes(theirs, expected) -> None:
    from datakit.store.s3 import S3Store
    from datakit.store.s3_retry import S3Timeouts

    store = S3Store("s3://b/p")
    store._fs, store._pid, store._policy = _LostAnswerFS(theirs), os.getpid(), S3Timeouts(1, 2, 0.0)
    assert store.create_exclusive(".writer.lock", b"our token") is expected
