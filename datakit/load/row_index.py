"""The row index: the columns of a manifest or mixture a loader needs, as compact arrays in shared memory.

Why compact arrays and not a table of Python rows: the index lives in the stream object, which every rank
holds and every DataLoader worker inherits (forked) or receives pickled (spawned). At the paper's stage-2
size (6.2 M rows) a table of strings costs a rank about 2 GB; here it costs about 0.4 GB, once per rank:

* strings that repeat (roots, shards, groups, components) are read from the parquet as the dictionary
  codes it already stores (``read_dictionary``), never as one string per row, and kept as narrow integer
  codes plus the distinct values; codes are numbered in order of first appearance, exactly as
  ``pyarrow.compute.dictionary_encode`` numbers them, so every code, ``comps`` order and weight is what it
  always was (the sequence reads them: ``datakit.load.sequence``);
* ids and shard paths are offsets + UTF-8 bytes (``datakit.load.shared_arrays.StringColumn``): one ``str`` is
  made per lookup, none is held per row;
* the columns are read in record batches, each appended to its array at once, so no column is ever held
  twice, and Arrow's allocator is told to hand back what the read freed (``release_unused``);
* every array lives in one read-only shared mapping (``datakit.load.shared_arrays``): a forked worker shares
  it page for page, a spawned one maps the same pages, so a worker adds next to nothing.

Reading a mixture resolves its relative roots against the mixture file's location and reads its
``epoch_size``; a plain manifest is one root (its directory) and is uniform over its rows.
``RowIndex.fingerprint`` identifies the source (sizes, components, weights, end ids) and the sequence version
(``datakit.load.sequence.SEQUENCE_VERSION``) for the stream's resume check.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from datakit.load.sequence import SEQUENCE_VERSION
from datakit.load.shared_arrays import SharedArrays, SharedArraysWriter, StringColumn

_BATCH_ROWS = 1 << 18  # rows per record batch read: a few MB of temporaries whatever the mixture's size
_STATE = ("path", "roots", "groups", "comps", "weights", "is_mixture", "epoch_size", "_block")


def _code_dtype(n: int) -> np.dtype:
    """The narrowest signed integer that numbers ``n`` distinct values."""
    for dt in (np.int8, np.int16, np.int32):
        if n <= np.iinfo(dt).max + 1:
            return np.dtype(dt)
    return np.dtype(np.int64)


def _first_appearance_codes(column: str, chunks: list[Any]) -> tuple[np.ndarray, Any]:
    """(codes, distinct values as an Arrow array) of a column read as dictionary chunks, the codes numbered
    in order of first appearance (what ``pyarrow.compute.dictionary_encode`` gives the column of strings).

    Arrow unifies the chunks' dictionaries in C++; a file whose dictionaries are not in order of first
    appearance (another writer's, or unused values) is renumbered, so the result never depends on the writer.
    """
    import pyarrow as pa

    if any(c.null_count for c in chunks):
        raise ValueError(f"column {column!r} has empty (null) values")
    unified = pa.chunked_array(chunks).unify_dictionaries()
    values = unified.chunk(0).dictionary
    codes = np.concatenate([c.indices.to_numpy(zero_copy_only=False) for c in unified.chunks])
    top = np.maximum.accumulate(codes)
    if codes[0] != 0 or top[-1] != len(values) - 1 or np.any(np.diff(top) > 1):
        present, first = np.unique(codes, return_index=True)
        seen = present[np.argsort(first)]  # codes in order of first appearance
        renumber = np.zeros(len(values), codes.dtype)
        renumber[seen] = np.arange(len(seen), dtype=codes.dtype)
        codes, values = renumber[codes], values.take(pa.array(seen))
    return codes.astype(_code_dtype(len(values))), values


def _write_strings(writer: SharedArraysWriter, name: str, values: Any) -> None:
    """An Arrow string array as ``name_offsets`` + ``name_data`` (a ``StringColumn``)."""
    import pyarrow as pa

    wide = pa.types.is_large_string(values.type) or pa.types.is_large_binary(values.type)
    dtype = np.int64 if wide else np.int32
    offs = np.frombuffer(
        values.buffers()[1], dtype, len(values) + 1, values.offset * np.dtype(dtype).itemsize
    )
    writer.add(f"{name}_offsets", (offs - offs[0]).astype(np.int64))
    nbytes = int(offs[-1] - offs[0])
    data = (
        np.frombuffer(values.buffers()[2], np.uint8, nbytes, int(offs[0]))
        if nbytes
        else np.zeros(0, np.uint8)
    )
    writer.add(f"{name}_data", data)


class RowIndex:
    """The columns of a manifest or mixture a loader needs, as compact read-only arrays (see the module
    docstring); one shared mapping holds all per-row arrays, pickling hands a spawned worker the mapping."""

    path: str
    ids: StringColumn
    root_code: np.ndarray
    roots: list[str]
    shard_code: np.ndarray
    shards: StringColumn
    group_code: np.ndarray
    groups: list[str]
    index: np.ndarray
    height: np.ndarray
    width: np.ndarray
    comp_code: np.ndarray  # component (dataset) of each row
    comps: list[str]
    comp_rows: list[np.ndarray]  # row numbers of each component (views into ``order``)
    order: np.ndarray  # all row numbers grouped by component, in manifest order within each
    weights: np.ndarray  # per component, sums to 1
    is_mixture: bool
    epoch_size: int

    def __init__(self, block: SharedArrays, **small: Any) -> None:
        self._block = block
        for key, value in small.items():
            setattr(self, key, value)
        self._bind()

    def _bind(self) -> None:
        """The per-row attributes as views of the shared block."""
        a = self._block.arrays
        self.ids = StringColumn(a["id_offsets"], a["id_data"])
        self.shards = StringColumn(a["shard_offsets"], a["shard_data"])
        for name in (
            "root_code",
            "shard_code",
            "group_code",
            "comp_code",
            "index",
            "height",
            "width",
            "order",
        ):
            setattr(self, name, a[name])
        counts = np.bincount(self.comp_code, minlength=len(self.comps))
        self.comp_rows = np.split(self.order, np.cumsum(counts)[:-1])  # views into ``order``

    def __getstate__(self) -> dict[str, Any]:
        return {key: self.__dict__[key] for key in _STATE}  # the views are rebuilt from the block

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind()

    def __len__(self) -> int:
        return len(self.index)

    @property
    def nbytes(self) -> int:
        """Bytes of the shared block (every per-row array)."""
        return self._block.nbytes

    @property
    def fingerprint(self) -> str:
        """Identifies the source for resume checks: sizes, weights and end ids."""
        n = len(self)
        key = {
            "v": SEQUENCE_VERSION,
            "rows": n,
            "comps": self.comps,
            "counts": [len(r) for r in self.comp_rows],
            "weights": [round(float(w), 12) for w in self.weights],
            "ends": [self.ids[0], self.ids[n - 1]] if n else [],
        }
        return hashlib.sha1(json.dumps(key).encode()).hexdigest()[:16]

    def sample_id(self, row: int) -> str:
        return self.ids[row]

    def location(self, row: int) -> tuple[str, str, str, int]:
        """(root, shard, group, index) of a row: the arguments of ``datakit.format.shards.ShardCache.read``."""
        return (
            self.roots[self.root_code[row]],
            self.shards[self.shard_code[row]],
            self.groups[self.group_code[row]],
            int(self.index[row]),
        )


def _parquet_file(p: str, dictionary: list[str]) -> Any:
    """The parquet file at a path or URL (a URL is fetched whole), its string columns read as dictionaries."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from datakit.format.manifest import PARQUET_EXPECTED
    from datakit.store.core import split_location

    try:
        if "://" not in p:
            return pq.ParquetFile(p, read_dictionary=dictionary, page_checksum_verification=True)
        store, key = split_location(p)
        data = pa.BufferReader(store.read_bytes(key))
        return pq.ParquetFile(data, read_dictionary=dictionary, page_checksum_verification=True)
    except (pa.ArrowInvalid, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{p}: unreadable as parquet ({exc}); expected {PARQUET_EXPECTED}") from None


def load_rows(source: str | Path) -> RowIndex:
    """Read a mixture parquet, a manifest parquet or a conversion output directory into a ``RowIndex``."""
    import pyarrow as pa  # not pyarrow.compute: its import alone costs a fresh process ~0.3 s

    from datakit.format import checksum
    from datakit.format.manifest import file_head, resolve_manifest
    from datakit.load.mixture import mixture_metadata, read_parquet_schema, resolve_root

    p = resolve_manifest(source)  # a file, a conversion's directory, or a URL (s3://.../manifest.parquet)
    if "://" not in p and not Path(p).exists():
        raise FileNotFoundError(f"no manifest or mixture at {p}")
    schema = read_parquet_schema(p)  # a non-parquet file is described, not "Parquet file size is 5 bytes"
    names = set(schema.names)
    need = {"id", "shard", "group", "index", "height", "width", "dataset"}
    if not need <= names:
        raise ValueError(f"{p}: not a manifest or mixture (lacks columns {sorted(need - names)})")
    is_mixture = "weight" in names
    comp_col = "component" if is_mixture and "component" in names else "dataset"
    if is_mixture and not {"root", "component"} <= names:
        raise ValueError(
            f"{p}: a mixture (it has weights) without its columns {sorted({'root', 'component'} - names)}"
        )
    dict_cols = ["shard", "group", comp_col] + (["root"] if is_mixture else [])
    pf = _parquet_file(p, dict_cols)
    n = pf.metadata.num_rows
    if n == 0:
        raise ValueError(f"{p}: has no rows")
    chunks: dict[str, list[Any]] = {c: [] for c in dict_cols}
    comp_weight: dict[str, float] = {}  # each component's weight, at its first row
    ints = {c: np.empty(n, np.int32) for c in ("index", "height", "width")}
    writer = SharedArraysWriter("datakit-row-index")
    writer.begin("id_data", np.uint8)  # the ids' bytes go straight into the block, batch by batch
    id_offsets = np.zeros(n + 1, np.int64)
    row = 0
    cols = ["id", *dict_cols, "index", "height", "width"] + (["weight"] if is_mixture else [])
    # the columns read are checked against the file's checksum record as they stream (datakit.format.checksum)
    record = checksum.read_record(p, pf.schema_arrow.metadata, lambda: file_head(p))
    hashers = [checksum.ColumnHasher(c) for c in cols] if record else []
    # one thread: decode threads' allocator heaps keep what they freed (measured: 54 MB more resident at 6.2 M
    # rows) and the read is no faster for them
    batches = pf.iter_batches(batch_size=_BATCH_ROWS, columns=cols, use_threads=False)
    for batch in checksum.checked_batches(p, batches, hashers):
        m = batch.num_rows
        ids = batch.column("id")
        if ids.null_count:
            raise ValueError(f"{p}: column 'id' has empty (null) values at rows near {row}")
        wide = pa.types.is_large_string(ids.type) or pa.types.is_large_binary(ids.type)
        offs = np.frombuffer(
            ids.buffers()[1], np.int64 if wide else np.int32, m + 1, ids.offset * (8 if wide else 4)
        )
        if offs[-1] > offs[0]:
            writer.extend(np.frombuffer(ids.buffers()[2], np.uint8, int(offs[-1] - offs[0]), int(offs[0])))
        id_offsets[row + 1 : row + m + 1] = id_offsets[row] + (offs[1:] - offs[0])
        for c in dict_cols:
            arr = batch.column(c)
            chunks[c].append(arr if pa.types.is_dictionary(arr.type) else arr.dictionary_encode())
        if is_mixture:
            comp = chunks[comp_col][-1]
            local = comp.indices.to_numpy(zero_copy_only=False)
            for code in np.flatnonzero(np.bincount(local, minlength=len(comp.dictionary))).tolist():
                name = comp.dictionary[code].as_py()
                if name not in comp_weight:  # the component's first row is in this batch
                    comp_weight[name] = batch.column("weight")[int(np.argmax(local == code))].as_py()
        for c, out in ints.items():
            out[row : row + m] = batch.column(c).to_numpy(zero_copy_only=False)
        row += m
    if row != n:  # a damaged footer: fewer rows decode than it promises (none at all: no batch to delete)
        raise ValueError(f"{p}: {row} rows decode, its footer says {n}: the file is damaged")
    del batch, ids
    checksum.check_columns(p, record, hashers, row)
    coded = {c: _first_appearance_codes(c, chunks.pop(c)) for c in dict_cols}
    comp_code, comp_values = coded[comp_col]
    comps = comp_values.to_pylist()
    counts = np.bincount(comp_code, minlength=len(comps))
    if is_mixture:
        weights = np.array([comp_weight[c] for c in comps], np.float64)
        root_code, root_values = coded["root"]
        roots = [
            resolve_root(r, p) for r in root_values.to_pylist()
        ]  # relative roots: against the mixture's location
        epoch = int(mixture_metadata(p, schema).get("epoch_size") or n)
    else:
        weights = counts / n  # one manifest: uniform over its rows
        roots = [p.rsplit("/", 1)[0] if "://" in p else str(Path(p).resolve().parent)]
        root_code = np.zeros(n, np.int8)
        epoch = n
    if abs(weights.sum() - 1.0) > 1e-6 or np.any(weights <= 0):
        raise ValueError(f"{p}: component weights {weights.tolist()} do not form a distribution")
    narrow_rows = np.int32 if n < 2**31 else np.int64
    writer.add("id_offsets", id_offsets.astype(np.int32) if id_offsets[-1] < 2**31 else id_offsets)
    del id_offsets
    _write_strings(writer, "shard", coded["shard"][1])
    for name, values in (
        ("root_code", root_code),
        ("shard_code", coded["shard"][0]),
        ("group_code", coded["group"][0]),
        ("comp_code", comp_code),
        ("order", np.argsort(comp_code, kind="stable").astype(narrow_rows)),
        *ints.items(),
    ):
        writer.add(name, values)
    groups = coded["group"][1].to_pylist()
    del coded, ints, root_code, comp_code
    pa.default_memory_pool().release_unused()  # the read's freed buffers back to the system, not kept for later
    return RowIndex(
        writer.finish(),
        path=p,
        roots=roots,
        groups=groups,
        comps=comps,
        weights=weights,
        is_mixture=is_mixture,
        epoch_size=epoch,
    )


__all__ = ["RowIndex", "load_rows"]
