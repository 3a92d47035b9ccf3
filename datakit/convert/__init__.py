"""Convert: the engine that turns a source dataset into shards and a manifest, in-process or as Ray tasks.

Owns ``engine`` (discover -> plan shards -> one task per shard -> manifest, failures, resume),
``ray_local`` (the loopback-only local Ray session and its watchdog), ``src_links`` (links out of
``--src`` refused unless asked for) and ``publish`` (where the output goes:
a directory or an object-store prefix).
May import: ``datakit.sources``, ``datakit.format``, ``datakit.store`` and the shared top modules. Used by the
command line only.
"""

from __future__ import annotations

from datakit.exports import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "ConvertConfig": ("datakit.convert.engine", "ConvertConfig"),
    "convert": ("datakit.convert.engine", "convert"),
    "plan_shards": ("datakit.convert.engine", "plan_shards"),
    "init_local": ("datakit.convert.ray_local", "init_local"),
    "shutdown_local": ("datakit.convert.ray_local", "shutdown_local"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
