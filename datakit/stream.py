"""The streaming loader: a torch ``IterableDataset`` of augmented S x S batches over a mixture or one manifest.

Sequence. The stream is a sequence of *global positions* g = 0, 1, 2, ... Each position names one manifest
row, as a pure function of (source, seed, g):

* a mixture of two or more datasets: weighted draws with replacement. Positions come in blocks of
  ``DRAW_BLOCK``; block k's generator is seeded with (seed, k); each draw picks dataset d with probability
  w_d and then one of its N_d rows uniformly, so a row of d has probability w_d / N_d (appendix A.1);
* one dataset (a manifest, or a mixture with a single component): epoch permutations; epoch e = g // N is a
  permutation seeded with (seed, e), so every sample is seen once per epoch;
* evaluation (``train=False``): every row once, in manifest order (g = row), then the stream ends.

Batches. Global batch t holds positions [t * B, (t + 1) * B) (B = ``batch_size`` per rank). Rank r takes the
global batches t = s * world_size + r, s = 0, 1, 2, ... (its *per-rank batch* s), so ranks are disjoint and
all ranks have the same number of batches (training streams are endless; ``steps`` caps them). Inside one
rank, with W DataLoader workers and a resumed start step s0, per-rank batch s is made by worker
(s - s0) % W. DataLoader asks its workers for batches round-robin starting at worker 0, so the batches come
out of ``DataLoader(stream, batch_size=None, num_workers=W)`` in the order s0, s0 + 1, ... for any W: the
stream out of the loader is identical for 0, 1 or 3 workers. As the global batch t depends only on
(s, r, world_size), the same global batch size B * world_size gives the same samples at each step whatever
the split into ranks.

Augmentation randomness of the draw at position g comes from ``sample_rng(seed, g, id)``: independent of the
worker count, and distinct for two draws of the same sample. Every generator here is derived by
``datakit.seeding`` from the seed and keys naming its purpose.

Resume. ``state_dict()`` holds ``step`` (per-rank batches consumed), the seed and a fingerprint of the
source; ``load_state_dict(sd)`` before creating the DataLoader iterator makes the next batch exactly the
one an uninterrupted run would have produced. The stream object in the trainer's process only learns what
was consumed when told: ``for batch in stream.loader(num_workers=W)`` does it, or call
``stream.observe(batch)`` per batch when driving a ``DataLoader`` yourself (with ``num_workers=0`` the
stream counts by itself).

Failures. A sample that fails to read (corrupt chunk, missing shard, wrong size) is skipped, logged once
with its id, counted, and replaced by a deterministic substitute (a uniform draw from the same dataset
seeded with (seed, g, attempt)), so batches stay full and the sequence stays a pure function of the data.
``batch["skipped"]`` is the producing worker's cumulative count, ``stream.skipped`` the rank's total (as far
as observed). ``datakit verify`` is where corruption fails loudly.

Epochs. ``epoch_size`` is the mixture spec's ``epoch_size`` if set, else the total number of rows (sum of
N_d); ``steps_per_epoch = epoch_size // (batch_size * world_size)`` is what a trainer converts epochs with.
For a single dataset an epoch of steps is (up to the remainder) one permutation.

Batch contract (what crosses the DataLoader's process boundary): ``image`` (B,3,S,S) **uint8** RGB 0..255;
``points`` (B,3,S,S) camera-space metres (OpenCV axes; invalid and sky pixels 0) in **float16**, or float32
when any sample of the batch is stored as float32 (a shard group beyond float16's range, or a converter's
float32 option) -- in both cases exactly the stored values, never rounded; ``valid`` / ``sky`` (B,S,S) bool;
``id`` / ``dataset`` list[str], ``step`` (per-rank batch index), ``skipped`` (the producing process's
cumulative skip count), ``worker``, ``pid``. That is 11 bytes a pixel instead of 26 with float32 image and
points, and a DataLoader worker allocates each batch in shared memory, so only a handle is sent (points stay
float16 on the worker: widening there would double their bytes for nothing). The trainer widens on its device with ``pointdit.batch.to_device`` (pinned, non-blocking copies;
image / 255 -> float32 in [0,1], points -> float32). In evaluation the last batch of a rank may be short,
and ranks may differ by one batch.

Reading. Shards are opened lazily inside each worker process (re-opened after a fork, never in
``__init__``) by ``datakit.shards``' one reader (``ShardCache``: a ``ShardReader`` per dataset root; one
ranged read, a checksum and one decode per array). A checksum mismatch or non-finite points raise there,
so such a sample is skipped like any other unreadable one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datakit.augment import DEFAULT_TRAIN_PRESET, AugmentConfig, augment_into, sample_rng
from datakit.prefetch import ReadAhead
from datakit.seeding import seeded_rng
from datakit.shards import MASK_SKY, MASK_VALID, DirectArray, ShardCache  # noqa: F401 - re-exported

log = logging.getLogger("datakit.stream")

SEQUENCE_VERSION = 1  # bump when the position -> row function changes (it invalidates resume)
DRAW_BLOCK = 4096
_TAG_DRAW, _TAG_EPOCH, _TAG_SUBSTITUTE = 0xD7A3, 0xE90C, 0x5B57
_POINT_DTYPES = (np.dtype("float16"), np.dtype("float32"))  # what the batch contract carries, as stored


# --- the row index --------------------------------------------------------------------------------------------


def _encode(column: pa.ChunkedArray) -> tuple[np.ndarray, list[str]]:
    enc = pc.dictionary_encode(column).combine_chunks()
    return enc.indices.to_numpy(zero_copy_only=False).astype(np.int32), enc.dictionary.to_pylist()


@dataclass
class RowIndex:
    """The columns of a manifest or mixture a loader needs, as compact arrays (fork-friendly, no Python rows)."""

    path: str
    ids: pa.Array
    root_code: np.ndarray
    roots: list[str]
    shard_code: np.ndarray
    shards: list[str]
    group_code: np.ndarray
    groups: list[str]
    index: np.ndarray
    height: np.ndarray
    width: np.ndarray
    comp_code: np.ndarray  # component (dataset) of each row
    comps: list[str]
    comp_rows: list[np.ndarray]  # row numbers of each component (views into ``order``)
    order: np.ndarray  # all row numbers grouped by component, in manifest order within each
    weights: np.ndarray  # per component, sums to 1
    is_mixture: bool
    epoch_size: int

    def __len__(self) -> int:
        return len(self.index)

    @property
    def fingerprint(self) -> str:
        """Identifies the source for resume checks: sizes, weights and end ids."""
        n = len(self)
        key = {
            "v": SEQUENCE_VERSION,
            "rows": n,
            "comps": self.comps,
            "counts": [len(r) for r in self.comp_rows],
            "weights": [round(float(w), 12) for w in self.weights],
            "ends": [self.ids[0].as_py(), self.ids[n - 1].as_py()] if n else [],
        }
        return hashlib.sha1(json.dumps(key).encode()).hexdigest()[:16]

    def sample_id(self, row: int) -> str:
        return self.ids[row].as_py()


def load_rows(source: str | Path) -> RowIndex:
    """Read a mixture parquet, a manifest parquet or a conversion output directory into a ``RowIndex``."""
    from datakit.manifest import read_table_at, resolve_manifest

    p = resolve_manifest(source)  # a file, a conversion's directory, or a URL (s3://.../manifest.parquet)
    if "://" not in p and not Path(p).exists():
        raise FileNotFoundError(f"no manifest or mixture at {p}")
    from datakit.mixture import read_parquet_schema

    schema = read_parquet_schema(p)  # a non-parquet file is described, not "Parquet file size is 5 bytes"
    names = set(schema.names)
    need = {"id", "shard", "group", "index", "height", "width", "dataset"}
    if not need <= names:
        raise ValueError(f"{p}: not a manifest or mixture (lacks columns {sorted(need - names)})")
    is_mixture = "weight" in names
    cols = sorted(need | ({"root", "component", "weight"} if is_mixture else set()))
    table = read_table_at(p, columns=cols)
    n = table.num_rows
    if n == 0:
        raise ValueError(f"{p}: has no rows")
    if is_mixture:
        from datakit.mixture import resolve_root

        root_code, roots = _encode(table.column("root"))
        roots = [resolve_root(r, p) for r in roots]  # relative roots: against the mixture's location
        comp_code, comps = _encode(table.column("component"))
        wcol = table.column("weight").to_numpy()
        weights = np.zeros(len(comps))
        first = np.unique(comp_code, return_index=True)[1]
        weights[comp_code[first]] = wcol[first]
        from datakit.mixture import mixture_metadata

        epoch = int(mixture_metadata(p).get("epoch_size") or n)
    else:
        root = p.rsplit("/", 1)[0] if "://" in p else str(Path(p).resolve().parent)
        root_code, roots = np.zeros(n, np.int32), [root]
        comp_code, comps = _encode(table.column("dataset"))
        weights = np.bincount(comp_code, minlength=len(comps)) / n  # one manifest: uniform over its rows
        epoch = n
    if abs(weights.sum() - 1.0) > 1e-6 or np.any(weights <= 0):
        raise ValueError(f"{p}: component weights {weights.tolist()} do not form a distribution")
    order = np.argsort(comp_code, kind="stable")
    counts = np.bincount(comp_code, minlength=len(comps))
    comp_rows = np.split(order, np.cumsum(counts)[:-1])  # views into ``order``
    shard_code, shards = _encode(table.column("shard"))
    group_code, groups = _encode(table.column("group"))
    return RowIndex(
        path=p,
        ids=table.column("id").combine_chunks(),
        root_code=root_code,
        roots=roots,
        shard_code=shard_code,
        shards=shards,
        group_code=group_code,
        groups=groups,
        index=table.column("index").to_numpy().astype(np.int32),
        height=table.column("height").to_numpy().astype(np.int32),
        width=table.column("width").to_numpy().astype(np.int32),
        comp_code=comp_code,
        comps=comps,
        comp_rows=comp_rows,
        order=order,
        weights=weights,
        is_mixture=is_mixture,
        epoch_size=epoch,
    )


# --- the sequence ---------------------------------------------------------------------------------------------


def _rng(seed: int, tag: int, *words: int) -> np.random.Generator:
    # integer keys are SeedSequence words as they are (datakit.seeding): the sequence of SEQUENCE_VERSION 1
    return seeded_rng(seed, tag, *words)


class Sequence:
    """Global position -> row, a pure function of (rows, seed, mode, position)."""

    def __init__(self, rows: RowIndex, seed: int, mode: str, subset: np.ndarray | None = None) -> None:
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
            rng = _rng(self.seed, _TAG_DRAW, SEQUENCE_VERSION, k)
            comp = rng.choice(len(self._counts), size=DRAW_BLOCK, p=self.rows.weights)
            local = rng.integers(0, self._counts[comp])
            b = self._flat[self._offsets[comp] + local]
        else:  # epochs: block k is epoch k's permutation
            rng = _rng(self.seed, _TAG_EPOCH, SEQUENCE_VERSION, k)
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
        rng = _rng(self.seed, _TAG_SUBSTITUTE, position, attempt)
        return int(comp_rows[int(rng.integers(0, len(comp_rows)))])


# --- reading shards: datakit.shards is the one reader (DirectArray / ShardCache re-exported here) ---------


# --- the stream -----------------------------------------------------------------------------------------------


class PointMapStream(IterableDataset):
    """Batches of the contract in the module docstring: ``image`` (B,3,S,S) uint8, ``points`` (B,3,S,S) float16
    (float32 when a sample is stored so) camera-space metres, ``valid`` / ``sky`` (B,S,S) bool, ``id`` /
    ``dataset`` list[str], plus ``step``, ``skipped``, ``worker`` and ``pid``. ``pointdit.batch.to_device``
    turns one into float32 tensors on the trainer's device.

    ``source``: a mixture parquet (``datakit mix``), a manifest parquet or a conversion output directory.
    ``augment``: an ``AugmentConfig``, a preset name (``datakit.augment.PRESETS``) or None (training:
    ``DEFAULT_TRAIN_PRESET``, stage2, which at S = 256 on 320x240 SceneNet is exactly stage 1); ignored in evaluation
    (``train=False``: shorter side to S, centre crop, every row once in order; the last batch may be short).
    ``rows``: evaluation only, the manifest rows to read, in this order (default: every row).
    ``steps``: stop after this many per-rank batches (None: endless when training).
    ``epoch_size``: samples per epoch, overriding the mixture spec's (default: the total number of rows).
    """

    # Inside DataLoader workers, batches are allocated in shared memory (only a handle crosses the process
    # boundary); False lets torch copy them there at send time (the benchmark's reference).
    share_batches: bool = True

    def __init__(
        self,
        source: str | Path,
        resolution: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        train: bool = True,
        augment: AugmentConfig | str | None = None,
        *,
        batch_size: int = 8,
        steps: int | None = None,
        epoch_size: int | None = None,
        max_retries: int = 16,
        shard_cache: int | None = None,
        prefetch: int | None = None,
        rows: list[int] | np.ndarray | None = None,
    ) -> None:
        super().__init__()
        if resolution <= 0 or batch_size <= 0:
            raise ValueError(f"resolution and batch_size must be positive, got {resolution}, {batch_size}")
        if world_size <= 0 or not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, world_size={world_size})")
        self.source = str(source)
        self.resolution = int(resolution)
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.train = bool(train)
        self.batch_size = int(batch_size)
        self.steps = steps
        self.max_retries = max_retries
        self._ahead: ReadAhead | None = None
        if not self.train:
            self.augment = AugmentConfig.preset("none")
        elif augment is None or isinstance(augment, str):
            self.augment = AugmentConfig.preset(augment or DEFAULT_TRAIN_PRESET)
        else:
            self.augment = augment
        self.rows = load_rows(self.source)
        remote = any("://" in root for root in self.rows.roots)  # shards on an object store
        # open shard groups kept per process: locally each holds file descriptors (64); on an object store
        # only its small indexes, and reopening one costs round trips (4096)
        self.shard_cache = int(shard_cache) if shard_cache is not None else (4096 if remote else 64)
        # batches read ahead per worker (datakit.prefetch); default: 2 from an object store, 0 from local disk
        self.prefetch = int(prefetch) if prefetch is not None else (2 if remote else 0)
        self.eval_rows = None if rows is None else np.asarray(rows, np.int64).reshape(-1)
        if self.eval_rows is not None:
            bad = self.eval_rows[(self.eval_rows < 0) | (self.eval_rows >= len(self.rows))]
            if self.train or bad.size:
                raise ValueError(
                    f"{self.source}: rows= selects evaluation rows (train=False) in [0, {len(self.rows)}); "
                    f"got train={self.train}, rows out of range {bad[:5].tolist()}"
                )
        if epoch_size is not None:
            if epoch_size <= 0:
                raise ValueError(f"epoch_size must be positive, got {epoch_size}")
            self.rows.epoch_size = int(epoch_size)
        if not self.train:
            self.mode = "sequential"
        elif len(self.rows.comps) > 1:
            self.mode = "draws"
        else:
            self.mode = "epochs"
        self._step = 0
        # skip counts: restored from a checkpoint, plus the latest cumulative count seen from each producing
        # process (key: (pid, worker id)); this process's own count while it iterates in-process
        self._skipped_base = 0
        self._observed: dict[tuple[int, int], int] = {}
        self._pid = os.getpid()
        self._local_skipped = 0
        self._cache: ShardCache | None = None
        self._bad_rows: set[int] = set()
        self._sequence: Sequence | None = None

    # -- sizes -------------------------------------------------------------------------------------------------

    @property
    def global_batch(self) -> int:
        return self.batch_size * self.world_size

    @property
    def epoch_size(self) -> int:
        """Samples per epoch: the ``epoch_size`` argument, else the mixture spec's, else the number of rows."""
        return self.rows.epoch_size

    @property
    def steps_per_epoch(self) -> int:
        """Per-rank batches (= optimiser steps) per epoch: epoch_size // global batch (at least 1)."""
        return max(1, self.epoch_size // self.global_batch)

    def num_batches(self) -> int | None:
        """Per-rank batches in total (evaluation, or ``steps``); None when endless."""
        if self.train:
            return self.steps
        total = -(-self.sequence().length // self.batch_size)
        n = len(range(self.rank, total, self.world_size))
        return n if self.steps is None else min(n, self.steps)

    def __len__(self) -> int:
        n = self.num_batches()
        if n is None:
            raise TypeError("an endless training stream has no length (pass steps=...)")
        return n

    # -- state -------------------------------------------------------------------------------------------------

    @property
    def skipped(self) -> int:
        """Unreadable samples skipped by this rank so far (restored count plus what its workers reported)."""
        return self._skipped_base + sum(self._observed.values())

    def state_dict(self, step: int | None = None) -> dict[str, Any]:
        """The position: ``step`` = per-rank batches consumed (as observed, or as the trainer says)."""
        step = self._step if step is None else int(step)
        return {
            "step": step,
            "seed": self.seed,
            "batch_size": self.batch_size,
            "world_size": self.world_size,
            "rank": self.rank,
            "train": self.train,
            "mode": self.mode,
            "fingerprint": self.rows.fingerprint,
            "sequence_version": SEQUENCE_VERSION,
            "skipped": self.skipped,
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Continue where ``sd`` left off (call before creating the DataLoader iterator)."""
        if sd.get("fingerprint") not in (None, self.rows.fingerprint):
            raise ValueError(
                f"stream state is for another source (fingerprint {sd['fingerprint']}, this {self.source} "
                f"has {self.rows.fingerprint}): resuming would not reproduce the run"
            )
        if sd.get("sequence_version", SEQUENCE_VERSION) != SEQUENCE_VERSION:
            raise ValueError(
                f"stream state has sequence version {sd['sequence_version']}, code has {SEQUENCE_VERSION}"
            )
        self.seed = int(sd.get("seed", self.seed))
        self._sequence = None
        # the position in global samples, from the step and the batch geometry it was counted in
        then = int(sd.get("batch_size", self.batch_size)) * int(sd.get("world_size", self.world_size))
        samples = int(sd["step"]) * then
        if samples % self.global_batch:
            raise ValueError(
                f"stream state consumed {samples} samples, not a multiple of this run's global batch "
                f"{self.global_batch} ({self.batch_size} x {self.world_size} ranks)"
            )
        self._step = samples // self.global_batch
        self._skipped_base = int(sd.get("skipped", 0))
        self._observed = {}
        self._local_skipped = 0

    def observe(self, batch: dict[str, Any]) -> None:
        """Record in this (the trainer's) process that ``batch`` was consumed: position and skip count."""
        self._step = int(batch["step"]) + 1
        self._observed[(int(batch.get("pid", 0)), int(batch.get("worker", 0)))] = int(batch.get("skipped", 0))

    def loader(self, num_workers: int = 0, **kwargs: Any) -> StreamLoader:
        """A DataLoader over this stream that keeps ``state_dict()`` and ``skipped`` up to date."""
        return StreamLoader(self, num_workers=num_workers, **kwargs)

    def __getstate__(self) -> dict[str, Any]:
        # spawned workers get the index and the position, never open files or caches
        state = dict(self.__dict__)
        state["_cache"], state["_sequence"], state["_ahead"] = None, None, None
        return state

    # -- iteration ---------------------------------------------------------------------------------------------

    def _reader(self) -> ShardCache:
        """This process's shard cache; a forked or spawned worker starts its own cache and skip count."""
        if self._cache is None or self._pid != os.getpid():
            if self._pid != os.getpid():
                self._pid, self._local_skipped, self._bad_rows = os.getpid(), 0, set()
            self._cache = ShardCache(self.shard_cache)
        return self._cache

    def sequence(self) -> Sequence:
        if self._sequence is None or self._sequence.seed != self.seed:
            self._sequence = Sequence(self.rows, self.seed, self.mode, self.eval_rows)
        return self._sequence

    def batch_positions(self, step: int) -> tuple[int, int]:
        """(first global position, count) of per-rank batch ``step``."""
        start = (step * self.world_size + self.rank) * self.batch_size
        n = self.batch_size
        if self.mode == "sequential":
            n = max(0, min(n, self.sequence().length - start))
        return start, n

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        wid, nworkers = (info.id, info.num_workers) if info is not None else (0, 1)
        self._reader()
        end = self.num_batches()
        if not self.train and end is not None and self._step >= end:
            self._step = 0  # a finished evaluation pass starts over when iterated again
        s = self._step + wid
        while end is None or s < end:
            self._schedule_ahead(s, nworkers, end)
            batch = self.make_batch(s, worker=wid)
            if info is None:
                self.observe(batch)
            yield batch
            s += nworkers

    def read_row(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stored arrays of one row, checked against the manifest's size."""
        r = self.rows
        ahead = self._ahead if self.prefetch else None
        image, points, mask = ahead.get(row) if ahead is not None else self._read_stored(row)
        h, w = int(r.height[row]), int(r.width[row])
        if image.shape != (h, w, 3) or points.shape != (h, w, 3) or mask.shape != (h, w):
            raise ValueError(
                f"stored shapes {image.shape} {points.shape} {mask.shape}, manifest says {h}x{w}"
            )
        if image.dtype != np.uint8 or mask.dtype != np.uint8 or points.dtype not in _POINT_DTYPES:
            raise ValueError(
                f"stored dtypes image {image.dtype}, points {points.dtype}, mask {mask.dtype}; the batch "
                "contract takes uint8 image and mask and float16 or float32 points"
            )
        return image, points, mask

    def _read_stored(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = self.rows
        return self._reader().read(
            r.roots[r.root_code[row]], r.shards[r.shard_code[row]], r.groups[r.group_code[row]], int(r.index[row])
        )

    def _schedule_ahead(self, step: int, stride: int, end: int | None) -> None:
        """Start reading the rows of this worker's batches ``step`` .. ``step + prefetch * stride``."""
        if not self.prefetch:
            return
        if self._ahead is None or self._ahead._pid not in (-1, os.getpid()):
            window = max(256, 4 * (self.prefetch + 1) * self.batch_size)
            self._ahead = ReadAhead(self._read_stored, threads=min(16, 2 * self.batch_size), window=window)
        seq = self.sequence()
        for k in range(self.prefetch + 1):
            t = step + k * stride
            if end is not None and t >= end:
                break
            start, n = self.batch_positions(t)
            self._ahead.schedule(zip(range(start, start + n), seq.rows_at(start, n).tolist()))

    def _read_or_substitute(self, position: int, row: int) -> tuple[int, tuple]:
        seq = self.sequence()
        for attempt in range(self.max_retries + 1):
            if row not in self._bad_rows:
                try:
                    return row, self.read_row(row)
                except Exception as exc:  # noqa: BLE001 - any read failure is a skip, by design
                    self._bad_rows.add(row)
                    r = self.rows
                    log.warning(
                        "skipping unreadable sample %s (%s %s[%s][%d]): %s: %s",
                        r.sample_id(row),
                        r.roots[r.root_code[row]],
                        r.shards[r.shard_code[row]],
                        r.groups[r.group_code[row]],
                        int(r.index[row]),
                        type(exc).__name__,
                        exc,
                    )
            self._local_skipped += 1
            if self.mode == "sequential":
                raise _Unreadable(row)
            row = seq.substitute(position, row, attempt)
        raise RuntimeError(
            f"{self.source}: {self.max_retries + 1} unreadable samples in a row at position {position}; "
            "the data is badly damaged (run `datakit verify`)"
        )

    def make_batch(self, step: int, worker: int = 0) -> dict[str, Any]:
        """Per-rank batch ``step``, a pure function of (source, seed, rank, world size, step)."""
        start, n = self.batch_positions(step)
        rows = self.sequence().rows_at(start, n)
        size = self.resolution
        # written per sample straight into the contract's layout (uint8 image, points as stored): no conversion
        # pass and no batch-sized temporaries on the worker; pointdit.batch.to_device widens on the device
        shared = self.share_batches and get_worker_info() is not None
        image_t = _batch_tensor((n, 3, size, size), torch.uint8, shared)
        points_t = _batch_tensor((n, 3, size, size), torch.float16, shared)
        msk = np.empty((n, size, size), np.uint8)
        ids, datasets = [], []
        keep = np.ones(n, bool)
        cfg = self.augment
        for j, row in enumerate(rows):
            g = start + j
            try:
                row, (image, points, mask) = self._read_or_substitute(g, int(row))
            except _Unreadable:
                keep[j] = False  # evaluation never substitutes: the sample is dropped from its batch
                continue
            if points.dtype != np.float16 and points_t.dtype == torch.float16:
                # a float32-stored sample: the whole batch goes float32 (the samples so far widen exactly)
                points_t = _batch_tensor((n, 3, size, size), torch.float32, shared).copy_(points_t)
            sid = self.rows.sample_id(row)
            rng = sample_rng(self.seed, g, sid) if (self.train and cfg.is_random) else None
            augment_into(image, points, mask, cfg, rng, image_t[j].numpy(), points_t[j].numpy(), msk[j])
            ids.append(sid)
            datasets.append(self.rows.comps[self.rows.comp_code[row]])
        if not keep.all():
            sel = torch.from_numpy(np.flatnonzero(keep))
            image_t, points_t, msk = image_t[sel], points_t[sel], msk[keep]
        valid_t, sky_t = (_batch_tensor(msk.shape, torch.bool, shared) for _ in range(2))
        _mask_bit(msk, MASK_VALID, valid_t.numpy())
        _mask_bit(msk, MASK_SKY, sky_t.numpy())
        return {
            "image": image_t,
            "points": points_t,
            "valid": valid_t,
            "sky": sky_t,
            "id": ids,
            "dataset": datasets,
            "step": step,
            "skipped": self._local_skipped,
            "worker": worker,
            "pid": self._pid,
        }


def _mask_bit(mask: np.ndarray, bit: int, out: np.ndarray) -> np.ndarray:
    """``out[...] = (mask & bit) != 0`` (bool), 4x faster: the shifted bit is 0 or 1, which is a bool's byte."""
    if bit & (bit - 1) or bit <= 0:
        raise ValueError(f"mask bit {bit} is not a single bit")
    raw = out.view(np.uint8)
    np.right_shift(mask, bit.bit_length() - 1, out=raw)
    np.bitwise_and(raw, 1, out=raw)
    return out


def _batch_tensor(shape: tuple[int, ...], dtype: torch.dtype, shared: bool) -> torch.Tensor:
    """An uninitialised batch tensor; in a DataLoader worker, in shared memory from the start.

    Sending a tensor to the trainer's process moves its storage into shared memory, a copy of the whole
    batch plus fresh pages on every batch, unless it is there already (then only a handle travels):
    torch's own ``default_collate`` allocates its batches in workers the same way, for the same reason."""
    if not shared:
        return torch.empty(shape, dtype=dtype)
    numel = math.prod(shape)
    storage = torch.UntypedStorage._new_shared(numel * torch.empty((), dtype=dtype).element_size())
    return torch.empty((0,), dtype=dtype).set_(storage, 0, shape)


class _Unreadable(Exception):
    def __init__(self, row: int) -> None:
        super().__init__(row)
        self.row = row


class StreamLoader:
    """``DataLoader(stream, batch_size=None, ...)`` that reports each batch back to the stream (``observe``)."""

    def __init__(self, stream: PointMapStream, num_workers: int = 0, **kwargs: Any) -> None:
        self.stream = stream
        self.num_workers = num_workers
        self.kwargs = kwargs

    def __iter__(self) -> Iterator[dict[str, Any]]:
        dl = DataLoader(self.stream, batch_size=None, num_workers=self.num_workers, **self.kwargs)
        for batch in dl:
            self.stream.observe(batch)
            yield batch

    def __len__(self) -> int:
        return len(self.stream)


__all__ = ["PointMapStream", "RowIndex", "Sequence", "ShardCache", "StreamLoader", "load_rows", "DRAW_BLOCK"]
