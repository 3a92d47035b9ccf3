"""A manifest's samples, read back through the one shard reader: ``read_sample`` / ``iter_samples``.

It sits above both ``datakit.format.manifest`` (which rows exist, where their shards are) and ``datakit.format.shards`` (how
a row's arrays are stored), so neither of those has to import the other's reader to serve the other side.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from datakit.format.manifest import location_parent, read_manifest, resolve_manifest
from datakit.format.shards import ShardReader, sample_from_row
from datakit.load.mixture import resolve_root
from datakit.schema import Sample

__all__ = ["iter_samples", "read_sample"]


def _manifest_rows(manifest_path: str | Path) -> tuple[str, list[dict]]:
    """(the dataset root of each row, the rows): a manifest's own folder, or a mixture row's ``root`` resolved
    against the mixture's location exactly as the stream resolves it (``mixture.resolve_root``)."""
    location = resolve_manifest(manifest_path)
    rows = read_manifest(manifest_path).to_pylist()
    own = location_parent(location)
    return [resolve_root(r["root"], location) if r.get("root") else own for r in rows], rows


def iter_samples(manifest_path: str | Path) -> Iterator[Sample]:
    """Yield ``Sample``s in manifest order (opens each shard root once)."""
    roots, rows = _manifest_rows(manifest_path)
    readers: dict[str, ShardReader] = {}
    for r, row in zip(roots, rows):
        reader = readers.get(r) or readers.setdefault(r, ShardReader(r))
        yield sample_from_row(reader, row)


def read_sample(manifest_path: str | Path, row_index: int) -> Sample:
    """Read the sample of one manifest row."""
    roots, rows = _manifest_rows(manifest_path)
    if not 0 <= row_index < len(rows):
        raise IndexError(f"{manifest_path}: row {row_index} out of range (manifest has {len(rows)} rows)")
    return sample_from_row(ShardReader(roots[row_index]), rows[row_index])
