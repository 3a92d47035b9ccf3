"""Parquet manifests: one row per stored sample, readable without opening any shard.

``manifest.parquet`` carries what a loader or a person needs (ids, shard location, size, intrinsics,
valid/sky fractions, depth percentiles, source path) and schema metadata naming the dataset, the converter
version and the manifest format. ``failures.parquet`` has one row per sample that could not be converted;
``excluded.parquet`` one row per sample the dataset itself excludes.

Every file here is read and written by location, a local path or an object-store URL
(``s3://bucket/prefix/manifest.parquet``), through ``datakit.store.core``: a whole-object write (atomic
locally, one PUT on S3), so a reader never sees half a manifest. Every table is written with Parquet page
checksums and a digest of its decoded columns and metadata (``datakit.format.checksum``), and every read here
checks both: a damaged file is refused in one line, never read as different values.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datakit.format import checksum
from datakit.format.shards import POINTS_DTYPE, StoredSample
from datakit.schema import Sample
from datakit.store.core import Store, StoreError, is_url, join_location, split_location

MANIFEST_FORMAT_VERSION = "1"
MANIFEST_FILE = "manifest.parquet"
FAILURES_FILE = "failures.parquet"
EXCLUDED_FILE = "excluded.parquet"
PROVENANCE_FILE = "provenance.json"

MANIFEST_SCHEMA = pa.schema(
    [
        ("id", pa.string()),
        ("dataset", pa.string()),
        ("scene", pa.string()),
        ("frame", pa.string()),
        ("camera", pa.string()),
        ("shard", pa.string()),
        ("group", pa.string()),
        ("index", pa.int32()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("fx", pa.float64()),
        ("fy", pa.float64()),
        ("cx", pa.float64()),
        ("cy", pa.float64()),
        ("valid_frac", pa.float32()),
        ("sky_frac", pa.float32()),
        ("depth_min", pa.float32()),
        ("depth_p01", pa.float32()),
        ("depth_p50", pa.float32()),
        ("depth_p99", pa.float32()),
        ("depth_max", pa.float32()),
        ("points_dtype", pa.string()),
        ("source", pa.string()),
        ("meta_json", pa.string()),
    ]
)

FAILURES_SCHEMA = pa.schema([("id", pa.string()), ("source", pa.string()), ("reason", pa.string())])
EXCLUDED_SCHEMA = pa.schema([("path", pa.string()), ("reason", pa.string())])


def manifest_row(sample: Sample, stored: StoredSample) -> dict[str, Any]:
    """The manifest row of one converted sample."""
    m = sample.meta
    z = sample.points[..., 2][sample.valid]
    if z.size:
        p01, p50, p99 = (float(v) for v in np.percentile(z, [1, 50, 99]))
        zmin, zmax = float(z.min()), float(z.max())
    else:
        p01 = p50 = p99 = zmin = zmax = float("nan")
    k = sample.intrinsics
    extras = {key: value for key, value in m.items() if key != "counters"}
    return {
        "id": sample.sample_id,
        "dataset": str(m["dataset"]),
        "scene": str(m["scene"]),
        "frame": str(m["frame"]),
        "camera": str(m["camera"]),
        "shard": stored.shard,
        "group": stored.group,
        "index": stored.index,
        "height": sample.height,
        "width": sample.width,
        "fx": None if k is None else float(k[0, 0]),
        "fy": None if k is None else float(k[1, 1]),
        "cx": None if k is None else float(k[0, 2]),
        "cy": None if k is None else float(k[1, 2]),
        "valid_frac": float(sample.valid.mean()),
        "sky_frac": float(sample.sky.mean()),
        "depth_min": zmin,
        "depth_p01": p01,
        "depth_p50": p50,
        "depth_p99": p99,
        "depth_max": zmax,
        "points_dtype": stored.points_dtype,
        "source": str(m.get("source", "")),
        "meta_json": json.dumps(extras, sort_keys=True, default=_json_default),
    }


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-serialisable in sample meta: {type(obj).__name__}")


def table_bytes(table: pa.Table) -> bytes:
    """A table as parquet bytes (zstd, page checksums, the digest record), ready for one whole-object write."""
    sink = pa.BufferOutputStream()
    pq.write_table(checksum.seal(table), sink, compression="zstd", write_page_checksum=True)
    return sink.getvalue().to_pybytes()


def write_table_at(location: str | Path, table: pa.Table) -> str | Path:
    """Write ``table`` as parquet to a file path or URL, whole (atomic rename locally, one PUT on S3)."""
    store, key = split_location(location)
    store.write_bytes(key, table_bytes(table))
    return location if is_url(location) else Path(location)


PARQUET_EXPECTED = "a parquet manifest or mixture (the output of `datakit convert` or `datakit mix`)"


def _describe_file(path: str) -> str:
    """What a local file that pyarrow cannot read looks like (size, text or binary, its first bytes)."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError as exc:
        return f"unreadable ({exc.strerror or exc})"
    if size == 0:
        return "an empty file"
    if head.startswith(b"PAR1"):
        return f"a damaged or truncated parquet file ({size} bytes)"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return f"a binary file of {size} bytes starting {head[:8]!r}"
    first = text.strip().splitlines()[0][:40] if text.strip() else ""
    return f"a text file of {size} bytes starting {first!r}"


