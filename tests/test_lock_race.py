"""The object-store writer lock under a race: never two holders, also when breaking a stale lock.

Issue 20, 3.5: breaking a stale lock on s3:// was read, delete, create; two processes that both read the stale
record could each delete what the other had just created, and in 1 of 10 rounds two writers held the lock at
once. Here 3 processes race for the lock of one s3:// output on the local S3 server, round after round, every
other round starting from a stale lock left by a dead process on this host. Each records when it held the
lock (after taking it, before releasing it); no two of those intervals may overlap, and every round has a
holder (the race has a winner, a stale lock does not block everyone).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from datakit.store.core import open_store
from datakit.store.lock import LOCK_NAME

RACERS = 3
HOLD_S = 0.15
LEAD_S = 0.25  # each round starts at a common instant this far ahead, so the racers start together

WORKER = r"""
import json, os, sys, time
from pathlib import Path
from datakit.store.core import open_store
from datakit.store.lock import OutputLocked, store_lock

url, folder, rounds, hold = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
store = open_store(url)
store.exists("warm-up")  # the connection is made before the first round
(folder / f"ready-{os.getpid()}").write_text("")
import faulthandler
for r in range(rounds):
    faulthandler.dump_traceback_later(20, exit=True)  # a racer stuck in a round says where, on stderr
    go = folder / f"go-{r}"
    while not go.exists():
        time.sleep(0.002)
    start = float(go.read_text())
    while time.time() < start:
        pass
    record = {"pid": os.getpid(), "round": r}
    try:
        with store_lock(store, "race"):
            record["acquired"] = time.time()
            time.sleep(hold)
            record["released"] = time.time()
    except OutputLocked as exc:
        record["refused"] = str(exc)
    part = folder / f"part-{r}-{os.getpid()}"
    part.write_text(json.dumps(record))
    part.rename(folder / f"done-{r}-{os.getpid()}.json")  # whole, never read half-written
"""


def _dead_pid() -> int:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    return int(done.stdout)


def _wait(predicate, what: str, timeout: float = 60.0) -> None:
    deadline = time.time() + timeout
    while not predicate():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


@pytest.mark.parametrize("rounds", [6, pytest.param(24, marks=pytest.mark.slow)])
def test_three_racers_never_hold_the_s3_lock_together(s3_env, tmp_path: Path, rounds: int) -> None:
    """6 rounds in the fast suite (3 from a stale lock), 24 in the slow one."""
    url = f"s3://{s3_env.bucket}/race-{uuid.uuid4().hex[:8]}"
    store = open_store(url)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, url, str(tmp_path), str(rounds), str(HOLD_S)],
            stdout=subprocess.DEVNULL,
            stderr=(tmp_path / f"stderr-{i}").open("wb"),
            cwd=Path(__file__).resolve().parents[1],
        )
        for i in range(RACERS)
    ]
    records: list[dict] = []
    try:
        _wait(lambda: len(list(tmp_path.glob("ready-*"))) == RACERS, "the racers to start")
        for r in range(rounds):
            stale = r % 2 == 0
            if stale:  # what a conversion killed with kill -9 on this host leaves behind
                dead = {"pid": _dead_pid(), "host": socket.gethostname(), "started": f"round {r}", "token": r}
                store.write_bytes(LOCK_NAME, json.dumps(dead).encode())
            (tmp_path / "go.part").write_text(repr(time.time() + LEAD_S))
            (tmp_path / "go.part").rename(tmp_path / f"go-{r}")  # whole, never read half-written
            pattern = f"done-{r}-*.json"
            _wait(
                lambda p=pattern: len(list(tmp_path.glob(p))) == RACERS,
                f"round {r}: "
                + " | ".join((tmp_path / f"stderr-{i}").read_text()[-3000:] for i in range(RACERS)),
            )
            got = [json.loads(p.read_text()) for p in sorted(tmp_path.glob(pattern))]
            holders = [g for g in got if "acquired" in g]
            assert holders, f"round {r} ({'stale' if stale else 'clean'}): nobody got the lock: {got}"
            assert not store.exists(LOCK_NAME), f"round {r}: the lock outlived its holders"
            records += holders
    finally:
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    errors = [(tmp_path / f"stderr-{i}").read_text() for i in range(RACERS)]
    assert all(p.returncode == 0 for p in procs), errors
    spans = sorted((g["acquired"], g["released"], g["pid"], g["round"]) for g in records)
    for (_, end, pa, ra), (start, _, pb, rb) in zip(spans, spans[1:]):
        assert start >= end, f"two holders at once: pid {pa} (round {ra}) and pid {pb} (round {rb})"
    assert sum("breaking the stale writer lock" in e for e in errors) >= 1
    leftovers = [k for k in store.list() if k.startswith(LOCK_NAME)]
    assert leftovers == [], leftovers  # no lock and no break marker left behind
