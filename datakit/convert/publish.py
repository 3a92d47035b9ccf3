"""Where a conversion's output goes: a local directory or an object-store prefix (``s3://bucket/prefix``).

An object store has no atomic rename, so a shard is published in three steps, the same order as locally:

1. the shard is written whole to a local temporary directory (``datakit.format.shards.write_shard``);
2. its objects are uploaded (``datakit.store.core.publish_shard``), and objects of an earlier, interrupted
   upload of the same shard that the new one does not have are deleted;
3. only then the conversion writes the shard's commit object, ``parts/<shard>.json`` (the part record that
   resume already relies on), and, after every shard, ``manifest.parquet`` last.

Readers find shards only through the manifest, so they never see a half-uploaded shard; a rerun skips every
shard whose commit object exists and re-uploads the rest (keys are deterministic, so the result is the same
objects a clean run writes). Each object is one PUT, which S3 makes visible whole or not at all.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

from datakit.format.shards import SHARDS_DIR, StoredSample, write_shard
from datakit.schema import Sample
from datakit.store.core import is_url, join_location, open_store, publish_shard


def out_location(out: str | os.PathLike) -> str | Path:
    """A URL stays a string (``Path`` would fold ``s3://`` into ``s3:/``); a local output is a ``Path``."""
    return str(out) if is_url(out) else Path(out)


def loc(out: str | os.PathLike, *parts: str) -> str | Path:
    """``out`` joined with relative parts, as a URL string or a local ``Path``."""
    if is_url(out):
        return join_location(out, "/".join(parts))
    return Path(out).joinpath(*parts)


def write_shard_at(
    out: str | os.PathLike, shard_name: str, samples: list[Sample], **kw: Any
) -> list[StoredSample]:
    """``write_shard`` to a local output, or write locally and upload to an object-store output."""
    if not is_url(out):
        return write_shard(out, shard_name, samples, **kw)
    store = open_store(out)
    prefix = f"{SHARDS_DIR}/{shard_name}.zarr"
    with tempfile.TemporaryDirectory(prefix="datakit-publish-") as tmp:
        stored = write_shard(tmp, shard_name, samples, **kw)
        keys = set(publish_shard(store, Path(tmp) / SHARDS_DIR / f"{shard_name}.zarr", prefix))
    for stale in store.list(prefix + "/"):  # leftovers of an interrupted upload of another layout
        if stale not in keys:
            store.delete(stale)
    return stored


__all__ = ["loc", "out_location", "write_shard_at"]
