"""The checksum every parquet table datakit writes carries (manifests, mixtures, failures, exclusions).

Why: a manifest is the index of a dataset; a flipped byte in it silently changed ids, intrinsics or depth
statistics while every shard still verified. Parquet's page checksums (written and verified here) cover data
pages only, not the footer that holds the schema and the key-value metadata (dataset, points_dtype, the
mixture's report). So the footer also records a digest of what a reader decodes (crc32c streams, combined
with sha256):

* per column, over its canonical values (the column's name and type, the row numbers of its nulls, and its
  values: little-endian numbers, or string lengths plus bytes), independent of how the file splits it into
  row groups, pages or record batches and of whether a reader decodes strings as dictionaries, so a reader
  that streams a few columns batch by batch (``datakit.load.row_index``) checks exactly what it reads;
* over the key-value metadata (every key but the record itself), checkable from the footer alone.

The record sits under ``datakit.checksum`` beside a second key naming the algorithm. A file written before
checksums existed has neither key and no CRC in its first page header: it reads as *unverified* (``datakit
verify`` says so). A damaged file never passes for one: a flip in the record's key name leaves the algorithm
key, and a flip that drops the whole key-value list (Parquet's reader then skips it) leaves the page CRC,
read from the page header at byte 4 (``first_page_has_crc``). A mismatch is one line naming the file
(``ChecksumError``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import google_crc32c
import numpy as np
import pyarrow as pa

CHECKSUM_KEY = b"datakit.checksum"
ALGORITHM_KEY = b"datakit.checksum_algorithm"
ALGORITHM = b"crc32c-columns-1"
_OWN_KEYS = (CHECKSUM_KEY, ALGORITHM_KEY)


class ChecksumError(ValueError):
    """A table whose bytes do not decode to what was written: one line naming the file."""

    def __init__(self, location: object, what: str) -> None:
        super().__init__(
            f"{location}: checksum mismatch ({what}): the file is damaged; reconvert or restore it"
        )


class ColumnHasher:
    """The digest of one column's canonical values, fed chunk by chunk in row order (any chunking)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.type: str | None = None
        self.rows = 0
        # crc32c (hardware, ~15 GB/s) over the streams, sha256 over their three crcs: the check is against
        # damage, and a digest kept in the same file buys nothing against a hostile writer, so the cost is what
        # matters (sha256 over a 6.2 M-row mixture's ids took a third of its loading time)
        self._values = google_crc32c.Checksum()
        self._lengths = google_crc32c.Checksum()
        self._nulls = google_crc32c.Checksum()

    def update(self, array: pa.Array | pa.ChunkedArray) -> None:
        if isinstance(array, pa.ChunkedArray):
            for chunk in array.chunks:
                self.update(chunk)
            return
        if pa.types.is_dictionary(array.type):
            array = array.dictionary_decode()
        kind = str(array.type)
        if self.type is None:
            self.type = kind
        elif kind != self.type:
            self.type = f"{self.type}|{kind}"  # mixed chunk types never match a written digest
        if array.null_count:
            valid = array.is_valid().to_numpy(zero_copy_only=False)
            self._nulls.update((np.flatnonzero(~valid) + self.rows).astype("<i8").tobytes())
        self.rows += len(array)
        t = array.type
        if (
            pa.types.is_string(t)
            or pa.types.is_binary(t)
            or pa.types.is_large_string(t)
            or pa.types.is_large_binary(t)
        ):
            self._strings(
                array.fill_null(b"" if pa.types.is_binary(t) or pa.types.is_large_binary(t) else "")
            )
        elif pa.types.is_integer(t) or pa.types.is_floating(t):
            values = array.fill_null(0).to_numpy(zero_copy_only=False)
            self._values.update(np.ascontiguousarray(values, values.dtype.newbyteorder("<")).tobytes())
        elif pa.types.is_boolean(t):
            self._values.update(
                array.fill_null(False).to_numpy(zero_copy_only=False).astype(np.uint8).tobytes()
            )
        else:  # any other type (none in datakit's tables): its values as JSON
            self._values.update(json.dumps(array.to_pylist(), default=str).encode())

    def _strings(self, array: pa.Array) -> None:
        wide = pa.types.is_large_string(array.type) or pa.types.is_large_binary(array.type)
        n = len(array)
        offsets = np.frombuffer(
            array.buffers()[1], np.int64 if wide else np.int32, n + 1, array.offset * (8 if wide else 4)
        )
        self._lengths.update(np.diff(offsets).astype("<i8").tobytes())
        if n and offsets[-1] > offsets[0]:
            self._values.update(memoryview(array.buffers()[2])[int(offsets[0]) : int(offsets[-1])])

    def hexdigest(self) -> str:
        h = hashlib.sha256()
        for part in (self.name, self.type or "", str(self.rows)):
            h.update(part.encode() + b"\0")
        for sub in (self._values, self._lengths, self._nulls):
            h.update(sub.digest())
        return h.hexdigest()


