"""Ray as `datakit convert` uses it: a private session on loopback, gone with its driver, and a real
two-node cluster joined with --address whose output equals a local conversion byte for byte.

Clusters started here use their own --temp-dir and are stopped by signalling exactly the processes they
started (``ray stop`` would stop every Ray process on the machine, other users' included).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.convert.ray_local import _descendants, _is_ray, _reap, _start_time
from datakit.format import manifest as mf
from datakit.synth import SynthConfig, write_raw

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc")


def _listening(pids: set[int]) -> dict[int, list[str]]:
    """pid -> the local addresses of its listening TCP sockets (from /proc: no ss/psutil needed)."""
    inodes: dict[str, str] = {}
    for name in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{name}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A":  # LISTEN
                inodes[f[9]] = _addr(f[1])
    out: dict[int, list[str]] = {}
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:[") and target[8:-1] in inodes:
                out.setdefault(pid, []).append(inodes[target[8:-1]])
    return out


def _addr(hexaddr: str) -> str:
    ip, port = hexaddr.split(":")
    raw = bytes.fromhex(ip)
    if len(raw) == 4:
        host = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # /proc stores IPv6 as four little-endian 32-bit words
        host = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4)))
    return f"{host}:{int(port, 16)}"


def _loopback(addr: str) -> bool:
    host = addr.rsplit(":", 1)[0]
    return host.startswith("127.") or host in ("::1", "::ffff:127.0.0.1") or host.startswith("::ffff:127.")


@pytest.fixture
def ray_tmp():
    """A short dedicated --temp-dir (Ray's socket paths must stay under 108 bytes)."""
    path = tempfile.mkdtemp(prefix="dkray-", dir="/tmp")
    yield Path(path)
    shutil.rmtree(path, ignore_errors=True)


def _ray_pids(root: int) -> set[int]:
    return {pid for pid, _ in _descendants(root) if _is_ray(pid)}


def test_local_session_listens_on_loopback_only(ray_session) -> None:
    ray = ray_session
    ray.get([ray.remote(lambda: 0).remote() for _ in range(2)])  # workers are up and listening
    socks = _listening(_ray_pids(os.getpid()))
    flat = [a for addrs in socks.values() for a in addrs]
    assert len(flat) >= 3, f"expected GCS, raylet and worker servers, found {socks}"
    wide = {pid: a for pid, a in socks.items() if not all(map(_loopback, a))}
    assert not wide, f"Ray processes listening beyond loopback: {wide}"


DRIVER = """
import json, os, sys, time
import ray
from datakit.convert.ray_local import init_local, _descendants, _is_ray
init_local(num_cpus=1, _temp_dir=sys.argv[1])
ray.get(ray.remote(lambda: 0).remote())
print(json.dumps([p for p in _descendants(os.getpid()) if _is_ray(p[0])]), flush=True)
time.sleep(300)
"""


@pytest.mark.slow  # a Ray start of its own: ~15 s on the shared 2-core box
def test_killed_driver_takes_its_ray_processes_along(ray_tmp: Path) -> None:
    """kill -9 of a driver: its Ray processes (agents included, which Ray leaves for ~60 s) go within 15 s."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", DRIVER, str(ray_tmp)], stdout=subprocess.PIPE, env=env, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line, "the driver did not start Ray"
        procs = [tuple(p) for p in json.loads(line)]
        names = {Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0")[0].decode() for p, _ in procs}
        assert {"ray::DashboardAgent", "ray::RuntimeEnvAgent"} <= names, names
    finally:
        proc.kill()
        proc.wait()
    deadline = time.time() + 15
    while time.time() < deadline and any(_start_time(p) == st for p, st in procs):
        time.sleep(0.2)
    left = [p for p, st in procs if _start_time(p) == st]
    _reap(procs)  # never leave them behind, even when the assertion fails
    assert not left, f"Ray processes outlived their killed driver by 15 s: {left}"


# -- a real two-node cluster on 127.0.0.1 ----------------------------------------------------------------------
# A joining node: Ray maps --node-ip-address 127.0.0.1 to this machine's network address (and refuses to
# join at all with the loopback switch), so the second node keeps the literal address by this one override:
# both nodes then listen on loopback only, as the test must not expose anything to the network.
WORKER_NODE = """
import sys
import ray._private.services as services
services.resolve_ip_for_localhost = lambda host: host
from ray.scripts.scripts import main
sys.argv = ["ray", "start", *sys.argv[1:]]
main()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _wait_nodes(address: str, n: int, env: dict, timeout: float = 90) -> list[str]:
    probe = (
        "import json, ray\n"
        "from datakit.convert.ray_local import init_cluster\n"
        f"init_cluster({address!r})\n"
        "print(json.dumps([x['NodeID'] for x in ray.nodes() if x['Alive']]))\n"
    )
    deadline = time.time() + timeout
    while True:
        out = subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=60
        )
        nodes = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else []
        if len(nodes) >= n or time.time() > deadline:
            return nodes
        time.sleep(1)


