"""The row index: the columns of a manifest or mixture a loader needs, as compact arrays.

Why compact arrays and not a table of Python rows: the index lives in the stream object, which every DataLoader
worker inherits (forked: pages shared copy-on-write, which Python objects' reference counts would dirty) or
receives pickled (spawned). Strings that repeat (roots, shards, groups, datasets) are dictionary-encoded into
int32 codes plus one list of distinct values; ids stay one Arrow array. Reading a mixture resolves its relative
roots against the mixture file's location and reads its ``epoch_size``; a plain manifest is one root (its
directory) and is uniform over its rows.

``RowIndex.fingerprint`` identifies the source (sizes, components, weights, end ids) and the sequence version
(``datakit.load.sequence.SEQUENCE_VERSION``) for the stream's resume check.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datakit.load.sequence import SEQUENCE_VERSION


def _encode(column: pa.ChunkedArray) -> tuple[np.ndarray, list[str]]:
    enc = pc.dictionary_encode(column).combine_chunks()
    return enc.indices.to_numpy(zero_copy_only=False).astype(np.int32), enc.dictionary.to_pylist()


@dataclass
class RowIndex:
    """The columns of a manifest or mixture a loader needs, as compact arrays (fork-friendly, no Python rows)."""

    path: str
    ids: pa.Array
    root_code: np.ndarray
    roots: list[str]
    shard_code: np.ndarray
    shards: list[str]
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

    def __len__(self) -> int:
        return len(self.index)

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
            "ends": [self.ids[0].as_py(), self.ids[n - 1].as_py()] if n else [],
        }
        return hashlib.sha1(json.dumps(key).encode()).hexdigest()[:16]

    def sample_id(self, row: int) -> str:
        return self.ids[row].as_py()

    def location(self, row: int) -> tuple[str, str, str, int]:
        """(root, shard, group, index) of a row: the arguments of ``datakit.format.shards.ShardCache.read``."""
        return (
            self.roots[self.root_code[row]],
            self.shards[self.shard_code[row]],
            self.groups[self.group_code[row]],
            int(self.index[row]),
        )


def load_rows(source: str | Path) -> RowIndex:
    """Read a mixture parquet, a manifest parquet or a conversion output directory into a ``RowIndex``."""
    from datakit.format.manifest import read_table_at, resolve_manifest

    p = resolve_manifest(source)  # a file, a conversion's directory, or a URL (s3://.../manifest.parquet)
    if "://" not in p and not Path(p).exists():
        raise FileNotFoundError(f"no manifest or mixture at {p}")
    from datakit.load.mixture import read_parquet_schema

    schema = read_parquet_schema(p)  # a non-parquet file is described, not "Parquet file size is 5 bytes"
    names = set(schema.names)
    need = {"id", "shard", "group", "index", "height", "width", "dataset"}
    if not need <= names:
        raise ValueError(f"{p}: not a manifest or mixture (lacks columns {sorted(need - names)})")
    is_mixture = "weight" in names
    cols = sorted(need | ({"root", "component", "weight"} if is_mixture else set()))
    table = read_table_at(p, columns=cols)
    n = table.num_rows
    if n == 0:
        raise ValueError(f"{p}: has no rows")
    if is_mixture:
        from datakit.load.mixture import resolve_root

        root_code, roots = _encode(table.column("root"))
        roots = [resolve_root(r, p) for r in roots]  # relative roots: against the mixture's location
        comp_code, comps = _encode(table.column("component"))
        wcol = table.column("weight").to_numpy()
        weights = np.zeros(len(comps))
        first = np.unique(comp_code, return_index=True)[1]
        weights[comp_code[first]] = wcol[first]
        from datakit.load.mixture import mixture_metadata

        epoch = int(mixture_metadata(p, schema).get("epoch_size") or n)
    else:
        root = p.rsplit("/", 1)[0] if "://" in p else str(Path(p).resolve().parent)
        root_code, roots = np.zeros(n, np.int32), [root]
        comp_code, comps = _encode(table.column("dataset"))
        weights = np.bincount(comp_code, minlength=len(comps)) / n  # one manifest: uniform over its rows
        epoch = n
    if abs(weights.sum() - 1.0) > 1e-6 or np.any(weights <= 0):
        raise ValueError(f"{p}: component weights {weights.tolist()} do not form a distribution")
    order = np.argsort(comp_code, kind="stable")
    counts = np.bincount(comp_code, minlength=len(comps))
    comp_rows = np.split(order, np.cumsum(counts)[:-1])  # views into ``order``
    shard_code, shards = _encode(table.column("shard"))
    group_code, groups = _encode(table.column("group"))
    return RowIndex(
        path=p,
        ids=table.column("id").combine_chunks(),
        root_code=root_code,
        roots=roots,
        shard_code=shard_code,
        shards=shards,
        group_code=group_code,
        groups=groups,
        index=table.column("index").to_numpy().astype(np.int32),
        height=table.column("height").to_numpy().astype(np.int32),
        width=table.column("width").to_numpy().astype(np.int32),
        comp_code=comp_code,
        comps=comps,
        comp_rows=comp_rows,
        order=order,
        weights=weights,
        is_mixture=is_mixture,
        epoch_size=epoch,
    )


__all__ = ["RowIndex", "load_rows"]
