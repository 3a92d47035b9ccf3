"""The local Ray cluster a conversion starts: loopback only, and gone with its driver.

Why: Ray's servers have no authentication, and by default a ``ray.init()`` on Linux binds the GCS, the
raylet and every worker to all interfaces (``*:port``), so anyone on the network could submit code. Ray
itself binds to 127.0.0.1 when the node's IP is the loopback address, which it chooses for a local session
only where "clusters are not supported" (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``). ``init_local`` sets
that switch for the duration of ``ray.init`` (Ray's child processes inherit it), so every Ray process of
the session listens on 127.0.0.1 only. Joining a cluster with ``--address`` is left exactly as the user
configured it (``init_cluster``; a loopback address is kept literal, which Ray would otherwise rewrite).

Joining is bounded in time: ``ray.init(address=...)`` waits without end on an address where no cluster
answers (``127.0.0.1:1`` held a conversion past 120 s). ``init_cluster`` first asks the address for a gRPC
server's greeting (Ray's GCS and its client server both speak gRPC: an HTTP/2 SETTINGS frame answers the
HTTP/2 preface), so a refused, silent or non-Ray address is one line at once or after ``timeout`` seconds,
and then runs ``ray.init`` itself under the same deadline (``--connect-timeout``, default 30 s).

Second, a driver killed with ``kill -9`` takes its GCS and raylet with it, but Ray's two agents
(``ray::DashboardAgent``, ``ray::RuntimeEnvAgent``) notice within ~2 s and then block for up to 60 s in a
hard-coded ``publish_error(..., timeout=60)`` to the GCS that is already gone. ``init_local`` therefore
starts a tiny watchdog process that holds a pipe from the driver: when the pipe closes (the driver exited
in any way), it kills the Ray processes this session started, recorded by pid *and* start time (so a reused
pid is never hit), and nothing else.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from datakit.processes import start_ticks

LOOPBACK_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
CONNECT_TIMEOUT = 30.0  # seconds a conversion waits for the cluster named by --address
_watchdog: subprocess.Popen | None = None


def init_local(num_cpus: int | None = None, **kwargs) -> None:
    """``ray.init`` for a private single-node session: loopback only, no dashboard, a watchdog."""
    global _watchdog
    import ray

    before = {pid for pid, _ in _descendants(os.getpid())}
    with _loopback():
        ray.init(
            num_cpus=num_cpus or os.cpu_count(),
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
            **kwargs,
        )
    started = [(pid, st) for pid, st in _descendants(os.getpid()) if pid not in before and _is_ray(pid)]
    _watchdog = _start_watchdog(started)


class ClusterUnreachable(RuntimeError):
    """No Ray cluster answered at the address within the connect timeout."""


def init_cluster(address: str, timeout: float | None = CONNECT_TIMEOUT) -> None:
    """Join an existing cluster at ``address`` exactly as given, within ``timeout`` seconds (None: Ray's own
    waiting, unbounded). Ray rewrites a loopback address (127.0.0.1:6379) to this machine's network address,
    where a cluster bound to loopback does not listen; the switch keeps it literal. Any other address is
    passed through untouched."""
    import ray

    host, port = split_address(address)
    deadline = None if timeout is None else time.monotonic() + timeout
    if port is not None and timeout is not None:
        probe_grpc(address, host, port, timeout)
    if host in ("localhost", "::1") or host.startswith("127."):
        with _loopback():
            _bounded(lambda: ray.init(address=address, log_to_driver=False), address, timeout, deadline)
    else:
        _bounded(lambda: ray.init(address=address, log_to_driver=False), address, timeout, deadline)


def split_address(address: str) -> tuple[str, int | None]:
    """(host, port) of ``host:port``, ``ray://host:port`` or ``[v6]:port``; port None where there is none
    (``auto``: Ray looks the address up itself)."""
    rest = address.split("://", 1)[-1]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        return rest.strip("[]"), None
    return host.strip("[]"), int(port)


def probe_grpc(address: str, host: str, port: int, timeout: float) -> None:
    """Refuse (``ClusterUnreachable``, one line) an address where no gRPC server greets us within ``timeout``:
    send the HTTP/2 connection preface and an empty SETTINGS frame, expect a SETTINGS frame back."""
    why = f"see `ray status --address {address}` on the cluster; --connect-timeout sets the wait"
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.settimeout(timeout)
            sock.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")
            head = b""
            while len(head) < 9:
                chunk = sock.recv(9 - len(head))
                if not chunk:
                    raise ClusterUnreachable(
                        f"--address {address}: the server there closed the connection; it is not a Ray "
                        f"cluster (expected its GCS or client port; {why})"
                    )
                head += chunk
    except TimeoutError:
        raise ClusterUnreachable(
            f"--address {address}: no Ray cluster answered within {timeout:g} s ({why})"
        ) from None
    except OSError as exc:
        reason = exc.strerror or str(exc) or type(exc).__name__
        raise ClusterUnreachable(f"--address {address}: cannot connect: {reason} ({why})") from None
    if head[3] != 0x04:
        raise ClusterUnreachable(
            f"--address {address}: the server there does not speak gRPC; it is not a Ray cluster ({why})"
        )


class _NoThreadWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "SIGTERM handler is not set" not in record.getMessage()


def _bounded(join, address: str, timeout: float | None, deadline: float | None) -> None:
    """``join()`` (``ray.init``) in a helper thread, waited on until ``deadline``. A join still waiting then is
    left behind (a daemon thread; the command exits on the error) and reported in one line."""
    if timeout is None or deadline is None:
        join()
        return
    if threading.current_thread() is threading.main_thread():
        # what ray.init does in the main thread: SIGTERM exits cleanly (atexit handlers run)
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(signum))
    failure: list[BaseException] = []

    def run() -> None:
        try:
            join()
        except BaseException as exc:  # noqa: BLE001 - handed to the waiting thread
            failure.append(exc)

    quiet = _NoThreadWarning()
    worker_log = logging.getLogger("ray._private.worker")
    worker_log.addFilter(quiet)
    try:
        thread = threading.Thread(target=run, name="ray-init", daemon=True)
        thread.start()
        thread.join(max(0.0, deadline - time.monotonic()))
    finally:
        worker_log.removeFilter(quiet)
    if thread.is_alive():
        raise ClusterUnreachable(
            f"--address {address}: the Ray cluster did not accept this driver within {timeout:g} s "
            "(--connect-timeout sets the wait)"
        )
    if failure:
        exc = failure[0]
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise ClusterUnreachable(f"--address {address}: could not join the Ray cluster: {msg}") from exc


@contextmanager
def _loopback() -> Iterator[None]:
    """Ray chooses 127.0.0.1 as this node's IP inside the block (and its child processes inherit it)."""
    from ray._private import ray_constants

    old_env, old_const = os.environ.get(LOOPBACK_SWITCH), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[LOOPBACK_SWITCH] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False  # read at call time by ray._private.services
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = old_const
        if old_env is None:
            os.environ.pop(LOOPBACK_SWITCH, None)
        else:
            os.environ[LOOPBACK_SWITCH] = old_env


