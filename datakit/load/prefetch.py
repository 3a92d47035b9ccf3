"""Read-ahead for the streaming loader: a worker reads its next batches' samples while it augments this one.

Why: from an object store one sample is three ranged GETs, each a network round trip (milliseconds), and a
worker that issues them one after another spends most of its time waiting. The rows of every future batch
are already known (the stream's positions are a pure function of the step), so a small thread pool in the
worker fetches them ahead: the chunks' bytes and their crc32c check (``ShardReader.fetch``), then the part of
decoding that no window changes (``FetchedSample.predecode``: the entropy stages, the image and the mask).
These release the GIL, so the threads overlap them with the worker's batch; what depends on the sample's
window (the points it keeps, the image's resampling) is done by the batch (``datakit.load.windowed``).

It changes nothing in what is read: ``get(row)`` returns exactly what ``read(row)`` returns (or raises what
it raised), so batches, skips and resume are identical with and without read-ahead. Rows fetched ahead but
never asked for (a resumed or finished stream) are dropped when the window moves on; the pool belongs to
one process (re-created after a fork, never pickled).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, TypeVar

T = TypeVar("T")


class ReadAhead(Generic[T]):
    """``schedule(items)`` starts reading rows in the background; ``get(row)`` returns a row (waiting if needed).

    ``items`` are ``(position, row)`` pairs: a position is scheduled once however often it is asked for, and
    a row drawn at two positions is read once and served twice. ``read`` must be thread-safe. At most
    ``window`` positions are remembered; rows scheduled longer ago are forgotten.
    """

    def __init__(self, read: Callable[[int], T], threads: int = 8, window: int = 256) -> None:
        if threads < 1 or window < 1:
            raise ValueError(f"threads and window must be >= 1, got {threads}, {window}")
        self.read, self.threads, self.window = read, threads, window
        self._pool: ThreadPoolExecutor | None = None
        self._pid = -1
        self._pending: OrderedDict[int, list] = OrderedDict()  # row -> [future, positions still to serve]
        self._positions: OrderedDict[int, int] = OrderedDict()  # scheduled position -> row
        self.hits = 0  # rows served from read-ahead (already read or in flight)
        self.misses = 0  # rows read on demand

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None or self._pid != os.getpid():
            # after a fork the parent's threads do not exist here: start afresh, forget the parent's futures
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="datakit-readahead")
            self._pid = os.getpid()
            self._pending.clear()
            self._positions.clear()
        return self._pool

    def schedule(self, items: Iterable[tuple[int, int]]) -> None:
        pool = self._executor()
        for position, row in items:
            position, row = int(position), int(row)
            if position in self._positions:
                continue
            self._positions[position] = row
            entry = self._pending.get(row)
            if entry is not None:
                entry[1] += 1
            else:
                self._pending[row] = [pool.submit(self.read, row), 1]
        while len(self._positions) > self.window:
            _, row = self._positions.popitem(last=False)
            entry = self._pending.get(row)
            if entry is not None:
                entry[1] -= 1
                if entry[1] <= 0:
                    del self._pending[row]
                    entry[0].cancel()

    def get(self, row: int) -> T:
        entry = self._pending.get(int(row)) if self._pid == os.getpid() else None
        if entry is None:
            self.misses += 1
            return self.read(int(row))
        fut: Future = entry[0]
        entry[1] -= 1
        if entry[1] <= 0:
            del self._pending[int(row)]
        self.hits += 1
        return fut.result()

    def close(self) -> None:
        if self._pool is not None and self._pid == os.getpid():
            for fut, _ in self._pending.values():
                fut.cancel()
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool, self._pending, self._positions = None, OrderedDict(), OrderedDict()

    def __getstate__(self) -> dict:
        return {"read": self.read, "threads": self.threads, "window": self.window}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["read"], state["threads"], state["window"])
