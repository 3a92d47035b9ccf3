"""The row index: the same rows, codes and fingerprint as a plain string table gives, held without a Python
object per row, in one shared mapping that DataLoader workers map rather than copy."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from torch.utils.data import DataLoader

from datakit.format.manifest import write_table_at
from datakit.load import row_index
from datakit.load.mixture import resolve_root
from datakit.load.row_index import load_rows
from datakit.load.sequence import SEQUENCE_VERSION, Sequence
from datakit.load.stream import PointMapStream
from pipelines.bench_index import build_index_mixture, manifest_table

pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create:UserWarning")


def reference(path: Path) -> dict[str, Any]:
    """What the index must hold, the plain way: every column as strings, codes by ``dictionary_encode``
    (first appearance), each component's weight at its first row, rows grouped by a stable sort."""
    table = pq.read_table(path)
    mixture = "weight" in table.column_names

    def enc(col: str) -> tuple[np.ndarray, list[str]]:
        strings = table.column(col).cast(pa.string())  # as strings, however the file stores them
        e = pc.dictionary_encode(strings).combine_chunks()
        return e.indices.to_numpy(zero_copy_only=False), e.dictionary.to_pylist()

    comp_code, comps = enc("component" if mixture else "dataset")
    first = np.unique(comp_code, return_index=True)[1]
    if mixture:
        root_code, roots = enc("root")
        roots = [resolve_root(r, path) for r in roots]
        weights = np.zeros(len(comps))
        weights[comp_code[first]] = table.column("weight").to_numpy()[first]
    else:
        root_code, roots = np.zeros(table.num_rows, int), [str(Path(path).resolve().parent)]
        weights = np.bincount(comp_code) / table.num_rows
    shard_code, shards = enc("shard")
    group_code, groups = enc("group")
    ids = table.column("id").to_pylist()
    order = np.argsort(comp_code, kind="stable")
    counts = np.bincount(comp_code, minlength=len(comps))
    key = {
        "v": SEQUENCE_VERSION,
        "rows": len(ids),
        "comps": comps,
        "counts": counts.tolist(),
        "weights": [round(float(w), 12) for w in weights],
        "ends": [ids[0], ids[-1]],
    }
    return {
        "ids": ids,
        "roots": roots,
        "root_code": root_code,
        "shards": shards,
        "shard_code": shard_code,
        "groups": groups,
        "group_code": group_code,
        "comps": comps,
        "comp_code": comp_code,
        "weights": weights,
        "order": order,
        "comp_rows": np.split(order, np.cumsum(counts)[:-1]),
        "index": table.column("index").to_numpy(),
        "height": table.column("height").to_numpy(),
        "width": table.column("width").to_numpy(),
        "fingerprint": hashlib.sha1(json.dumps(key).encode()).hexdigest()[:16],
    }


