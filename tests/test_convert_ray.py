"""The conversion engine on Ray: output identical for 1 and 2 workers, resume after a killed driver, CLI counts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import datakit
from datakit.cli import main as datakit_main
from datakit.convert.engine import ConvertConfig, convert
from datakit.format import manifest as mf
from datakit.synth import SynthConfig, write_raw


@pytest.fixture(scope="module")
def raw_tree(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("raw")
    write_raw(raw, SynthConfig(n=10, size=(24, 32), seed=3), progress=False)
    # one corrupt sample: a truncated depth PNG
    victim = sorted((raw / "scenes").iterdir())[4] / "depth.png"
    victim.write_bytes(victim.read_bytes()[:40])
    return raw


def _convert(raw: Path, out: Path, workers: int, **kw):
    cfg = ConvertConfig("procedural", raw, out, shard_size=3, workers=workers, progress=False, **kw)
    return convert(cfg)


def test_one_and_two_workers_identical(ray_session, raw_tree: Path, tmp_path: Path) -> None:
    r1 = _convert(raw_tree, tmp_path / "w1", 1)
    r2 = _convert(raw_tree, tmp_path / "w2", 2)
    assert (r1.discovered, r1.converted, r1.failed) == (10, 9, 1) == (r2.discovered, r2.converted, r2.failed)
    t1, t2 = mf.read_manifest(tmp_path / "w1"), mf.read_manifest(tmp_path / "w2")
    assert t1.equals(t2)
    assert mf.read_failures(tmp_path / "w1") == mf.read_failures(tmp_path / "w2")
    assert "depth.png" in mf.read_failures(tmp_path / "w1")[0]["reason"]
    for a, b in zip(
        datakit.iter_samples(tmp_path / "w1" / "manifest.parquet"),
        datakit.iter_samples(tmp_path / "w2" / "manifest.parquet"),
    ):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.valid, b.valid)


def test_killed_driver_resumes_to_the_same_result(ray_session, raw_tree: Path, tmp_path: Path) -> None:
    """Kill a driver process mid-conversion (SIGKILL), rerun, compare with an uninterrupted run."""
    reference = _convert(raw_tree, tmp_path / "ref", 2, use_ray=False)
    out = tmp_path / "killed"
    script = (
        "import sys, os, signal\n"
        "import datakit.convert.engine as c\n"
        "real = c.convert_shard\n"
        "count = {'n': 0}\n"
        "def once(*a, **k):\n"
        "    r = real(*a, **k)\n"
        "    count['n'] += 1\n"
        "    if count['n'] == 2: os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return r\n"
        "c.convert_shard = once\n"
        f"c.convert(c.ConvertConfig('procedural', {str(raw_tree)!r}, {str(out)!r}, shard_size=3,"
        " use_ray=False, progress=False))\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    assert not (out / "manifest.parquet").exists()
    assert not list((out / "shards").glob(".tmp-*")), "no half-written shard may be visible"
    resumed = _convert(raw_tree, out, 2)
    assert resumed.shards_reused == 2
    assert mf.read_manifest(out).equals(mf.read_manifest(tmp_path / "ref"))
    assert (resumed.converted, resumed.failed) == (reference.converted, reference.failed)


def test_cli_prints_the_three_counts(ray_session, raw_tree: Path, tmp_path: Path, capsys) -> None:
    code = datakit_main(
        [
            "convert",
            "procedural",
            "--src",
            str(raw_tree),
            "--out",
            str(tmp_path / "cli"),
            "--workers",
            "2",
            "--shard-size",
            "4",
            "--quiet",
        ]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "discovered=10 converted=9 failed=1" in out
    assert datakit_main(["verify", str(tmp_path / "cli"), "--quiet"]) == 0
    assert datakit_main(["inspect", str(tmp_path / "cli")]) == 0
    assert datakit_main(["preview", str(tmp_path / "cli"), "--n", "3", "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").stat().st_size > 0
    assert datakit_main(["sources"]) == 0
    assert "procedural" in capsys.readouterr().out


@pytest.mark.slow  # a Ray start of its own: ~18 s on the shared 2-core box
def test_cli_started_session_leaves_no_ray_process(raw_tree: Path, tmp_path: Path) -> None:
    """`datakit convert --workers 2` starts its own (loopback) Ray session; once the command has returned,
    no process of that session is left (found by a marker in their inherited environment)."""
    import os
    import shutil
    import tempfile
    import time
    import uuid

    mark = uuid.uuid4().hex
    ray_tmp = tempfile.mkdtemp(prefix="dkcli-", dir="/tmp")  # short: Ray's socket paths are limited
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "RAY_TMPDIR": ray_tmp}
    env["DATAKIT_TEST_MARK"] = mark
    args = ["convert", "procedural", "--src", str(raw_tree), "--out", str(tmp_path / "o"), "--workers", "2"]
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "datakit.cli", *args, "--shard-size", "3", "--quiet"],
            capture_output=True,
            env=env,
            timeout=240,
        )
        assert proc.returncode == 0, proc.stderr.decode()[-3000:]
        assert b"discovered=10 converted=9 failed=1" in proc.stdout
        deadline = time.time() + 10
        while (left := _marked(mark)) and time.time() < deadline:
            time.sleep(0.2)
        assert not left, f"processes of the conversion's Ray session outlived it: {left}"
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)


def _marked(mark: str) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if f"DATAKIT_TEST_MARK={mark}".encode() in (entry / "environ").read_bytes():
                    out.append(int(entry.name))
            except OSError:
                continue
    return out
