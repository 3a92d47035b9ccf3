"""Shared fixtures: one Ray session for every test that needs Ray (Ray takes seconds to start)."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session")
def ray_session():
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    from datakit.convert.ray_local import init_local, shutdown_local

    if not ray.is_initialized():
        init_local(num_cpus=2)  # what `datakit convert` starts: loopback only, reaped with this process
    yield ray
    shutdown_local()


@pytest.fixture(scope="session")
def s3_server():
    """One real S3-protocol server (moto's standalone server, a subprocess) on 127.0.0.1 for the session.

    Tests that use it get the standard AWS_* environment through ``s3_env`` (function scope, restored after).
    """
    pytest.importorskip("moto.server")
    from tests.s3server import S3Server

    server = S3Server(bucket="datakit-test").start()
    yield server
    server.stop()


@pytest.fixture
def s3_env(s3_server, monkeypatch):
    """The S3 server's standard environment for one test; returns the server (bucket: ``server.bucket``)."""
    for key, value in s3_server.env().items():
        monkeypatch.setenv(key, value)
    return s3_server
