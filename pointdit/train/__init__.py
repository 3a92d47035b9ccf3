"""Train: from prepared shards to checkpoints, on one CPU or under torchrun on many GPUs.

Owns ``trainer`` (the loop, which only delegates), ``config`` (the dataclass tree and its YAML / ``--set``
loading), ``state`` (everything a checkpoint holds, saved and restored in one place), ``log`` (losses,
scalars, progress, prediction pictures), ``distributed`` (process groups, DDP / FSDP wrapping), ``ema`` (the
two averages), ``checkpoint`` (atomic writes, safe reads), ``batch`` (the receiving side of the loader's
batch contract), ``device_augment`` (the loader's photometric draws applied on the device), and the
sharded checkpoints: ``dcp`` (the train state as a DCP checkpoint, any world size),
``dcp_store`` (step directories on disk or s3://, the safe metadata reader), ``export`` (either format read as
one dict; consolidation into one ``.pt``) and ``saving`` (which format a run writes, resuming from either).
May import: ``pointdit.model``, ``pointdit.visualize`` and ``datakit`` (the face). Used by the command line,
evaluation and prediction (checkpoints, batches) and the pipelines.
"""

from __future__ import annotations

from datakit import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "train": ("pointdit.train.trainer", "train"),
    "load_config": ("pointdit.train.config", "load_config"),
    "TrainConfig": ("pointdit.train.config", "TrainConfig"),
    "load_checkpoint": ("pointdit.train.checkpoint", "load_checkpoint"),
    "latest_checkpoint": ("pointdit.train.checkpoint", "latest_checkpoint"),
    "read_checkpoint": ("pointdit.train.export", "read_checkpoint"),
    "export_checkpoint": ("pointdit.train.export", "export_checkpoint"),
    "to_device": ("pointdit.train.batch", "to_device"),
    "EMA": ("pointdit.train.ema", "EMA"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
