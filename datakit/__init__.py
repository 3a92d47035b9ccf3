"""datakit: raw RGB-D datasets -> camera-space point maps in zarr shards -> parquet manifests -> streamed batches.

This module is the data side's one face: what the model side (``pointdit``) and the pipelines use is imported
from here (``from datakit import PointMapStream``), never from a submodule, so that the data side can move code
between its modules without breaking the other side (``tests/test_package_faces.py`` holds ``pointdit`` to it).

Every name is resolved on first use (module ``__getattr__``): ``import datakit`` costs no more than before
(no numpy, torch, zarr or OpenCV), and a DataLoader worker forked before the stream is touched has imported
nothing it does not need. The ``TYPE_CHECKING`` block names the same objects for type checkers and for the
import-graph test; ``_EXPORTS`` is what runs (a test keeps the two equal).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from datakit.exports import lazy_exports

__version__ = "0.1.0"

if TYPE_CHECKING:
    from datakit.cli import run_cli, show_defaults
    from datakit.exports import lazy_exports
    from datakit.fields import FieldError, Rule, build_dataclass, check_dataclass, checked, coerce_value
    from datakit.format.manifest import manifest_metadata, read_manifest, read_table_at
    from datakit.format.shards import ShardCache, ShardReader, decode_mask, encode_mask, sample_from_row
    from datakit.load.augment import DEFAULT_TRAIN_PRESET, PHOTO_COLUMNS, PRESETS, AugmentConfig
    from datakit.load.augment import augment as augment_sample
    from datakit.load.mixture import MixtureSpec, load_spec, read_parquet_schema
    from datakit.load.samples import iter_samples, read_sample
    from datakit.load.stream import PointMapStream
    from datakit.pictures import (
        colorize,
        depth_colormap,
        label_band,
        label_tile,
        put_text,
        save_png,
        text_size,
    )
    from datakit.processes import pid_alive
    from datakit.processes import start_time as process_start_time
    from datakit.schema import Sample
    from datakit.seeding import seed_sequence, seeded_rng, torch_seed
    from datakit.store.cache import parse_byte_size
    from datakit.store.core import Store, atomic_write, open_store, parse_temp_name, publish_shard, temp_path

# public name -> (module, attribute). ``augment_sample`` is ``datakit.load.augment.augment`` under a name of its own:
# importing the submodule ``datakit.load.augment`` binds that module to the package attribute ``augment``.
_EXPORTS: dict[str, tuple[str, str]] = {
    # the stream and its augmentation
    "PointMapStream": ("datakit.load.stream", "PointMapStream"),
    "AugmentConfig": ("datakit.load.augment", "AugmentConfig"),
    "PRESETS": ("datakit.load.augment", "PRESETS"),
    "DEFAULT_TRAIN_PRESET": ("datakit.load.augment", "DEFAULT_TRAIN_PRESET"),
    "PHOTO_COLUMNS": ("datakit.load.augment", "PHOTO_COLUMNS"),  # photometric draws shipped to the device
    "augment_sample": ("datakit.load.augment", "augment"),
    # datasets and mixtures
    "MixtureSpec": ("datakit.load.mixture", "MixtureSpec"),
    "load_spec": ("datakit.load.mixture", "load_spec"),
    "read_parquet_schema": ("datakit.load.mixture", "read_parquet_schema"),
    "read_manifest": ("datakit.format.manifest", "read_manifest"),
    "read_table_at": ("datakit.format.manifest", "read_table_at"),  # some columns of a parquet, checked
    "manifest_metadata": ("datakit.format.manifest", "manifest_metadata"),
    # samples and the one shard reader
    "Sample": ("datakit.schema", "Sample"),
    "read_sample": ("datakit.load.samples", "read_sample"),
    "iter_samples": ("datakit.load.samples", "iter_samples"),
    "ShardReader": ("datakit.format.shards", "ShardReader"),
    "ShardCache": ("datakit.format.shards", "ShardCache"),
    "sample_from_row": ("datakit.format.shards", "sample_from_row"),
    "encode_mask": ("datakit.format.shards", "encode_mask"),
    "decode_mask": ("datakit.format.shards", "decode_mask"),
    # where bytes live
    "Store": ("datakit.store.core", "Store"),
    "open_store": ("datakit.store.core", "open_store"),
    "pid_alive": ("datakit.processes", "pid_alive"),
    "process_start_time": ("datakit.processes", "start_time"),
    "publish_shard": ("datakit.store.core", "publish_shard"),
    "parse_byte_size": ("datakit.store.cache", "parse_byte_size"),
    # the one atomic write and its temporary-name scheme (.tmp-<pid>-<uuid>-<name>)
    "atomic_write": ("datakit.store.core", "atomic_write"),
    "temp_path": ("datakit.store.core", "temp_path"),
    "parse_temp_name": ("datakit.store.core", "parse_temp_name"),
    # pictures: the one colour map and text style
    "colorize": ("datakit.pictures", "colorize"),
    "depth_colormap": ("datakit.pictures", "depth_colormap"),
    "label_band": ("datakit.pictures", "label_band"),
    "label_tile": ("datakit.pictures", "label_tile"),
    "put_text": ("datakit.pictures", "put_text"),
    "text_size": ("datakit.pictures", "text_size"),
    "save_png": ("datakit.pictures", "save_png"),
    # the one derivation of reproducible random streams
    "seed_sequence": ("datakit.seeding", "seed_sequence"),
    "seeded_rng": ("datakit.seeding", "seeded_rng"),
    "torch_seed": ("datakit.seeding", "torch_seed"),
    # the one field coercer: a YAML value or CLI string -> the declared type, checked against its rule
    "Rule": ("datakit.fields", "Rule"),
    "checked": ("datakit.fields", "checked"),
    "FieldError": ("datakit.fields", "FieldError"),
    "coerce_value": ("datakit.fields", "coerce_value"),
    "build_dataclass": ("datakit.fields", "build_dataclass"),
    "check_dataclass": ("datakit.fields", "check_dataclass"),
    # the lazy face every layer package uses (pointdit's too)
    "lazy_exports": ("datakit.exports", "lazy_exports"),
    # the command line's error handling, shared by the `pointdit` command
    "run_cli": ("datakit.cli", "run_cli"),
    "show_defaults": ("datakit.cli", "show_defaults"),  # every option's help shows its default
}

__all__ = [  # the names of _EXPORTS (a test keeps them equal) and the version
    "AugmentConfig",
    "DEFAULT_TRAIN_PRESET",
    "FieldError",
    "MixtureSpec",
    "PHOTO_COLUMNS",
    "PRESETS",
    "PointMapStream",
    "Rule",
    "Sample",
    "ShardCache",
    "ShardReader",
    "Store",
    "atomic_write",
    "augment_sample",
    "build_dataclass",
    "check_dataclass",
    "checked",
    "coerce_value",
    "colorize",
    "decode_mask",
    "depth_colormap",
    "encode_mask",
    "iter_samples",
    "label_band",
    "label_tile",
    "lazy_exports",
    "load_spec",
    "manifest_metadata",
    "open_store",
    "parse_byte_size",
    "parse_temp_name",
    "pid_alive",
    "process_start_time",
    "publish_shard",
    "put_text",
    "read_manifest",
    "read_parquet_schema",
    "read_sample",
    "read_table_at",
    "run_cli",
    "sample_from_row",
    "save_png",
    "seed_sequence",
    "seeded_rng",
    "show_defaults",
    "temp_path",
    "text_size",
    "torch_seed",
    "__version__",
]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
