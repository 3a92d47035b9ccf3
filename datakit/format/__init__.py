"""Format: what is stored -- zarr v3 shards, their format-2 codecs, and the parquet manifests that index them.

Owns ``shards`` (the writer and THE reader of shards), ``shard_direct`` (the reader's direct array path),
``shard_codecs`` (the point-map and image chunk codecs), ``array_passes`` (their exact fast array passes),
``kernels`` (the passes' compiled loops), ``fetched`` (one sample's checked chunks, decoded whole or by
window), ``window_decode`` (decode only what a resampled window keeps), ``manifest`` (manifest, failure and exclusion tables,
provenance, schema and metadata) and ``checksum`` (the page checksums and digest every parquet table
carries, checked on every read).
May import: ``datakit.schema`` and ``datakit.store``. Used by ``datakit.convert``, ``datakit.load`` and the
inspect / verify commands.
"""

from __future__ import annotations

from datakit.exports import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "ShardReader": ("datakit.format.shards", "ShardReader"),
    "ShardCache": ("datakit.format.shards", "ShardCache"),
    "write_shard": ("datakit.format.shards", "write_shard"),
    "StoredSample": ("datakit.format.shards", "StoredSample"),
    "sample_from_row": ("datakit.format.shards", "sample_from_row"),
    "encode_mask": ("datakit.format.shards", "encode_mask"),
    "decode_mask": ("datakit.format.shards", "decode_mask"),
    "SHARD_FORMAT_VERSION": ("datakit.format.shards", "SHARD_FORMAT_VERSION"),
    "read_manifest": ("datakit.format.manifest", "read_manifest"),
    "manifest_metadata": ("datakit.format.manifest", "manifest_metadata"),
    "resolve_manifest": ("datakit.format.manifest", "resolve_manifest"),
    "MANIFEST_FILE": ("datakit.format.manifest", "MANIFEST_FILE"),
    "register_zarr_codecs": ("datakit.format.shard_codecs", "register_zarr_codecs"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
