"""`datakit query "SQL" [ROOT]`: DuckDB over the manifests under a root, local and on s3://, run as a user runs it."""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from datakit.format import manifest as mf

DATAKIT = str(Path(sys.executable).with_name("datakit"))


def _query(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [DATAKIT, "query", *args], capture_output=True, text=True, timeout=120, env=env or dict(os.environ)
    )


def _ok(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stderr == ""
    return proc.stdout


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """Two converted procedural datasets under one root (3 and 2 samples), one with a recorded failure."""
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    base = tmp_path_factory.mktemp("query")
    for name, n, split in (("first", 3, "train"), ("second", 2, "eval")):  # disjoint scenes, disjoint ids
        write_raw(base / f"raw_{name}", SynthConfig(n=n, size=24, seed=0, split=split), progress=False)
        convert(
            ConvertConfig(
                "procedural", base / f"raw_{name}", base / "root" / name, use_ray=False, progress=False
            )
        )
    mf.write_failures(base / "root" / "second", [{"id": "procedural/x", "source": "x.png", "reason": "bad"}])
    return base / "root"


def _manifest_rows(*folders: Path) -> list[dict]:
    return [r for f in folders for r in pq.read_table(f / "manifest.parquet").to_pylist()]


def test_query_over_a_root_of_datasets_is_their_union(root: Path) -> None:
    out = _ok(
        _query("select id, depth_p50, valid_frac from manifest order by id", str(root), "--format", "json")
    )
    got = json.loads(out)
    want = sorted(_manifest_rows(root / "first", root / "second"), key=lambda r: r["id"])
    assert len({r["id"] for r in want}) == 5  # ids unique over the root: the order is the query's own
    assert [r["id"] for r in got] == [r["id"] for r in want]
    assert len(got) == 5
    assert [r["depth_p50"] for r in got] == [r["depth_p50"] for r in want]  # exact: json round-trips floats
    assert [r["valid_frac"] for r in got] == [r["valid_frac"] for r in want]


def test_failures_carry_the_dataset_they_belong_to(root: Path) -> None:
    out = _ok(_query("select dataset, id, reason from failures", str(root), "--format", "csv"))
    assert list(csv.reader(io.StringIO(out))) == [
        ["dataset", "id", "reason"],
        ["procedural", "procedural/x", "bad"],
    ]
    out = _ok(_query("select count(*) as n from excluded", str(root), "--format", "csv"))
    assert out.splitlines() == ["n", "0"]


def test_query_over_one_dataset_and_one_parquet_file(root: Path) -> None:
    want = sorted(r["id"] for r in _manifest_rows(root / "second"))
    for target in (root / "second", root / "second" / "manifest.parquet"):
        out = _ok(_query("select id from manifest order by id", str(target), "--format", "csv"))
        assert out.splitlines() == ["id", *want]


def test_the_table_format_aligns_columns_and_counts_rows(root: Path) -> None:
    out = _ok(_query("select height, count(*) as n from manifest group by height", str(root)))
    lines = out.splitlines()
    assert lines[0].split() == ["height", "n"]
    assert set(lines[1]) <= {"-", " "}
    assert lines[2].split() == ["24", "5"]
    assert lines[-1] == "(1 row)"


@pytest.mark.parametrize(
    "sql, expected",
    [
        ("select nope from manifest", "Binder Error"),
        ("select * from read_csv('/etc/passwd')", "disabled by configuration"),
        ("SET enable_external_access = true", "locked"),
    ],
)
def test_a_bad_or_outside_query_is_one_line(root: Path, sql: str, expected: str) -> None:
    proc = _query(sql, str(root))
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("datakit query: error: query ") and expected in err, err


def test_a_root_without_manifests_is_one_line(tmp_path: Path) -> None:
    proc = _query("select 1", str(tmp_path))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"datakit query: error: {tmp_path}: no manifest.parquet in it or in its sub-folders; expected a converted "
        "dataset (`datakit convert --out`) or a folder holding one converted dataset per sub-folder"
    ]


def test_query_on_s3_reads_through_the_store(root: Path, s3_env) -> None:
    """The same datasets uploaded to the S3 server: the same answer, read with the project's credentials."""
    from datakit.store.core import open_store

    store = open_store(f"s3://{s3_env.bucket}/query")
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix == ".parquet":
            store.write_bytes(p.relative_to(root).as_posix(), p.read_bytes())
    env = {**os.environ, **s3_env.env()}
    sql = "select dataset, id, depth_p99 from manifest order by id"
    remote = _ok(_query(sql, f"s3://{s3_env.bucket}/query", "--format", "json", env=env))
    local = _ok(_query(sql, str(root), "--format", "json"))
    assert remote == local and len(json.loads(remote)) == 5
    failures = _ok(_query("select dataset, id from failures", f"s3://{s3_env.bucket}/query", env=env))
    assert "procedural  procedural/x" in failures
