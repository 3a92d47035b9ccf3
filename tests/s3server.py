"""A real S3-protocol server on 127.0.0.1 for tests and benchmarks: moto's standalone server, in a subprocess.

Not an in-process mock: the code under test talks HTTP to a separate process, exactly as it talks to a
cloud object store, so signing, ranged GETs, conditional puts, error codes and forked DataLoader workers
are all exercised for real. The server enforces credentials (moto's IAM authentication is switched on
after the few set-up requests that create the test user), so a bad key is refused as it would be on AWS.

``S3Server.start()`` picks a free port, waits until the server answers, creates an IAM user with an
access key allowed ``s3:*`` and one bucket; ``env()`` is the standard environment (``AWS_ENDPOINT_URL``,
``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``) that is all datakit needs; ``environment()`` applies it to
this process for a block.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

REGION = "us-east-1"
# set-up requests served without authentication: create_user, create_access_key, put_user_policy
_SETUP_REQUESTS = 3
_POLICY = {"Version": "2012-10-17", "Statement": [{"Effect": "Allow", "Action": "s3:*", "Resource": "*"}]}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class S3Server:
    bucket: str = "datakit-test"
    port: int = 0
    key_id: str = ""
    secret: str = ""
    proc: subprocess.Popen | None = field(default=None, repr=False)

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        return {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": self.key_id,
            "AWS_SECRET_ACCESS_KEY": self.secret,
            "AWS_DEFAULT_REGION": REGION,
        }

    @contextmanager
    def environment(self) -> Iterator[S3Server]:
        """``env()`` in this process's environment inside the block, the previous values restored after."""
        saved = {k: os.environ.get(k) for k in self.env()}
        os.environ.update(self.env())
        try:
            yield self
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def start(self, timeout: float = 30.0) -> S3Server:
        self.port = self.port or free_port()
        env = dict(os.environ, INITIAL_NO_AUTH_ACTION_COUNT=str(_SETUP_REQUESTS))
        for k in ("AWS_ENDPOINT_URL", "AWS_PROFILE"):
            env.pop(k, None)
        code = (
            "import sys; from moto.server import ThreadedMotoServer as S;"
            f"s = S(ip_address='127.0.0.1', port={self.port}, verbose=False); s.start();"
            "sys.stdout.write('ready\\n'); sys.stdout.flush(); sys.stdin.read(); s.stop()"
        )
        # stdin is the lifeline: when this process dies (even by SIGKILL) the server reads EOF and exits
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != b"ready":
            self.stop()
            raise RuntimeError(f"moto server did not start on port {self.port}")
        deadline = time.time() + timeout
        while True:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1):
                    break
            except OSError:
                if time.time() > deadline:
                    self.stop()
                    raise RuntimeError(f"moto server on port {self.port} does not answer") from None
                time.sleep(0.05)
        self._setup()
        return self

    def _setup(self) -> None:
        import boto3

        kw = dict(endpoint_url=self.endpoint, region_name=REGION)
        iam = boto3.client("iam", aws_access_key_id="setup", aws_secret_access_key="setup", **kw)
        iam.create_user(UserName="datakit")
        key = iam.create_access_key(UserName="datakit")["AccessKey"]
        iam.put_user_policy(UserName="datakit", PolicyName="s3", PolicyDocument=json.dumps(_POLICY))
        self.key_id, self.secret = key["AccessKeyId"], key["SecretAccessKey"]
        self.client().create_bucket(Bucket=self.bucket)

    def client(self):
        import boto3

        return boto3.client(
            "s3",
            endpoint_url=self.endpoint,
            region_name=REGION,
            aws_access_key_id=self.key_id,
            aws_secret_access_key=self.secret,
        )

    def pause(self) -> None:
        """Freeze the server (SIGSTOP): the kernel still accepts connections, nothing answers them -- a stalled
        object store. Use a server of your own for this, never the session's shared one."""
        assert self.proc is not None, "the server is not running"
        os.kill(self.proc.pid, signal.SIGSTOP)

    def resume(self) -> None:
        """Let a paused server go on (SIGCONT); the requests that waited are then answered."""
        if self.proc is not None:
            os.kill(self.proc.pid, signal.SIGCONT)

    def stop(self) -> None:
        if self.proc is None:
            return
        self.resume()  # a paused server could not read its lifeline's EOF
        try:
            if self.proc.stdin:
                self.proc.stdin.close()
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.proc = None

    def __enter__(self) -> S3Server:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
