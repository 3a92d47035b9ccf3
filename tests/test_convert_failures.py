"""Failure behaviour of `datakit convert`: one writer per output, a full disk, stale temporaries, bad input.

Every case runs the real CLI (in-process or as separate processes) and checks both the message (it names
the input and what is allowed) and the exit code; none may end in a traceback.
"""

from __future__ import annotations

import errno
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datakit.cli import main as datakit_main
from datakit.convert import engine as conv
from datakit.format import manifest as mf
from datakit.sources import available_sources
from datakit.sources.base import POSITIVE, Check, validate_options
from datakit.store.core import LocalStore
from datakit.store.lock import LOCK_NAME, OutputLocked, break_lock, store_lock, writer_lock
from datakit.synth import SynthConfig, write_raw

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("raw")
    write_raw(path, SynthConfig(n=6, size=(16, 24), seed=5), progress=False)
    return path


def _cli(raw: Path, out: Path, *extra: str) -> list[str]:
    return ["convert", "procedural", "--src", str(raw), "--out", str(out), "--no-ray", "--quiet", *extra]


# -- one writer per output -------------------------------------------------------------------------------------
HOLD = """
import os, sys, time
from pathlib import Path
import datakit.convert.engine as c
from datakit.cli import main
go, started = Path(sys.argv[1]), Path(sys.argv[2])
real = c.convert_shard
def held(*a, **k):
    started.touch()
    while not go.exists():
        time.sleep(0.05)
    return real(*a, **k)
c.convert_shard = held
sys.exit(main(sys.argv[3:]))
"""


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_second_writer_is_refused_naming_the_holder(raw: Path, tmp_path: Path) -> None:
    """Two real `datakit convert` processes on one --out with different options: the second is refused
    while the first holds the lock, with the holder's pid; the first's output is intact afterwards."""
    out, go, started = tmp_path / "out", tmp_path / "go", tmp_path / "started"
    first = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(go), str(started), *_cli(raw, out, "--shard-size", "2")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=_env(),
    )
    try:
        deadline = time.time() + 60
        while not started.exists():
            assert first.poll() is None, first.communicate()[1].decode()[-2000:]
            assert time.time() < deadline, "the first conversion never started a shard"
            time.sleep(0.05)
        second = subprocess.run(
            [sys.executable, "-m", "datakit.cli", *_cli(raw, out, "--option", "depth_scale=0.002")],
            capture_output=True,
            env=_env(),
            timeout=60,
        )
        err = second.stderr.decode()
        assert second.returncode == 2, err
        assert "being written by another conversion" in err and f"pid {first.pid} " in err, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    finally:
        go.touch()
        _, ferr = first.communicate(timeout=120)
    assert first.returncode == 0, ferr.decode()[-2000:]
    prov = json.loads((out / mf.PROVENANCE_FILE).read_text())
    assert prov["options"]["depth_scale"] == 0.001 and prov["counts"]["converted"] == 6
    assert (out / LOCK_NAME).read_text() == "", "a released lock names no holder"


def test_simultaneous_writers_exactly_one_wins(raw: Path, tmp_path: Path) -> None:
    """Started together with different options: exactly one succeeds; the output carries its options."""
    out = tmp_path / "race"
    scales = ("0.001", "0.002")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "datakit.cli", *_cli(raw, out, "--option", f"depth_scale={s}")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=_env(),
        )
        for s in scales
    ]
    results = [(p.wait(timeout=120), p.stderr.read().decode()) for p in procs]
    codes = [c for c, _ in results]
    assert sorted(codes) == [0, 2], results
    winner = scales[codes.index(0)]
    loser_err = results[codes.index(2)][1]
    assert "being written by another conversion" in loser_err or "holds a different conversion" in loser_err
    prov = json.loads((out / mf.PROVENANCE_FILE).read_text())
    assert prov["options"]["depth_scale"] == float(winner)
    plan = json.loads((out / conv.PLAN_FILE).read_text())
    assert plan["fingerprint"] == prov["fingerprint"]


