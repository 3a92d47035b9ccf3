"""The stream's sequence: global position -> manifest row, a pure function of (rows, seed, mode, position).

The stream (``datakit.load.stream``) is a sequence of *global positions* g = 0, 1, 2, ... Each position names one
manifest row:

* a mixture of two or more datasets (mode ``draws``): weighted draws with replacement. Positions come in blocks
  of ``DRAW_BLOCK``; block k's generator is seeded with (seed, k); each draw picks dataset d with probability
  w_d and then one of its N_d rows uniformly, so a row of d has probability w_d / N_d (appendix A.1);
* one dataset (a manifest, or a mixture with a single component; mode ``epochs``): epoch permutations; epoch
  e = g // N is a permutation seeded with (seed, e), so every sample is seen once per epoch;
* evaluation (mode ``sequential``): every row once, in manifest order (g = row, or the g-th of the selected
  rows), then the stream ends.

Why a pure function: any worker of any rank computes any position's row without talking to the others, and a
resumed run recomputes exactly the rows an uninterrupted one would have read. A row that cannot be read is
replaced by ``Sequence.substitute``, itself a pure function of (seed, position, attempt), so damaged data keeps
the sequence reproducible. Every generator is derived by ``datakit.seeding`` from the seed and a tag naming its
purpose. ``SEQUENCE_VERSION`` names this function: a saved stream position is only valid under the version it
was counted in (it is part of the source fingerprint, ``datakit.load.row_index.RowIndex.fingerprint``).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Protocol

import numpy as np

from datakit.seeding import seeded_rng

SEQUENCE_VERSION = 1  # bump when the position -> row function changes (it invalidates resume)
DRAW_BLOCK = 4096
# integer keys are SeedSequence words as they are (datakit.seeding): the sequence of SEQUENCE_VERSION 1
_TAG_DRAW, _TAG_EPOCH, _TAG_SUBSTITUTE = 0xD7A3, 0xE90C, 0x5B57


class SequenceRows(Protocol):
    """What the sequence reads of a ``datakit.load.row_index.RowIndex``: the rows of each component and its weight.

    A protocol rather than the class itself, so that the row index can name this module's version in its
    fingerprint without an import cycle, and a test can hand the sequence a few rows of its own."""

    comp_code: np.ndarray  # component of each row
    comp_rows: list[np.ndarray]  # row numbers of each component (views into ``order``)
    order: np.ndarray  # all row numbers grouped by component
    weights: np.ndarray  # per component, sums to 1

    def __len__(self) -> int: ...


class Sequence:
    """Global position -> row, a pure function of (rows, seed, mode, position)."""

    def __init__(self, rows: SequenceRows, seed: int, mode: str, subset: np.ndarray | None = None) -> None:
        if mode not in ("draws", "epochs", "sequential"):
            raise ValueError(f"unknown sequence mode {mode!r}")
        self.rows, self.seed, self.mode = rows, int(seed), mode
        self.subset = subset  # sequential only: position g is row subset[g] (None: row g)
        self._blocks: OrderedDict[int, np.ndarray] = OrderedDict()
        self._counts = np.array([len(r) for r in rows.comp_rows])
        self._offsets = np.concatenate([[0], np.cumsum(self._counts)[:-1]])
        self._flat = rows.order
        # draw blocks are small; an epoch permutation has one entry per row, so keep at most two of them
        self._keep = 4 if mode == "draws" else 2

    @property
    def length(self) -> int | None:
        """Number of positions (None: endless)."""
        if self.mode != "sequential":
            return None
        return len(self.rows) if self.subset is None else len(self.subset)

    def _block(self, k: int) -> np.ndarray:
        b = self._blocks.get(k)
        if b is not None:
            return b
        if self.mode == "draws":
            rng = seeded_rng(self.seed, _TAG_DRAW, SEQUENCE_VERSION, k)
            comp = rng.choice(len(self._counts), size=DRAW_BLOCK, p=self.rows.weights)
            local = rng.integers(0, self._counts[comp])
            b = self._flat[self._offsets[comp] + local]
        else:  # epochs: block k is epoch k's permutation
            rng = seeded_rng(self.seed, _TAG_EPOCH, SEQUENCE_VERSION, k)
            n = len(self.rows)
            b = rng.permutation(n).astype(np.int32 if n < 2**31 else np.int64)
        self._blocks[k] = b
        while len(self._blocks) > self._keep:
            self._blocks.popitem(last=False)
        return b

    def rows_at(self, start: int, count: int) -> np.ndarray:
        """Row numbers of positions [start, start + count)."""
        g = np.arange(start, start + count, dtype=np.int64)
        if self.mode == "sequential":
            return g if self.subset is None else self.subset[g]
        size = DRAW_BLOCK if self.mode == "draws" else len(self.rows)
        out = np.empty(count, np.int64)
        blocks = g // size
        for k in np.unique(blocks):
            sel = blocks == k
            out[sel] = self._block(int(k))[g[sel] - k * size]
        return out

    def substitute(self, position: int, row: int, attempt: int) -> int:
        """A deterministic replacement for an unreadable row: uniform within the same component."""
        comp_rows = self.rows.comp_rows[int(self.rows.comp_code[row])]
        rng = seeded_rng(self.seed, _TAG_SUBSTITUTE, position, attempt)
        return int(comp_rows[int(rng.integers(0, len(comp_rows)))])


__all__ = ["DRAW_BLOCK", "SEQUENCE_VERSION", "Sequence", "SequenceRows"]
