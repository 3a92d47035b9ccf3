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

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from datakit.augment import DEFAULT_TRAIN_PRESET, PRESETS, AugmentConfig
    from datakit.augment import augment as augment_sample
    from datakit.cli import run_cli
    from datakit.fields import FieldError, Rule, build_dataclass, check_dataclass, checked, coerce_value
    from datakit.manifest import manifest_metadata, read_manifest
    from datakit.mixture import MixtureSpec, load_spec, read_parquet_schema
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
    from datakit.samples import iter_samples, read_sample
    from datakit.schema import Sample
    from datakit.seeding import seed_sequence, seeded_rng, torch_seed
    from datakit.shards import ShardCache, ShardReader, decode_mask, encode_mask, sample_from_row
    from datakit.storage import Store, atomic_write, open_store, parse_temp_name, publish_shard, temp_path
    from datakit.stream import PointMapStream

# public name -> (module, attribute). ``augment_sample`` is ``datakit.augment.augment`` under a name of its own:
# importing the submodule ``datakit.augment`` binds that module to the package attribute ``augment``.
_EXPORTS: dict[str, tuple[str, str]] = {
    # the stream and its augmentation
    "PointMapStream": ("datakit.stream", "PointMapStream"),
    "AugmentConfig": ("datakit.augment", "AugmentConfig"),
    "PRESETS": ("datakit.augment", "PRESETS"),
    "DEFAULT_TRAIN_PRESET": ("datakit.augment", "DEFAULT_TRAIN_PRESET"),
    "augment_sample": ("datakit.augment", "augment"),
    # datasets and mixtures
    "MixtureSpec": ("datakit.mixture", "MixtureSpec"),
    "load_spec": ("datakit.mixture", "load_spec"),
    "read_parquet_schema": ("datakit.mixture", "read_parquet_schema"),
    "read_manifest": ("datakit.manifest", "read_manifest"),
    "manifest_metadata": ("datakit.manifest", "manifest_metadata"),
    # samples and the one shard reader
    "Sample": ("datakit.schema", "Sample"),
    "read_sample": ("datakit.samples", "read_sample"),
    "iter_samples": ("datakit.samples", "iter_samples"),
    "ShardReader": ("datakit.shards", "ShardReader"),
    "ShardCache": ("datakit.shards", "ShardCache"),
    "sample_from_row": ("datakit.shards", "sample_from_row"),
    "encode_mask": ("datakit.shards", "encode_mask"),
    "decode_mask": ("datakit.shards", "decode_mask"),
    # where bytes live
    "Store": ("datakit.storage", "Store"),
    "open_store": ("datakit.storage", "open_store"),
    "pid_alive": ("datakit.processes", "pid_alive"),
    "process_start_time": ("datakit.processes", "start_time"),
    "publish_shard": ("datakit.storage", "publish_shard"),
    # the one atomic write and its temporary-name scheme (.tmp-<pid>-<uuid>-<name>)
    "atomic_write": ("datakit.storage", "atomic_write"),
    "temp_path": ("datakit.storage", "temp_path"),
    "parse_temp_name": ("datakit.storage", "parse_temp_name"),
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
    # the command line's error handling, shared by the `pointdit` command
    "run_cli": ("datakit.cli", "run_cli"),
}

__all__ = [  # the names of _EXPORTS (a test keeps them equal) and the version
    "AugmentConfig",
    "DEFAULT_TRAIN_PRESET",
    "FieldError",
    "MixtureSpec",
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
    "load_spec",
    "manifest_metadata",
    "open_store",
    "parse_temp_name",
    "pid_alive",
    "process_start_time",
    "publish_shard",
    "put_text",
    "read_manifest",
    "read_parquet_schema",
    "read_sample",
    "run_cli",
    "sample_from_row",
    "save_png",
    "seed_sequence",
    "seeded_rng",
    "temp_path",
    "text_size",
    "torch_seed",
    "__version__",
]


def __getattr__(name: str) -> Any:
    try:
        module, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'datakit' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # resolved once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
