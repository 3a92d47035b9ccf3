"""`datakit` run as a user runs it (a subprocess): a bad input, an unreachable cluster or a closed pipe is one line
on stderr (or nothing, for the pipe) and a non-zero exit, never a traceback, and a failed conversion leaves no
folder behind."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

DATAKIT = str(Path(sys.executable).with_name("datakit"))


def _run(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([DATAKIT, *args], capture_output=True, text=True, timeout=timeout, **kw)


def _one_line(proc: subprocess.CompletedProcess, *expected: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for text in expected:
        assert text in err, err
    return err


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    base = tmp_path_factory.mktemp("oneline")
    write_raw(base / "raw", SynthConfig(n=3, size=24, seed=0), progress=False)
    convert(ConvertConfig("procedural", base / "raw", base / "ds", use_ray=False, progress=False))
    return {"base": base, "raw": base / "raw", "ds": base / "ds"}


# ------------------------------------------------------------------------------------------------ bad values


def test_sources_of_an_unknown_dataset(world) -> None:
    _one_line(_run("sources", "nosuch"), "datakit sources: error:", "name='nosuch'", "procedural", "nyuv2")


def test_synth_of_zero_scenes(tmp_path) -> None:
    _one_line(_run("synth", "--n", "0", "--out", str(tmp_path / "raw")), "--n=0", "an integer >= 1")
    assert not (tmp_path / "raw").exists()


def test_synth_into_an_existing_file(tmp_path) -> None:
    target = tmp_path / "afile"
    target.write_text("keep me")
    _one_line(
        _run("synth", "--n", "1", "--size", "16", "--out", str(target)), str(target), "an existing file"
    )
    assert target.read_text() == "keep me"


def test_preview_with_a_zero_tile_height(world, tmp_path) -> None:
    png = tmp_path / "p.png"
    proc = _run("preview", str(world["ds"]), "--tile-height", "0", "--out", str(png))
    _one_line(proc, "--tile-height=0", "an integer >= 1")
    assert not png.exists()


def test_mix_of_a_bad_yaml(world, tmp_path) -> None:
    spec = tmp_path / "bad.yaml"
    spec.write_text("datasets: [1\n")
    out = tmp_path / "m.parquet"
    proc = _run("mix", str(spec), "--root", str(world["base"]), "--out", str(out))
    err = _one_line(proc, str(spec), "not valid YAML", "at line 2, column 1")
    assert "<unicode string>" not in err and "^" not in err, err  # PyYAML's multi-line text, folded
    assert not out.exists()


def test_inspect_into_a_closed_pipe_exits_quietly(world) -> None:
    """`datakit inspect DS | head` once head has gone: no BrokenPipeError traceback, the exit a shell reports
    for a coreutils program killed by SIGPIPE."""
    r, w = os.pipe()
    os.close(r)
    try:
        proc = subprocess.run(
            [DATAKIT, "inspect", str(world["ds"])], stdout=w, stderr=subprocess.PIPE, text=True, timeout=60
        )
    finally:
        os.close(w)
    assert proc.stderr == ""
    assert proc.returncode == 141


def test_inspect_through_a_real_pipe_still_prints_everything(world) -> None:
    proc = subprocess.run(
        f"{DATAKIT} inspect {world['ds']} | head -n 1", shell=True, capture_output=True, text=True, timeout=60
    )
    assert proc.stdout.startswith(f"{world['ds']}: 3 samples"), proc.stdout
    assert proc.stderr == ""


# ------------------------------------------------------------------------------------------------ clusters


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_convert_to_a_cluster_with_nothing_listening(world, tmp_path) -> None:
    out = tmp_path / "new"
    address = f"127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    argv = [
        "convert",
        "procedural",
        "--src",
        str(world["raw"]),
        "--out",
        str(out),
    ]  # with the progress bar on: it opens only once Ray is up, so the refusal stays one line
    proc = _run(*argv, "--address", address)
    _one_line(proc, f"--address {address}", "cannot connect", "--connect-timeout")
    assert time.monotonic() - t0 < 30
    assert not out.exists()  # the folder this run created is gone, its writer lock with it


def test_convert_to_a_silent_address_gives_up_after_the_connect_timeout(world, tmp_path) -> None:
    out = tmp_path / "new"
    with socket.socket() as silent:  # accepts connections (the kernel's backlog), never answers
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        address = f"127.0.0.1:{silent.getsockname()[1]}"
        t0 = time.monotonic()
        argv = ["convert", "procedural", "--src", str(world["raw"]), "--out", str(out), "--quiet"]
        proc = _run(*argv, "--address", address, "--connect-timeout", "2")
        seconds = time.monotonic() - t0
    _one_line(proc, f"--address {address}", "no Ray cluster answered within 2 s")
    assert 2.0 <= seconds < 20, seconds
    assert not out.exists()


def test_a_failed_conversion_keeps_a_folder_it_did_not_create(world, tmp_path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    argv = ["convert", "procedural", "--src", str(world["raw"]), "--out", str(out), "--quiet"]
    _one_line(_run(*argv, "--address", f"127.0.0.1:{_free_port()}"), "cannot connect")
    assert (out / "notes.txt").read_text() == "mine"


def test_a_conversion_that_fails_on_an_earlier_one_removes_nothing(world, tmp_path) -> None:
    argv = ["convert", "procedural", "--src", str(world["raw"]), "--out", str(world["ds"]), "--no-ray"]
    _one_line(_run(*argv, "--shard-size", "2", "--quiet"), "holds a different conversion")
    assert (world["ds"] / "manifest.parquet").is_file() and (world["ds"] / "plan.json").is_file()


def test_remove_unpublished_leaves_anything_published(tmp_path) -> None:
    from datakit.convert.engine import remove_unpublished

    out = tmp_path / "o"
    (out / "parts").mkdir(parents=True)
    (out / "shards" / ".tmp-1-abcdef01-shard_00000").mkdir(parents=True)
    (out / "shards" / ".tmp-1-abcdef01-shard_00000" / "zarr.json").write_text("{}")
    (out / "plan.json").write_text("{}")
    assert remove_unpublished(out) is True
    assert sorted(p.name for p in out.iterdir()) == []
    (out / "parts").mkdir()
    (out / "parts" / "shard_00000.json").write_text("{}")
    (out / "plan.json").write_text("{}")
    assert remove_unpublished(out) is False
    assert (out / "plan.json").exists() and (out / "parts" / "shard_00000.json").exists()