@contextmanager
def two_node_cluster(
    env: dict, ray_tmp: Path, worker_args: list[str] | None = None, timeout: float = 90
) -> Iterator[tuple[str, list[subprocess.Popen], list[str]]]:
    """A real two-node Ray cluster on loopback (a head, then a second node joining it), one CPU each:
    (its address, the ``ray start`` processes, the node ids). Stopped on leaving the block (``stop_cluster``)."""
    port = _free_port()
    address = f"127.0.0.1:{port}"
    common = ["--block", "--num-cpus", "1", "--disable-usage-stats", "--node-ip-address", "127.0.0.1"]
    head = subprocess.Popen(
        [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--port", str(port), *common,
         "--temp-dir", str(ray_tmp), "--include-dashboard", "false"],
        env={**env, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"},  # the head binds to loopback
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    roots = [head]
    try:
        deadline = time.time() + timeout
        while not _port_open(port):
            assert head.poll() is None and time.time() < deadline, "the head node did not come up"
            time.sleep(0.2)
        worker = subprocess.Popen(
            [sys.executable, "-c", WORKER_NODE, "--address", address, *common, *(worker_args or [])],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        roots.append(worker)
        nodes = _wait_nodes(address, 2, env)
        assert len(nodes) == 2, f"the second node did not join: {nodes}"
        yield address, roots, nodes
    finally:
        stop_cluster(roots)


@pytest.mark.slow  # ~25 s alone, ~55 s on the shared 2-core box: two `ray start`s, a convert, a stop
def test_two_node_cluster_equals_local_conversion(tmp_path: Path, ray_tmp: Path) -> None:
    raw = tmp_path / "raw"
    write_raw(raw, SynthConfig(n=12, size=(24, 32), seed=11), progress=False)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAY_DEDUP_LOGS": "0"}
    with two_node_cluster(env, ray_tmp, ["--resources", '{"second_node": 1}']) as (address, roots, nodes):
        cluster_pids = {r.pid for r in roots} | {p for r in roots for p in _ray_pids(r.pid)}
        wide = {p: a for p, a in _listening(cluster_pids).items() if not all(map(_loopback, a))}
        assert not wide, f"cluster processes listening beyond loopback: {wide}"

        out = tmp_path / "cluster"
        args = ["convert", "procedural", "--src", str(raw), "--out", str(out), "--shard-size", "2"]
        proc = subprocess.run(
            [sys.executable, "-m", "datakit.cli", *args, "--address", address, "--quiet"],
            capture_output=True, text=True, env=env, timeout=180,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        ray_info = json.loads((out / mf.PROVENANCE_FILE).read_text())["ray"]
        per_node = ray_info["shards_per_node"]
        assert set(per_node) == set(nodes), f"tasks ran on {per_node}, cluster nodes are {nodes}"
        assert sum(per_node.values()) == 6

    local = tmp_path / "local"
    convert(ConvertConfig("procedural", raw, local, shard_size=2, use_ray=False, progress=False))
    assert mf.read_manifest(out).equals(mf.read_manifest(local))
    files = sorted(p.relative_to(out) for p in (out / "shards").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(local) for p in (local / "shards").rglob("*") if p.is_file())
    assert len(files) >= 6
    for rel in files:
        assert (out / rel).read_bytes() == (local / rel).read_bytes(), f"{rel} differs"


def stop_cluster(roots: list[subprocess.Popen]) -> None:
    """Stop the nodes this test started, and only them: SIGTERM to each `ray start --block` (it stops its
    own processes), then the watchdog's reaper for anything of theirs still alive."""
    procs = [(r.pid, _start_time(r.pid)) for r in roots] + [d for r in roots for d in _descendants(r.pid)]
    procs = [(p, st) for p, st in procs if st is not None]
    for r in roots:
        if r.poll() is None:
            r.send_signal(signal.SIGTERM)
    deadline = time.time() + 20
    while time.time() < deadline and any(_start_time(p) == st for p, st in procs):
        time.sleep(0.2)
    _reap(procs)
    for r in roots:
        try:
            r.wait(timeout=5)
        except subprocess.TimeoutExpired:
            r.kill()
    left = [p for p, st in procs if _start_time(p) == st]
    assert not left, f"cluster processes still running: {left}"