def shutdown_local() -> None:
    """``ray.shutdown`` and then let the watchdog remove whatever of the session is left."""
    global _watchdog
    import ray

    ray.shutdown()
    dog, _watchdog = _watchdog, None
    if dog is not None and dog.stdin is not None:
        dog.stdin.close()
        try:
            dog.wait(timeout=10)
        except subprocess.TimeoutExpired:
            dog.kill()


# -- processes ------------------------------------------------------------------------------------------------
_start_time = start_ticks  # (pid, start) pairs identify the session's processes across PID reuse


def _descendants(root: int) -> list[tuple[int, int]]:
    """(pid, start time) of every live descendant of ``root`` (Linux /proc; empty elsewhere)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir() if Path("/proc").is_dir() else []:
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(entry.name))
    out, stack = [], list(children.get(root, []))
    while stack:
        pid = stack.pop()
        st = _start_time(pid)
        if st is not None:
            out.append((pid, st))
        stack.extend(children.get(pid, []))
    return out


def _is_ray(pid: int) -> bool:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    return cmd.startswith("ray::") or f"{os.sep}ray{os.sep}" in cmd


def _start_watchdog(pids: list[tuple[int, int]]) -> subprocess.Popen | None:
    if not pids or not Path("/proc").is_dir():
        return None
    dog = subprocess.Popen(
        [sys.executable, "-m", "datakit.convert.ray_local"],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # a Ctrl-C to the driver's process group must not kill the watchdog first
    )
    assert dog.stdin is not None
    dog.stdin.write((json.dumps(pids) + "\n").encode())
    dog.stdin.flush()
    return dog


def _reap(pids: list[tuple[int, int]]) -> None:
    """Kill the recorded processes that still exist with the same start time (TERM, then KILL)."""
    alive = [pid for pid, st in pids if _start_time(pid) == st]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in alive:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.time() + 2.0
        while alive and time.time() < deadline:
            alive = [pid for pid, st in pids if _start_time(pid) == st]
            time.sleep(0.05)
        if not alive:
            return


def _watchdog_main() -> None:
    pids = [tuple(p) for p in json.loads(sys.stdin.buffer.readline())]
    sys.stdin.buffer.read()  # blocks until the driver closes the pipe or dies
    time.sleep(0.5)  # a graceful ray.shutdown() gets the first chance
    _reap(pids)  # type: ignore[arg-type]


if __name__ == "__main__":
    _watchdog_main()