def _meta_digest(meta: dict[bytes, bytes]) -> str:
    h = hashlib.sha256()
    for key in sorted(k for k in meta if k != CHECKSUM_KEY):
        for part in (key, meta[key]):
            h.update(len(part).to_bytes(8, "little") + part)
    return h.hexdigest()


def column_digest(name: str, array: pa.Array | pa.ChunkedArray) -> str:
    hasher = ColumnHasher(name)
    hasher.update(array)
    return hasher.hexdigest()


def seal(table: pa.Table) -> pa.Table:
    """``table`` with its checksum record in the schema metadata (any earlier record replaced)."""
    meta = {k: v for k, v in (table.schema.metadata or {}).items() if k not in _OWN_KEYS}
    meta[ALGORITHM_KEY] = ALGORITHM
    record = {
        "rows": table.num_rows,
        "meta": _meta_digest(meta),
        "columns": {name: column_digest(name, table.column(name)) for name in table.column_names},
    }
    meta[CHECKSUM_KEY] = json.dumps(record, sort_keys=True).encode()
    return table.replace_schema_metadata(meta)


def first_page_has_crc(head: bytes) -> bool:
    """Whether the Parquet page header at byte 4 (the first column chunk's first page) carries a CRC: its
    field 4, read in Thrift's compact protocol (fields 1-3 are i32 sizes, each a one-byte header + varint)."""
    if head[:4] != b"PAR1":
        return False
    pos, field_id = 4, 0
    while pos < len(head):
        header = head[pos]
        delta, kind = header >> 4, header & 0x0F
        if header == 0 or delta == 0 or kind != 5:  # a struct's end, a long-form header, or not an i32
            return False
        field_id += delta
        if field_id == 4:
            return True
        if field_id > 4:
            return False
        pos += 1
        while pos < len(head) and head[pos] & 0x80:  # the field's zigzag varint
            pos += 1
        pos += 1
    return False


