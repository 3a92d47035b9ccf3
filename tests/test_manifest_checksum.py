"""A damaged manifest or mixture is refused in one line naming the file, never read as different values.

Issue 20, 3.4: one flipped byte in ``manifest.parquet`` silently changed ids, intrinsics or depth statistics
in 8 of 30 trials while ``datakit verify`` said OK. Here bytes are flipped at >= 40 positions spread over a
manifest written by a real conversion and a mixture written by ``datakit mix`` (the footer, which Parquet's
page checksums do not cover, gets its own share), and each damaged file is read by the three readers that
must check it: the table reader (``read_manifest``, what ``datakit verify`` / ``inspect`` / ``mix`` use), the
loader's row index (``load_rows``) and ``datakit verify`` itself. Every read either fails with one line naming
the file or decodes to exactly what was written (a flip in column statistics or padding changes nothing).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datakit.cli import main as datakit_main
from datakit.format import manifest as mf
from datakit.load.row_index import load_rows
from tests.fixtures.shards import procedural_dataset

SPEC = """name: one
weighting: explicit
datasets:
  - name: procedural
    dir: out
    weight: 1.0
"""


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> dict[str, Path]:
    """A real conversion (9 procedural samples, 3 shards) and a mixture of it built by `datakit mix`."""
    root = tmp_path_factory.mktemp("checksum")
    out = procedural_dataset(root, 9, size=24, shard_size=3)
    spec = root / "one.yaml"
    spec.write_text(SPEC)
    assert datakit_main(["mix", str(spec), "--root", str(root), "--out", str(root / "mixture.parquet")]) == 0
    return {"manifest": out / mf.MANIFEST_FILE, "mixture": root / "mixture.parquet", "root": root}


def _canonical(table: pa.Table) -> tuple:
    """A table as plain Python values (NaN as a marker, so two NaNs compare equal), with its schema and
    metadata: computed without the code under test."""

    def value(v):
        return "NaN" if isinstance(v, float) and math.isnan(v) else v

    columns = tuple((n, tuple(value(v) for v in table.column(n).to_pylist())) for n in table.column_names)
    return str(table.schema), tuple(sorted((table.schema.metadata or {}).items())), columns


def _without_record(table: pa.Table) -> pa.Table:
    """What a reader hands out: the metadata without the checksum record's own keys."""
    meta = {k: v for k, v in table.schema.metadata.items() if not k.startswith(b"datakit.checksum")}
    return table.replace_schema_metadata(meta)


def _index_view(idx) -> tuple:
    n = len(idx)
    return (
        [idx.sample_id(r) for r in range(n)],
        [idx.location(r)[1:] for r in range(n)],  # shard, group, index (the root is where the file is)
        idx.comps,
        idx.weights.tolist(),
        idx.epoch_size,
        idx.height.tolist(),
        idx.width.tolist(),
    )


def _positions(size: int, footer: int) -> list[int]:
    """24 positions spread over the whole file and 16 over its footer (the last ``footer`` bytes)."""
    spread = np.linspace(4, size - 9, 24).round().astype(int).tolist()
    tail = np.linspace(size - footer, size - 9, 16).round().astype(int).tolist()
    return sorted(set(spread + tail))


def _flip(data: bytes, pos: int, k: int) -> bytes:
    out = bytearray(data)
    out[pos] ^= 0xFF if k % 2 == 0 else 1 << (k % 8)  # alternately a whole byte and one bit
    return bytes(out)


def _refused_in_one_line(exc: BaseException, path: Path) -> bool:
    text = str(exc)
    return str(path) in text and "\n" not in text


@pytest.mark.parametrize("which", ["manifest", "mixture"])
def test_every_flip_is_refused_in_one_line_or_changes_nothing(converted, tmp_path: Path, which: str) -> None:
    src = converted[which]
    data = src.read_bytes()
    original = _canonical(_without_record(pq.read_table(src)))
    original_index = _index_view(load_rows(src))
    footer = int.from_bytes(data[-8:-4], "little") + 8
    damaged = tmp_path / src.name
    positions = _positions(len(data), footer)
    assert len(positions) >= 30
    outcomes = {"refused": 0, "identical": 0}
    for k, pos in enumerate(positions):
        damaged.write_bytes(_flip(data, pos, k))
        for reader in ("table", "rows"):
            try:
                got = _canonical(mf.read_manifest(damaged)) if reader == "table" else load_rows(damaged)
            except (ValueError, OSError) as exc:
                assert _refused_in_one_line(exc, damaged), f"byte {pos} ({reader}): {exc!r}"
                outcomes["refused"] += 1
                continue
            if reader == "table":
                assert got == original, f"byte {pos}: read back different values, no error"
            else:
                assert _index_view(got) == original_index, f"byte {pos}: rows differ, no error"
            outcomes["identical"] += 1
    # not vacuous: a good part of the reads hit bytes that matter (data pages, schema, metadata) and are refused
    # (about half; which flips land on padding or unused bits moves with the file's exact layout)
    assert outcomes["refused"] >= 0.4 * 2 * len(positions), outcomes


def _damaged_copy(converted, tmp_path: Path) -> Path:
    """The conversion copied, its manifest with one flipped byte in the first data page (a CRC mismatch)."""
    out = tmp_path / "ds"
    shutil.copytree(converted["manifest"].parent, out)
    path = out / mf.MANIFEST_FILE
    data = path.read_bytes()
    path.write_bytes(_flip(data, 40, 0))
    return out