@contextmanager
def _as_parquet(location: str | Path, expected: str) -> Iterator[None]:
    """A file that is not parquet is named and described ("a text file of 5 bytes starting 'hello'"), never just
    pyarrow's "Parquet file size is 5 bytes"; a missing file or an object-store error passes through."""
    try:
        yield
    except (FileNotFoundError, StoreError):
        raise
    except (pa.ArrowException, OSError, UnicodeDecodeError) as exc:  # a damaged footer: names not text
        p = str(location)
        what = _describe_file(p) if not is_url(p) else f"unreadable as parquet ({exc})"
        raise ValueError(f"{p}: {what}, not parquet; expected {expected}") from None


def read_table_at(
    location: str | Path, columns: list[str] | None = None, expected: str = PARQUET_EXPECTED
) -> pa.Table:
    """Read a parquet file from a path or URL (a URL is fetched whole, through ``datakit.store.core``), checked
    against its checksums (the columns read and the metadata); the table's metadata is without the record."""
    with _as_parquet(location, expected), checksum.page_checks(location):
        if not is_url(location):
            table = pq.read_table(str(location), columns=columns, page_checksum_verification=True)
        else:
            store, key = split_location(location)
            source = pa.BufferReader(store.read_bytes(key))
            table = pq.read_table(source, columns=columns, page_checksum_verification=True)
    checksum.check_table(location, table, full=columns is None, head=lambda: file_head(location))
    return table.replace_schema_metadata(checksum.strip(table.schema.metadata))


def checksum_state(location: str | Path) -> str:
    """ "verified" when the file carries a checksum record (``read_table_at`` checks it), "unverified" for a
    file written before checksums; a damaged record raises ``checksum.ChecksumError``."""
    with _as_parquet(location, PARQUET_EXPECTED):
        meta = _raw_schema(location).metadata
    record = checksum.read_record(location, meta, lambda: file_head(location))
    return "unverified" if record is None else "verified"


def file_head(location: str | Path, n: int = 64) -> bytes:
    """A file's first ``n`` bytes (one ranged GET from a URL)."""
    if not is_url(location):
        with open(location, "rb") as f:
            return f.read(n)
    store, key = split_location(location)
    return store.read_range(key, 0, min(n, store.size(key)))


def _raw_schema(location: str | Path) -> pa.Schema:
    if not is_url(location):
        return pq.read_schema(str(location))
    store, key = split_location(location)
    return pq.read_schema(pa.PythonFile(StoreFile(store, key), mode="r"))


def read_schema_at(location: str | Path, expected: str = PARQUET_EXPECTED) -> pa.Schema:
    """A parquet file's schema (with metadata) from a path or URL: from a URL only the footer is fetched. The
    metadata is checked against the checksum record (its digest needs only the footer) and returned without it."""
    with _as_parquet(location, expected):
        schema = _raw_schema(location)
    checksum.check_schema(location, schema, lambda: file_head(location))
    return schema.with_metadata(checksum.strip(schema.metadata) or {})


