"""Load: from manifests and mixtures to training batches -- the streaming loader and what it needs.

Owns ``stream`` (``PointMapStream`` and its DataLoader), ``batching`` (a batch of the loader's contract),
``row_index`` (a manifest's or mixture's loader columns as compact arrays, held in ``shared_arrays``: one
read-only mapping that DataLoader workers share), ``cached_shards`` (the reader
through a node-local shard cache), ``sequence`` (position -> row,
a pure function), ``prefetch`` (read-ahead), ``augment`` (the paper's augmentations: geometry and the
draws), ``windowed`` (a sample augmented straight from its fetched chunks, decoding only its window),
``area_resize`` (OpenCV's area downscale, bit for bit, compiled), ``photometric`` (the image-only ops, one sample's draws applied), ``mixture`` (mixture
specs and parquets) and ``samples`` (a manifest's samples read back one by one).
May import: ``datakit.format``, ``datakit.store`` and the shared top modules. Used through the ``datakit``
face by ``pointdit`` and the pipelines.
"""

from __future__ import annotations

from datakit.exports import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "PointMapStream": ("datakit.load.stream", "PointMapStream"),
    "AugmentConfig": ("datakit.load.augment", "AugmentConfig"),
    "PRESETS": ("datakit.load.augment", "PRESETS"),
    "DEFAULT_TRAIN_PRESET": ("datakit.load.augment", "DEFAULT_TRAIN_PRESET"),
    "MixtureSpec": ("datakit.load.mixture", "MixtureSpec"),
    "load_spec": ("datakit.load.mixture", "load_spec"),
    "build_mixture": ("datakit.load.mixture", "build_mixture"),
    "read_sample": ("datakit.load.samples", "read_sample"),
    "iter_samples": ("datakit.load.samples", "iter_samples"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