def test_object_store_lock_names_holder_breaks_only_dead_local_holders(tmp_path: Path) -> None:
    """The conditional-put lock used on object stores (exercised on a LocalStore, same interface)."""
    store = LocalStore(tmp_path / "bucket")
    with store_lock(store) as holder:
        assert json.loads(store.read_bytes(LOCK_NAME))["token"] == holder["token"]
        with pytest.raises(OutputLocked, match=rf"pid {os.getpid()} on host .*datakit unlock"):
            with store_lock(store):
                pass
    assert not store.exists(LOCK_NAME), "released lock object is deleted"

    # a holder on this host that no longer runs is stale: broken automatically
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    import socket

    stale = {"pid": int(dead.stdout), "host": socket.gethostname(), "started": "then", "command": "x"}
    store.write_bytes(LOCK_NAME, json.dumps(stale).encode())
    with store_lock(store):
        assert json.loads(store.read_bytes(LOCK_NAME))["pid"] == os.getpid()
    # a holder on another host may be alive: refused, and `break_lock` is the documented way out
    other = {**stale, "host": "another-host.example", "pid": 1}
    store.write_bytes(LOCK_NAME, json.dumps(other).encode())
    with pytest.raises(OutputLocked, match="another-host.example"):
        with store_lock(store):
            pass
    assert store.exists(LOCK_NAME)


def test_lock_on_a_real_s3_server(s3_env) -> None:
    """The same lock through S3's conditional put (moto's server on 127.0.0.1): exclusive, names the
    holder, deleted on release; `datakit unlock` removes one a dead run left behind."""
    import uuid

    from datakit.store.core import open_store

    url = f"s3://{s3_env.bucket}/lock-{uuid.uuid4().hex[:8]}"
    with writer_lock(url):
        with pytest.raises(
            OutputLocked, match=rf"{url} is being written by another conversion: pid {os.getpid()} "
        ):
            with writer_lock(url):
                pass
    store = open_store(url)
    assert not store.exists(LOCK_NAME)
    foreign = {"pid": 1, "host": "another-host.example", "started": "then", "command": "datakit convert ..."}
    store.write_bytes(LOCK_NAME, json.dumps(foreign).encode())
    assert datakit_main(["unlock", url]) == 0
    assert not store.exists(LOCK_NAME)


def test_local_lock_is_exclusive_and_unlock_reports(tmp_path: Path) -> None:
    with writer_lock(tmp_path / "o"):
        with pytest.raises(OutputLocked, match=f"pid {os.getpid()} "):
            with writer_lock(tmp_path / "o"):
                pass
        with pytest.raises(OutputLocked, match="cannot be stale"):
            break_lock(tmp_path / "o")
    assert "not locked" in break_lock(tmp_path / "o")


