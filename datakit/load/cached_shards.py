"""The stream's shard reader with a node-local cache in front of every remote dataset root.

``PointMapStream(cache_dir=...)`` reads through ``CachedShardCache`` instead of ``datakit.format.shards.ShardCache``:
the same one reader (``ShardReader``) per root, but a root on an object store is read through
``datakit.store.cache.CachedStore``, so every process of the node shares what any of them fetched. Local roots
are read as they are (caching a local disk on a local disk buys nothing).

Integrity stays where it is: the reader checks every chunk's and index's crc32c. When a read from a cached
root fails as damaged data (a checksum mismatch, an undecodable chunk or metadata: ``ValueError``), the
shard's cached entries are dropped (once per shard and process) and the sample is read once more, through a
fresh reader (the old one's open indexes may hold damaged bytes), so a damaged cache entry is refetched,
never trusted. A sample that fails again is damaged on the store itself and is skipped by the stream like
any other unreadable sample.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np

from datakit.format.fetched import FetchedSample
from datakit.format.shards import ShardCache, ShardReader
from datakit.store.cache import CachedStore, NodeCache
from datakit.store.core import check_key, is_url, open_store

T = TypeVar("T")


class CachedShardCache(ShardCache):
    """``ShardCache`` whose remote roots read through one ``NodeCache``."""

    def __init__(self, node: NodeCache, capacity: int = 64, direct: bool = True) -> None:
        super().__init__(capacity, direct)
        self.node = node
        self._stores: dict[str, CachedStore] = {}  # one per remote root: it remembers what was refetched

    def _new_reader(self, root: str) -> ShardReader:
        if not is_url(root):
            return ShardReader(root, direct=self.direct, capacity=self.capacity)
        store = self._stores.get(root)
        if store is None:
            store = self._stores[root] = CachedStore(open_store(root), self.node)
        return ShardReader(store, direct=self.direct, capacity=self.capacity)

    def read(
        self, root: str, shard: str, group: str, index: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._once_more_if_damaged(root, lambda r: r.read(shard, group, index), shard)

    def fetch(self, root: str, shard: str, group: str, index: int) -> FetchedSample:
        return self._once_more_if_damaged(root, lambda r: r.fetch(shard, group, index), shard)

    def _once_more_if_damaged(self, root: str, op: Callable[[ShardReader], T], shard: str) -> T:
        """``op(reader)``; if it fails as damaged data from a cached root, drop the shard's cached entries and
        run it once more through a fresh reader."""
        reader = self.reader(root)
        try:
            return op(reader)
        except ValueError:  # damaged bytes (ShardCorruptError, undecodable metadata); not a store error
            store = reader.store
            if not isinstance(store, CachedStore):
                raise
            store.refetch(f"{check_key(shard)}/")
            with self._lock:
                if self._readers.get(root) is reader:  # other threads may have replaced it already
                    self._readers[root] = self._new_reader(root)
            return op(self.reader(root))
