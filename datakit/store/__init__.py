"""Store: where bytes live -- a local directory or an ``s3://`` prefix behind one interface, and one writer per output.

Owns ``core`` (the ``Store`` interface, the local store, ``open_store``, the one atomic write and its
temporary-name scheme, publishing a shard's files), ``s3`` (the same interface over s3fs), ``s3_retry`` (its
timeouts and bounded retries, from the environment), ``keys`` (the error type and the rule that no key leaves
its root), ``lock`` (the writer lock on a conversion's output) and ``cache`` (a node-local cache of remote
objects that every process of a node shares).
May import: ``datakit.processes`` and ``datakit.fields`` (the environment's values), of datakit. Used by every
layer above it.
"""

from __future__ import annotations

from datakit.exports import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "Store": ("datakit.store.core", "Store"),
    "StoreError": ("datakit.store.keys", "StoreError"),
    "open_store": ("datakit.store.core", "open_store"),
    "split_location": ("datakit.store.core", "split_location"),
    "join_location": ("datakit.store.core", "join_location"),
    "is_url": ("datakit.store.keys", "is_url"),
    "check_key": ("datakit.store.keys", "check_key"),
    "atomic_write": ("datakit.store.core", "atomic_write"),
    "atomic_dir": ("datakit.store.core", "atomic_dir"),
    "temp_path": ("datakit.store.core", "temp_path"),
    "parse_temp_name": ("datakit.store.core", "parse_temp_name"),
    "publish_shard": ("datakit.store.core", "publish_shard"),
    "writer_lock": ("datakit.store.lock", "writer_lock"),
    "NodeCache": ("datakit.store.cache", "NodeCache"),
    "CachedStore": ("datakit.store.cache", "CachedStore"),
    "parse_byte_size": ("datakit.store.cache", "parse_byte_size"),
    "break_lock": ("datakit.store.lock", "break_lock"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
