"""`datakit query "SQL" [ROOT]`: DuckDB SQL over the manifests of the converted datasets under a root.

Why here and not the ``duckdb`` program: the venv has DuckDB's Python package, not its shell, and an
``s3://`` root needs the project's credentials, endpoint, timeouts and retries (``datakit.store``), not
DuckDB's own S3 settings. So every parquet file is read through ``datakit.store.core.open_store`` as bytes,
handed to DuckDB as Arrow tables, and DuckDB itself is shut off from files and the network
(``enable_external_access = false``): a query sees exactly the tables below, nothing else.

Tables (one row per sample, failure or exclusion, over every dataset under the root, a union by column name):

* ``manifest`` -- ``manifest.parquet`` (its own ``dataset`` column names the converter);
  every table also has ``folder``, the converted dataset's folder (the name ``datakit mix`` uses);
* ``failures`` -- ``failures.parquet``, plus ``dataset``;
* ``excluded`` -- ``excluded.parquet``, plus ``dataset``.

ROOT is a converted dataset (a folder or URL holding ``manifest.parquet``), a folder or URL holding one
converted dataset per sub-folder (``datakit mix --root``), or one parquet file (a manifest or a mixture, as
``manifest``).
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

from datakit.format.manifest import EXCLUDED_FILE, FAILURES_FILE, MANIFEST_FILE
from datakit.store.core import Store, is_url, open_store, split_location

TABLES = {"manifest": MANIFEST_FILE, "failures": FAILURES_FILE, "excluded": EXCLUDED_FILE}
FORMATS = ("table", "csv", "json")


def _key(prefix: str, name: str) -> str:
    return f"{prefix}/{name}" if prefix else name


def find_datasets(store: Store) -> list[str]:
    """Key prefixes of the converted datasets: the root itself ("") when it holds a manifest, else every
    folder directly below it that does (sorted; the root's objects are listed once)."""
    if store.exists(MANIFEST_FILE):
        return [""]
    keys = store.list()
    return sorted(
        {k.rsplit("/", 1)[0] for k in keys if k.endswith("/" + MANIFEST_FILE) and k.count("/") == 1}
    )


def _read_table(store: Store, key: str):
    """One parquet object as an Arrow table, read through the store; a non-parquet one is one line."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = store.read_bytes(key)
    try:
        return pq.read_table(pa.BufferReader(data))
    except (pa.ArrowInvalid, OSError) as exc:
        raise ValueError(f"{store.join(key)}: not a parquet file ({len(data)} bytes: {exc})") from None


def load_tables(root: str) -> dict[str, Any]:
    """``manifest`` / ``failures`` / ``excluded`` Arrow tables of every dataset under ``root``."""
    import pyarrow as pa

    if str(root).endswith(".parquet"):
        store, key = split_location(root)
        return {"manifest": _read_table(store, key)}
    store = open_store(root)
    datasets = find_datasets(store)
    if not datasets:
        where = "under it" if is_url(root) else "in it or in its sub-folders"
        raise FileNotFoundError(
            f"{root}: no {MANIFEST_FILE} {where}; expected a converted dataset (`datakit convert --out`) or a "
            "folder holding one converted dataset per sub-folder"
        )
    parts: dict[str, list] = {view: [] for view in TABLES}
    for prefix in datasets:
        manifest = _read_table(store, _key(prefix, MANIFEST_FILE))
        folder = prefix.rsplit("/", 1)[-1] or store.url.rstrip("/").rsplit("/", 1)[-1]
        name = (manifest.schema.metadata or {}).get(b"dataset", folder.encode()).decode()
        parts["manifest"].append(_with_folder(manifest, folder))
        for view in ("failures", "excluded"):
            key = _key(prefix, TABLES[view])
            if not store.exists(key):
                continue  # an older conversion without failures / exclusions recorded
            table = _read_table(store, key)
            if "dataset" not in table.column_names:
                table = table.append_column("dataset", pa.array([name] * table.num_rows, pa.string()))
            parts[view].append(_with_folder(table, folder))
    return {v: pa.concat_tables(p, promote_options="permissive") for v, p in parts.items() if p}


def _with_folder(table: Any, folder: str) -> Any:
    """``folder``: the converted dataset's folder name, the name ``datakit mix`` and ``pointdit eval`` use (two
    conversions of one converter, e.g. ``procedural`` and ``procedural_eval``, share ``dataset``)."""
    import pyarrow as pa

    if "folder" in table.column_names:
        return table
    return table.append_column("folder", pa.array([folder] * table.num_rows, pa.string()))


def run_query(sql: str, root: str = ".") -> Any:
    """The query's result as an Arrow table (DuckDB over ``load_tables(root)``, no file or network access)."""
    import duckdb
    import pyarrow as pa

    tables = load_tables(root)
    con = duckdb.connect(":memory:")
    try:
        for view, table in tables.items():
            con.register(view, table)
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")  # the query cannot switch the access back on
        try:
            rel = con.sql(sql)  # None for a statement without a result (SET, CREATE VIEW)
            if rel is None:
                return pa.table({})
            to_arrow = getattr(rel, "to_arrow_table", None) or rel.fetch_arrow_table  # DuckDB >= 1.4 / older
            return to_arrow()
        except duckdb.Error as exc:
            msg = " ".join(str(exc).split())
            raise ValueError(f"query {sql!r}: {msg} (tables: {', '.join(tables)})") from None
    finally:
        con.close()


def _cell(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else str(value)
    if isinstance(value, bytes):
        return value.hex()
    return value


def format_result(table: Any, fmt: str = "table") -> str:
    """``table``: aligned columns and a row count; ``csv``: a header and one line per row; ``json``: a list of
    objects (NaN as null)."""
    rows = [[_cell(v) for v in r.values()] for r in table.to_pylist()]
    names = table.column_names
    if fmt == "json":
        return json.dumps([dict(zip(names, r)) for r in rows], default=str, indent=1)
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(names)
        writer.writerows(["" if v is None else v for v in r] for r in rows)
        return buf.getvalue().rstrip("\n")
    if fmt != "table":
        raise ValueError(f"--format={fmt!r}: expected one of {', '.join(FORMATS)}")
    text = [names] + [
        ["NULL" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v) for v in r] for r in rows
    ]
    widths = [max(len(r[i]) for r in text) for i in range(len(names))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in text]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(lines)