def test_verify_refuses_a_damaged_manifest_in_one_line(converted, tmp_path: Path, capsys) -> None:
    out = tmp_path / "ok"
    shutil.copytree(converted["manifest"].parent, out)
    assert datakit_main(["verify", str(out), "--quiet"]) == 0
    assert "NOTE" not in capsys.readouterr().out  # a checksummed manifest: nothing unverified

    damaged = _damaged_copy(converted, tmp_path)
    capsys.readouterr()
    code = datakit_main(["verify", str(damaged), "--quiet"])
    captured = capsys.readouterr()
    assert code != 0
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert str(damaged / mf.MANIFEST_FILE) in lines[0] and "checksum mismatch" in lines[0]
    assert "OK" not in captured.out


def test_mix_and_the_loader_refuse_a_damaged_manifest(converted, tmp_path: Path, capsys) -> None:
    damaged = _damaged_copy(converted, tmp_path)
    spec = tmp_path / "one.yaml"
    spec.write_text(SPEC.replace("dir: out", "dir: ds"))
    capsys.readouterr()
    code = datakit_main(["mix", str(spec), "--root", str(tmp_path), "--out", str(tmp_path / "m.parquet")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "checksum mismatch" in err[0], err
    assert not (tmp_path / "m.parquet").exists()
    with pytest.raises(ValueError, match="checksum mismatch"):
        load_rows(damaged)


def test_a_flip_that_drops_the_footer_metadata_is_refused(converted, tmp_path: Path) -> None:
    """Parquet's reader skips a key-value list whose Thrift header is damaged: the file then looks like one
    written before checksums, and only the CRC in its first page header tells it was not."""
    src = converted["manifest"]
    data = src.read_bytes()
    entries = len(pq.read_metadata(src).metadata)
    # FileMetaData field 5 (key_value_metadata) follows field 4: header 0x19, then the list's size and type
    start = data.rindex(b"\x19" + bytes([entries << 4 | 0x0C]))
    damaged = tmp_path / "m.parquet"
    for bit in range(8):  # the flips of that header byte that pyarrow reads as "no key-value metadata"
        damaged.write_bytes(data[:start] + bytes([data[start] ^ (1 << bit)]) + data[start + 1 :])
        try:
            meta = pq.read_metadata(damaged).metadata
        except OSError:
            continue
        if not meta:
            break
    else:
        pytest.fail("no flip of the key-value list's header dropped the metadata")
    assert pq.read_table(damaged).num_rows == 9  # pyarrow alone reads it, as a file without metadata
    with pytest.raises(ValueError, match="checksum record is missing"):
        mf.read_manifest(damaged)
    with pytest.raises(ValueError, match="checksum record is missing"):
        load_rows(damaged)


def test_a_manifest_written_before_checksums_reads_and_verify_says_unverified(
    converted, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "old"
    shutil.copytree(converted["manifest"].parent, out)
    table = mf.read_manifest(out)
    pq.write_table(table, out / mf.MANIFEST_FILE, compression="zstd")  # how every manifest was written before
    assert mf.checksum_state(out / mf.MANIFEST_FILE) == "unverified"
    assert _canonical(mf.read_manifest(out)) == _canonical(table)
    assert len(load_rows(out)) == table.num_rows
    capsys.readouterr()
    assert datakit_main(["verify", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "NOTE" in printed and "unverified" in printed and "OK" in printed


def test_a_damaged_mixture_on_s3_is_refused_by_the_loader(converted, s3_env) -> None:
    import uuid

    from datakit.store.core import open_store

    url = f"s3://{s3_env.bucket}/checksum-{uuid.uuid4().hex[:8]}"
    store = open_store(url)
    data = converted["mixture"].read_bytes()
    store.write_bytes("good.parquet", data)
    store.write_bytes("bad.parquet", _flip(data, 40, 0))
    assert len(load_rows(f"{url}/good.parquet")) == 9
    with pytest.raises(ValueError, match=r"bad\.parquet: checksum mismatch"):
        load_rows(f"{url}/bad.parquet")
    with pytest.raises(ValueError, match=r"bad\.parquet: checksum mismatch"):
        mf.read_manifest(f"{url}/bad.parquet")


def test_the_evaluator_reads_a_benchmarks_columns_checked(converted, tmp_path: Path) -> None:
    """``pointdit eval`` decides BF1 and the components from manifest columns: a manifest whose ``meta_json``
    was rewritten under the old checksum record is refused, not scored differently."""
    from pointdit.evaluate.setup import data_bf1

    out = tmp_path / "ds"
    shutil.copytree(converted["manifest"].parent, out)
    path = out / mf.MANIFEST_FILE
    assert data_bf1(path) is False
    table = pq.read_table(path)  # unchecked, as a tamperer would
    metas = ['{"bf1": true}'] * table.num_rows
    forged = table.set_column(table.schema.get_field_index("meta_json"), "meta_json", pa.array(metas))
    pq.write_table(forged.replace_schema_metadata(table.schema.metadata), path)
    with pytest.raises(ValueError, match="checksum"):
        data_bf1(path)