def assert_same_rows(rows: row_index.RowIndex, ref: dict[str, Any]) -> None:
    assert rows.roots == ref["roots"] and rows.comps == ref["comps"] and rows.groups == ref["groups"]
    assert list(rows.shards) == ref["shards"] and list(rows.ids) == ref["ids"]
    for name in ("root_code", "shard_code", "group_code", "comp_code", "order", "index", "height", "width"):
        np.testing.assert_array_equal(getattr(rows, name), ref[name], err_msg=name)
    assert rows.weights.dtype == np.float64 and rows.weights.tolist() == ref["weights"].tolist()
    assert len(rows.comp_rows) == len(ref["comp_rows"])
    for got, want in zip(rows.comp_rows, ref["comp_rows"]):
        np.testing.assert_array_equal(got, want)
    assert rows.fingerprint == ref["fingerprint"]
    for i in range(0, len(rows), max(1, len(rows) // 97)):  # the loader's lookups, row by row
        want = (
            ref["roots"][ref["root_code"][i]],
            ref["shards"][ref["shard_code"][i]],
            ref["groups"][ref["group_code"][i]],
            int(ref["index"][i]),
        )
        assert rows.location(i) == want and rows.sample_id(i) == ref["ids"][i]
    # the stream's sequence over both: the same row at every position
    for mode in ("draws", "epochs"):
        ours = Sequence(rows, 5, mode).rows_at(3000, 5000)
        theirs = Sequence(_Ref(ref), 5, mode).rows_at(3000, 5000)
        np.testing.assert_array_equal(ours, theirs)


class _Ref:
    """The reference as the sequence reads it."""

    def __init__(self, ref: dict[str, Any]) -> None:
        self.comp_code, self.comp_rows = ref["comp_code"], ref["comp_rows"]
        self.order, self.weights = ref["order"], ref["weights"]

    def __len__(self) -> int:
        return len(self.order)


@pytest.fixture(scope="module")
def stage2(tmp_path_factory) -> Path:
    """The stage-2 mixture's shape at 3,000 rows: 11 datasets, 11 s3:// roots, shards of 32."""
    return build_index_mixture(tmp_path_factory.mktemp("index"), 3000)


def test_mixture_with_several_roots_gives_the_rows_a_string_table_gives(stage2: Path) -> None:
    rows = load_rows(stage2)
    assert len(rows.roots) == 11 and all(r.startswith("s3://") for r in rows.roots)
    assert_same_rows(rows, reference(stage2))


def test_any_writer_any_batching_gives_the_same_rows(stage2: Path, tmp_path: Path, monkeypatch) -> None:
    """Dictionaries stored out of order of first appearance (with a value no row uses), small row groups,
    record batches smaller than a component, multi-byte ids in 64-bit offsets: still the same rows."""
    table = pq.read_table(stage2)
    cols = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if name in ("root", "shard", "group", "component"):
            values = sorted(set(col.to_pylist()), reverse=True) + ["never-used"]
            col = pa.DictionaryArray.from_arrays(
                pa.array([values.index(v) for v in col.to_pylist()], pa.int32()), pa.array(values)
            )
        elif name == "id":
            col = pa.array([f"{v}/é✓" for v in col.to_pylist()], pa.large_string())
        cols[name] = col
    out = tmp_path / "rewritten.parquet"
    meta = {b"mixture": table.schema.metadata[b"mixture"]}  # the report only: these are other bytes
    pq.write_table(pa.table(cols).replace_schema_metadata(meta), out, row_group_size=250)
    monkeypatch.setattr(row_index, "_BATCH_ROWS", 97)
    rows = load_rows(out)
    assert_same_rows(rows, reference(out))
    assert rows.sample_id(0).endswith("/é✓")


def test_codes_follow_first_appearance_whatever_the_dictionaries() -> None:
    """Chunks whose dictionaries list values out of order, and values no row uses: the codes are still
    numbered by first appearance, as ``dictionary_encode`` numbers the strings."""
    chunks = [
        pa.DictionaryArray.from_arrays(pa.array([1, 1, 0], pa.int32()), pa.array(["b", "a", "never"])),
        pa.DictionaryArray.from_arrays(pa.array([0, 1, 0], pa.int32()), pa.array(["c", "a"])),
    ]
    codes, values = row_index._first_appearance_codes("group", chunks)
    want = pc.dictionary_encode(pa.chunked_array([c.cast(pa.string()) for c in chunks])).combine_chunks()
    assert values.to_pylist() == want.dictionary.to_pylist() == ["a", "b", "c"]
    assert codes.tolist() == want.indices.to_pylist() == [0, 0, 1, 2, 0, 2] and codes.dtype == np.int8


def test_a_manifest_is_one_root_and_uniform(tmp_path: Path) -> None:
    path = tmp_path / "ds" / "manifest.parquet"
    path.parent.mkdir()
    write_table_at(path, pa.concat_tables([manifest_table("eden", 300), manifest_table("irs", 40)]))
    rows = load_rows(path.parent)
    assert not rows.is_mixture and rows.epoch_size == 340
    assert_same_rows(rows, reference(path))


def test_no_python_object_per_row(tmp_path: Path) -> None:
    """Ids and shard paths are bytes + offsets and repeated strings are narrow codes, all in the shared
    block: what the index keeps on the Python heap does not grow with its rows."""
    path = build_index_mixture(tmp_path, 20_000)
    load_rows(path)  # imports and one-time set-up out of the measurement
    tracemalloc.start()
    try:
        rows = load_rows(path)
        kept, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert kept < 64_000, f"{kept} bytes kept on the Python heap for {len(rows)} rows"
    assert isinstance(rows.ids, row_index.StringColumn) and isinstance(rows.shards, row_index.StringColumn)
    assert (rows.root_code.dtype, rows.comp_code.dtype, rows.group_code.dtype) == (np.int8,) * 3
    assert rows.order.dtype == np.int32
    block = rows._block.arrays
    for name in ("root_code", "shard_code", "group_code", "comp_code", "index", "order"):
        assert getattr(rows, name) is block[name]
        assert not getattr(rows, name).flags.writeable  # a forked worker never copies a page on write
    assert rows.ids.data is block["id_data"] and rows.shards.data is block["shard_data"]


def test_plain_pickle_carries_the_index_by_value(stage2: Path) -> None:
    rows = load_rows(stage2)
    back = pickle.loads(pickle.dumps(rows))
    assert _file(back) != _file(rows)  # a copy of its own (a checkpoint, another machine)
    assert back.fingerprint == rows.fingerprint and list(back.ids) == list(rows.ids)
    assert [back.location(i) for i in range(0, len(rows), 7)] == [
        rows.location(i) for i in range(0, len(rows), 7)
    ]


def _file(rows: row_index.RowIndex) -> tuple[int, int]:
    st = os.fstat(rows._block._fd)
    return st.st_dev, st.st_ino


class _IndexProbe(PointMapStream):
    """Batches that say which file the worker's index lives in, and what it looks up (no shard reads)."""

    def make_batch(self, step: int, worker: int = 0) -> dict[str, Any]:
        start, n = self.batch_positions(step)
        looked = [
            (self.rows.sample_id(r), self.rows.location(r))
            for r in self.sequence().rows_at(start, n).tolist()
        ]
        return {"step": step, "file": _file(self.rows), "looked": repr(looked), "pid": os.getpid()}


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_a_worker_maps_the_ranks_index(stage2: Path, context: str) -> None:
    """A DataLoader worker, forked or spawned, reads the rank's own shared file: nothing is copied."""
    stream = _IndexProbe(stage2, resolution=64, batch_size=16, steps=3)
    here = [stream.make_batch(s) for s in range(3)]
    got = list(DataLoader(stream, batch_size=None, num_workers=1, multiprocessing_context=context))
    assert [b["pid"] for b in got] != [os.getpid()] * 3
    assert [tuple(b["file"]) for b in got] == [_file(stream.rows)] * 3
    assert [b["looked"] for b in got] == [b["looked"] for b in here]