# -- disk full and stale temporaries ---------------------------------------------------------------------------
def test_disk_full_is_one_line_and_a_rerun_completes(raw: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    out = tmp_path / "full"
    real = conv.write_shard

    def full_on_second(root, name, samples, **kw):
        if name == "shard_00001":
            tmp = Path(root) / "shards" / f".tmp-{name}-0badc0de.zarr"  # what a killed writer leaves
            tmp.mkdir(parents=True)
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
        return real(root, name, samples, **kw)

    monkeypatch.setattr(conv, "write_shard", full_on_second)
    code = datakit_main(_cli(raw, out, "--shard-size", "2"))
    err = capsys.readouterr().err
    assert code == 2
    assert err.strip() == (
        f"datakit convert: error: no space left on device while writing shard shard_00001 under {out}"
    )
    assert not (out / mf.MANIFEST_FILE).exists()
    monkeypatch.setattr(conv, "write_shard", real)
    (out / "shards" / "notes.txt").write_text("not ours")  # must survive the clean-up
    assert datakit_main(_cli(raw, out, "--shard-size", "2")) == 0
    assert not list((out / "shards").glob(".tmp-*")), "stale temporary shards are removed"
    assert (out / "shards" / "notes.txt").exists()
    ref = tmp_path / "ref"
    assert datakit_main(_cli(raw, ref, "--shard-size", "2")) == 0
    assert mf.read_manifest(out).equals(mf.read_manifest(ref))


def test_stale_temps_removed_only_under_own_output(tmp_path: Path) -> None:
    out = tmp_path / "o"
    mine = [
        out / "shards" / ".tmp-shard_00002-1234abcd.zarr",  # earlier versions' names
        out / "parts" / ".tmp-99-shard_00002.json",
        out / "shards" / ".tmp-99-0badc0de-shard_00003.zarr",  # datakit.store.core's scheme
        out / "parts" / ".tmp-99-0badc0de-shard_00003.json",
    ]
    keep = [
        out / "shards" / "shard_00002.zarr",
        out / "shards" / ".tmpfile",
        out / "parts" / ".tmp-notes.json",  # not a temporary name of this engine
        tmp_path / ".tmp-shard_x.zarr",
        tmp_path / ".tmp-99-0badc0de-shard_x.zarr",
    ]
    for p in mine + keep:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.mkdir() if p.suffix == ".zarr" else p.write_text("x")
    removed = conv.remove_stale_temps(out)
    assert sorted(removed) == sorted(mine)
    assert all(p.exists() for p in keep) and not any(p.exists() for p in mine)


def _mount_tmpfs(path: Path, size: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN): {proc.stderr.decode().strip()}")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="tmpfs is Linux")
def test_real_full_tmpfs_with_ray(ray_session, raw: Path, tmp_path: Path, capsys) -> None:
    """A real ENOSPC inside a Ray worker: one line, non-zero exit, no temp shard kept; a rerun with space
    left completes to the same manifest as a conversion on ordinary disk."""
    mnt = tmp_path / "mnt"
    _mount_tmpfs(mnt, "72k")  # room for the lock, the plan and about one shard (each file takes a page)
    try:
        out = mnt / "out"
        args = ["convert", "procedural", "--src", str(raw), "--out", str(out), "--quiet", "--shard-size", "2"]
        assert datakit_main(args) == 2
        err = capsys.readouterr().err
        assert "no space left on device while writing shard shard_0000" in err and f"under {out}" in err, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        subprocess.run(["mount", "-o", "remount,size=16m", str(mnt)], check=True)
        assert datakit_main(args) == 0
        assert not list((out / "shards").glob(".tmp-*"))
        ref = tmp_path / "ref"
        assert datakit_main(_cli(raw, ref, "--shard-size", "2")) == 0
        assert mf.read_manifest(out).equals(mf.read_manifest(ref))
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


# -- bad input: refused before any work, with field, value and what is allowed ----------------------------------
@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--option", "depth_scale=-1"], "procedural: option depth_scale='-1': expected a number > 0"),
        (["--option", "depth_scale=nan"], "option depth_scale='nan': expected a number > 0"),
        (["--option", "depth_scale=inf"], "option depth_scale='inf': expected a number > 0"),
        (["--option", "depth_scale=abc"], "option depth_scale='abc': expected a number"),
        (["--option", "depth_kind=curved"], "option depth_kind='curved': expected one of 'z', 'ray'"),
        (["--option", "nope=1"], "unknown option 'nope'"),
        (["--limit", "-1"], "limit=-1: expected an integer >= 1 or null"),
        (["--limit", "0"], "limit=0: expected an integer >= 1"),
        (["--shard-size", "0"], "shard_size=0: expected an integer >= 1"),
        (["--workers", "0"], "workers=0: expected an integer >= 1"),
    ],
)
def test_bad_values_refused_before_any_work(raw: Path, tmp_path: Path, capsys, extra, message) -> None:
    out = tmp_path / "never"
    assert datakit_main(_cli(raw, out, *extra)) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists(), "nothing may be written for a refused configuration"


