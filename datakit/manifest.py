"""Parquet manifests: one row per stored sample, readable without opening any shard.

``manifest.parquet`` carries what a loader or a person needs (ids, shard location, size, intrinsics,
valid/sky fractions, depth percentiles, source path) and schema metadata naming the dataset, the converter
version and the manifest format. ``failures.parquet`` has one row per sample that could not be converted;
``excluded.parquet`` one row per sample the dataset itself excludes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datakit.schema import Sample
from datakit.shards import POINTS_DTYPE, StoredSample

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


def _atomic_write_table(table: pa.Table, path: Path) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)


def write_manifest(
    out: str | Path,
    rows: list[dict],
    dataset: str,
    converter_version: str,
    storage: dict[str, str] | None = None,
) -> Path:
    """``storage``: how the shards store samples (points_dtype, image_codec, shard_format_version)."""
    out = Path(out)
    meta = {
        b"dataset": dataset.encode(),
        b"converter_version": str(converter_version).encode(),
        b"manifest_format_version": MANIFEST_FORMAT_VERSION.encode(),
        b"points_dtype": POINTS_DTYPE.encode(),
    }
    meta.update({k.encode(): str(v).encode() for k, v in (storage or {}).items()})
    table = pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA).replace_schema_metadata(meta)
    path = out / MANIFEST_FILE
    _atomic_write_table(table, path)
    return path


def write_failures(out: str | Path, failures: list[dict]) -> Path:
    path = Path(out) / FAILURES_FILE
    _atomic_write_table(pa.Table.from_pylist(failures, schema=FAILURES_SCHEMA), path)
    return path


def write_excluded(out: str | Path, excluded: list[dict]) -> Path:
    path = Path(out) / EXCLUDED_FILE
    _atomic_write_table(pa.Table.from_pylist(excluded, schema=EXCLUDED_SCHEMA), path)
    return path


def _resolve(path: str | Path, default_file: str) -> str:
    p = str(path)
    if "://" not in p and Path(p).is_dir():
        return str(Path(p) / default_file)
    return p


def read_manifest(path: str | Path) -> pa.Table:
    """Read a manifest (or a mixture) parquet; ``path`` may be the file or its output directory."""
    p = _resolve(path, MANIFEST_FILE)
    if "://" not in p and not Path(p).exists():
        raise FileNotFoundError(f"no manifest at {p} (run `datakit convert` first)")
    return pq.read_table(p)


def manifest_metadata(path: str | Path) -> dict[str, str]:
    p = _resolve(path, MANIFEST_FILE)
    meta = pq.read_schema(p).metadata or {}
    return {k.decode(): v.decode() for k, v in meta.items()}


def read_failures(out: str | Path) -> list[dict]:
    p = Path(out) / FAILURES_FILE
    return pq.read_table(p).to_pylist() if p.exists() else []


def read_excluded(out: str | Path) -> list[dict]:
    p = Path(out) / EXCLUDED_FILE
    return pq.read_table(p).to_pylist() if p.exists() else []


def read_provenance(out: str | Path) -> dict:
    p = Path(out) / PROVENANCE_FILE
    return json.loads(p.read_text()) if p.exists() else {}