class StoreFile(io.RawIOBase):
    """A read-only, seekable file over one object of a ``Store`` (each read is one ranged GET)."""

    def __init__(self, store: Store, key: str) -> None:
        super().__init__()
        self.store, self.key = store, key
        self._size = store.size(key)
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def readinto(self, buf) -> int:
        n = max(0, min(len(buf), self._size - self._pos))
        if n:
            buf[:n] = self.store.read_range(self.key, self._pos, n)
            self._pos += n
        return n


def write_manifest(
    out: str | Path,
    rows: list[dict],
    dataset: str,
    converter_version: str,
    storage: dict[str, str] | None = None,
) -> str | Path:
    """``storage``: how the shards store samples (points_dtype, image_codec, shard_format_version).
    ``out`` is a directory or a URL (``s3://bucket/prefix``)."""
    meta = {
        b"dataset": dataset.encode(),
        b"converter_version": str(converter_version).encode(),
        b"manifest_format_version": MANIFEST_FORMAT_VERSION.encode(),
        b"points_dtype": POINTS_DTYPE.encode(),
    }
    meta.update({k.encode(): str(v).encode() for k, v in (storage or {}).items()})
    table = pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA).replace_schema_metadata(meta)
    return write_table_at(join_location(out, MANIFEST_FILE), table)


def write_failures(out: str | Path, failures: list[dict]) -> str | Path:
    return write_table_at(
        join_location(out, FAILURES_FILE), pa.Table.from_pylist(failures, schema=FAILURES_SCHEMA)
    )


def write_excluded(out: str | Path, excluded: list[dict]) -> str | Path:
    return write_table_at(
        join_location(out, EXCLUDED_FILE), pa.Table.from_pylist(excluded, schema=EXCLUDED_SCHEMA)
    )


def write_json_at(location: str | Path, obj: Any) -> None:
    """A JSON document written whole to a path or URL (provenance, conversion parts and plans)."""
    store, key = split_location(location)
    store.write_bytes(key, json.dumps(obj, default=_json_default).encode())


def read_json_at(location: str | Path) -> Any | None:
    """A JSON document from a path or URL; None if there is none (a missing object is not an error here)."""
    store, key = split_location(location)
    try:
        return json.loads(store.read_bytes(key))
    except FileNotFoundError:
        return None


def write_provenance(out: str | Path, provenance: dict) -> None:
    write_json_at(join_location(out, PROVENANCE_FILE), provenance)


def resolve_manifest(path: str | Path, default_file: str = MANIFEST_FILE) -> str:
    """The parquet a path names: the file itself, or ``default_file`` in a conversion's output directory.

    A URL is a file when it ends in ``.parquet``, else the output "directory" (prefix) holding it.
    """
    p = str(path)
    if is_url(p):
        return p if p.endswith(".parquet") else join_location(p, default_file)
    if Path(p).is_dir():
        return str(Path(p) / default_file)
    return p


def location_parent(path: str | Path) -> str:
    """The folder or URL prefix holding a file (a manifest's dataset root)."""
    p = str(path)
    if is_url(p):
        return p.rstrip("/").rsplit("/", 1)[0]
    return str(Path(p).resolve().parent)


def read_manifest(path: str | Path) -> pa.Table:
    """Read a manifest (or a mixture) parquet; ``path`` may be the file, its output directory or a URL."""
    p = resolve_manifest(path)
    if not is_url(p) and not Path(p).exists():
        raise FileNotFoundError(f"no manifest at {p} (run `datakit convert` first)")
    try:
        return read_table_at(p)
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"no manifest at {p} (run `datakit convert` first): {exc}") from exc


def manifest_metadata(path: str | Path) -> dict[str, str]:
    meta = read_schema_at(resolve_manifest(path)).metadata or {}
    return {k.decode(): v.decode() for k, v in meta.items()}


def _read_optional_table(out: str | Path, name: str) -> list[dict]:
    loc = join_location(out, name)
    if not is_url(loc):
        return read_table_at(loc).to_pylist() if Path(loc).exists() else []
    try:
        return read_table_at(loc).to_pylist()
    except FileNotFoundError:
        return []


def read_failures(out: str | Path) -> list[dict]:
    return _read_optional_table(out, FAILURES_FILE)


def read_excluded(out: str | Path) -> list[dict]:
    return _read_optional_table(out, EXCLUDED_FILE)


def read_provenance(out: str | Path) -> dict:
    return read_json_at(join_location(out, PROVENANCE_FILE)) or {}