def test_out_naming_a_file_is_refused(raw: Path, tmp_path: Path, capsys) -> None:
    f = tmp_path / "file.txt"
    f.write_text("precious")
    assert datakit_main(_cli(raw, f)) == 2
    assert "is an existing file; --out must be a directory" in capsys.readouterr().err
    assert f.read_text() == "precious"


def test_every_sample_failed_exits_non_zero_with_counts(tmp_path: Path, capsys) -> None:
    raw = tmp_path / "raw"
    write_raw(raw, SynthConfig(n=3, size=(16, 24), seed=1), progress=False)
    for depth in raw.rglob("depth.png"):
        depth.write_bytes(b"not a png")
    assert datakit_main(_cli(raw, tmp_path / "o")) == 1
    cap = capsys.readouterr()
    assert "discovered=3 converted=0 failed=3" in cap.out
    assert "every one of the 3 samples failed" in cap.err


def test_nothing_discovered_exits_non_zero(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty" / "scenes").mkdir(parents=True)
    assert datakit_main(_cli(tmp_path / "empty", tmp_path / "o")) == 1
    assert "no samples were discovered" in capsys.readouterr().err


# -- the declarative option checks -----------------------------------------------------------------------------
def test_every_converter_declares_valid_checks_and_refuses_nonsense() -> None:
    """Defaults pass; each declared positive option refuses -1 and NaN; every float option refuses NaN."""
    import dataclasses

    tried = 0
    for name, cls in available_sources().items():
        if name.startswith("_"):
            continue
        validate_options(cls.Options(), name)  # defaults are allowed (and `checks` names real fields)
        checks = getattr(cls.Options, "checks", {})
        for f in dataclasses.fields(cls.Options):
            default = getattr(cls.Options(), f.name)
            if isinstance(default, float) or checks.get(f.name) is POSITIVE:
                with pytest.raises(ValueError, match=rf"^{name}: option {f.name}=nan: expected "):
                    cls("/nonexistent", dataclasses.replace(cls.Options(), **{f.name: math.nan}))
                tried += 1
            if checks.get(f.name) is POSITIVE:
                with pytest.raises(ValueError, match=rf"option {f.name}=-1.0: expected a number > 0"):
                    cls("/nonexistent", dataclasses.replace(cls.Options(), **{f.name: -1.0}))
    assert tried > 40


def test_check_semantics() -> None:
    from dataclasses import dataclass

    @dataclass
    class Opts:
        min_depth: float = 0.1
        max_depth: float = math.inf
        crop: tuple[int, ...] = (1, 2)
        far: float | None = None
        n: int = 3
        checks = {  # noqa: RUF012
            "min_depth": Check(ge=0, below="max_depth"),
            "max_depth": Check(gt=0, finite=False),
            "crop": Check(ge=0, lengths=(2,)),
            "far": POSITIVE,
        }

    validate_options(Opts())
    validate_options(Opts(far=3.0, max_depth=5.0))
    bad = [
        (
            Opts(min_depth=6.0, max_depth=5.0),
            "toy: option min_depth=6.0: expected a number >= 0 below max_depth (= 5.0)",
        ),
        (Opts(crop=(1, 2, 3)), "crop=(1, 2, 3): expected a list of 2 integers, each >= 0"),
        (Opts(crop=(1, -2)), "crop=(1, -2): expected a list of 2 integers, each >= 0"),
        (Opts(far=0.0), "far=0.0: expected a number > 0 or null"),
        (Opts(n="3"), "n='3': expected an integer"),
        (Opts(max_depth=math.nan), "max_depth=nan: expected a number > 0 or inf"),
    ]
    for opts, msg in bad:
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            validate_options(opts, "toy")


def test_cli_tree_is_unchanged_by_refusals(raw: Path, tmp_path: Path) -> None:
    """A refused rerun (other options) leaves a finished output byte-identical."""
    out = tmp_path / "done"
    assert datakit_main(_cli(raw, out)) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert datakit_main(_cli(raw, out, "--option", "depth_scale=0.002")) == 2
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert before == after
    assert mf.read_manifest(out).num_rows == 6