def read_record(
    location: object, meta: dict[bytes, bytes] | None, head: Callable[[], bytes] | None = None
) -> dict[str, Any] | None:
    """The checked checksum record of a file's key-value metadata; None for a file written before checksums.
    ``head``: the file's first bytes, asked for only when the record is absent (a damaged file whose page
    headers carry CRCs was written with a record). Raises ``ChecksumError`` when the metadata is not what
    was written."""
    meta = meta or {}
    raw = meta.get(CHECKSUM_KEY)
    if raw is None:
        if ALGORITHM_KEY in meta or (head is not None and first_page_has_crc(head())):
            raise ChecksumError(location, "its checksum record is missing")
        return None
    if meta.get(ALGORITHM_KEY) != ALGORITHM:
        raise ChecksumError(location, f"unknown checksum algorithm {meta.get(ALGORITHM_KEY)!r}")
    try:
        record = json.loads(raw)
        ok = isinstance(record["columns"], dict) and isinstance(record["rows"], int)
    except (ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        raise ChecksumError(location, "its checksum record is unreadable")
    if record.get("meta") != _meta_digest(meta):
        raise ChecksumError(location, "in the key-value metadata")
    return record


def check_columns(
    location: object, record: dict[str, Any] | None, hashers: list[ColumnHasher], rows: int
) -> None:
    """Each hashed column (all read rows of it) against the record; nothing to do for an unverified file."""
    if record is None:
        return
    if rows != record["rows"]:
        raise ChecksumError(location, f"{rows} rows read, {record['rows']} written")
    for h in hashers:
        if record["columns"].get(h.name) != h.hexdigest():
            raise ChecksumError(location, f"in column {h.name!r}")


def _names(location: object, schema: pa.Schema, record: dict[str, Any] | None, full: bool) -> list[str]:
    """The schema's column names, checked against the record (all of them when ``full``); a name that is not
    text is one line (a damaged footer)."""
    try:
        names = schema.names
    except UnicodeDecodeError:
        if record is None:
            raise ValueError(f"{location}: a column name is not UTF-8 text; the file is damaged") from None
        raise ChecksumError(location, "a column name is not text") from None
    if record is not None and full and sorted(record["columns"]) != sorted(names):
        raise ChecksumError(location, "its columns are not the ones written")
    return names


def check_table(
    location: object, table: pa.Table, full: bool, head: Callable[[], bytes] | None = None
) -> dict[str, Any] | None:
    """Check a decoded table (all columns when ``full``, else the ones read) against its record; return it."""
    record = read_record(location, table.schema.metadata, head)
    names = _names(location, table.schema, record, full)
    hashers = []
    for name in names:
        h = ColumnHasher(name)
        h.update(table.column(name))
        hashers.append(h)
    check_columns(location, record, hashers, table.num_rows)
    return record


def check_schema(location: object, schema: pa.Schema, head: Callable[[], bytes] | None = None) -> None:
    """What the footer alone can show: the metadata digest and the column names against the record."""
    _names(location, schema, read_record(location, schema.metadata, head), full=True)


def strip(meta: dict[bytes, bytes] | None) -> dict[bytes, bytes] | None:
    """Metadata without the checksum keys (what a caller sees: they describe the file, not the table)."""
    if not meta:
        return meta
    return {k: v for k, v in meta.items() if k not in _OWN_KEYS} or None


def checked_batches(location: object, batches: Iterator[Any], hashers: list[ColumnHasher]) -> Iterator[Any]:
    """Record batches of a streamed read, each fed to the hashers of its columns; a failed page CRC or a page
    that does not decode is one line naming the file."""
    try:
        for batch in batches:
            for h in hashers:
                h.update(batch.column(h.name))
            yield batch
    except (pa.ArrowException, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        if _is_crc_failure(exc):
            raise ChecksumError(location, "a data page's CRC") from None
        why = " ".join(str(exc).split())  # pyarrow's text may span lines
        raise ValueError(f"{location}: a damaged parquet page ({why}); reconvert or restore it") from None


def _is_crc_failure(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and ("CRC checksum" in str(exc) or "page integrity" in str(exc))


@contextmanager
def page_checks(location: object) -> Iterator[None]:
    """A failed page CRC (Parquet's own page checksum) as the one-line ``ChecksumError``."""
    try:
        yield
    except OSError as exc:
        if _is_crc_failure(exc):
            raise ChecksumError(location, "a data page's CRC") from None
        raise


__all__ = [
    "ALGORITHM",
    "ALGORITHM_KEY",
    "CHECKSUM_KEY",
    "ChecksumError",
    "ColumnHasher",
    "check_columns",
    "check_schema",
    "checked_batches",
    "check_table",
    "column_digest",
    "first_page_has_crc",
    "page_checks",
    "read_record",
    "seal",
    "strip",
]
