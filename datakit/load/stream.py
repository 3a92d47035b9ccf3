"""The streaming loader: a torch ``IterableDataset`` of augmented S x S batches over a mixture or one manifest.

The stream in four rooms: ``datakit.load.row_index`` reads the manifest or mixture into compact columns
(``RowIndex``, ``load_rows``); ``datakit.load.sequence`` maps each global position g = 0, 1, 2, ... to a row, a pure
function of (source, seed, g) (``Sequence``: weighted draws for a mixture, epoch permutations for one dataset,
every row once in order for evaluation); ``datakit.load.batching`` assembles one batch of the contract and replaces
unreadable samples; this module splits the positions over ranks and workers, reads, and keeps the position.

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

Failures. An unreadable sample is skipped, logged once, counted and replaced by a deterministic substitute
(evaluation drops it; ``datakit.load.batching`` says how). ``batch["skipped"]`` is the producing worker's cumulative
count, ``stream.skipped`` the rank's total (as far as observed).

Epochs. ``epoch_size`` is the mixture spec's ``epoch_size`` if set, else the total number of rows (sum of
N_d); ``steps_per_epoch = epoch_size // (batch_size * world_size)`` is what a trainer converts epochs with.
For a single dataset an epoch of steps is (up to the remainder) one permutation.

Batch contract (what crosses the DataLoader's process boundary, assembled by ``datakit.load.batching``): ``image``
(B,3,S,S) **uint8** RGB 0..255; ``points`` (B,3,S,S) camera-space metres in **float16**, or float32 when any
sample of the batch is stored as float32 -- exactly the stored values; ``valid`` / ``sky`` (B,S,S) bool;
``id`` / ``dataset`` list[str], ``step`` (per-rank batch index), ``skipped`` (the producing process's
cumulative skip count), ``worker``, ``pid``. A DataLoader worker allocates each batch in shared memory, so
only a handle is sent; the trainer widens on its device with ``pointdit.train.batch.to_device`` (pinned,
non-blocking copies; image / 255 -> float32 in [0,1], points -> float32). In evaluation the last batch of a
rank may be short, and ranks may differ by one batch.

Reading. Shards are opened lazily inside each worker process (re-opened after a fork, never in
``__init__``) by ``datakit.format.shards``' one reader (``ShardCache``: a ``ShardReader`` per dataset root; one
ranged read and a checksum per array: ``fetch``). Then only what the sample's window keeps is decoded
(``datakit.load.windowed``: the points and mask at the kept pixels, the image's window), the same values the
whole sample would give. A checksum mismatch, an undecodable chunk or a non-finite point among those kept
raises there, so such a sample is skipped like any other unreadable one (``datakit verify`` decodes every
sample whole). With ``prefetch`` > 0 a worker fetches its next batches' rows ahead in a small thread pool
and decodes there what no window changes (``datakit.load.prefetch``), which changes nothing in what is read.
With ``cache_dir`` shards on an object store are kept in a node-local cache shared by every worker and rank
(``datakit.store.cache``, at most ``cache_limit`` bytes, least recently used evicted; a damaged entry is
refetched: ``datakit.load.cached_shards``), which changes nothing in what is read either.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from datakit.format.fetched import FetchedSample
from datakit.format.shards import MASK_SKY, MASK_VALID, DirectArray, ShardCache  # noqa: F401 - re-exported
from datakit.load.augment import DEFAULT_TRAIN_PRESET, AugmentConfig
from datakit.load.batching import Skips, assemble_batch, check_fetched, check_stored, read_or_substitute
from datakit.load.cached_shards import CachedShardCache
from datakit.load.prefetch import ReadAhead
from datakit.load.row_index import RowIndex, load_rows
from datakit.load.sequence import DRAW_BLOCK, SEQUENCE_VERSION, Sequence
from datakit.store.cache import NodeCache, parse_byte_size

T = TypeVar("T")
CACHED_READ_AHEAD_THREADS = 4  # read-ahead threads per worker through a node cache (read_ahead_threads)


class PointMapStream(IterableDataset):
    """Batches of the contract in the module docstring: ``image`` (B,3,S,S) uint8, ``points`` (B,3,S,S) float16
    (float32 when a sample is stored so) camera-space metres, ``valid`` / ``sky`` (B,S,S) bool, ``id`` /
    ``dataset`` list[str], plus ``step``, ``skipped``, ``worker`` and ``pid``. ``pointdit.train.batch.to_device``
    turns one into float32 tensors on the trainer's device.

    ``source``: a mixture parquet (``datakit mix``), a manifest parquet or a conversion output directory.
    ``augment``: an ``AugmentConfig``, a preset name (``datakit.load.augment.PRESETS``) or None (training:
    ``DEFAULT_TRAIN_PRESET``, stage2, which at S = 256 on 320x240 SceneNet is exactly stage 1); ignored in evaluation
    (``train=False``: shorter side to S, centre crop, every row once in order; the last batch may be short).
    ``rows``: evaluation only, the manifest rows to read, in this order (default: every row).
    ``steps``: stop after this many per-rank batches (None: endless when training).
    ``epoch_size``: samples per epoch, overriding the mixture spec's (default: the total number of rows).
    ``cache_dir`` / ``cache_limit``: a node-local cache of shards read from an object store (a directory
    every process of the node may share; a byte count or ``"50GB"``, None: unbounded).
    ``photometric_on_device``: the photometric draws are shipped as ``batch["photometric"]`` instead of applied
    (``pointdit.train.device_augment`` applies them after ``to_device``; JPEG samples stay on the CPU whole).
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
        cache_dir: str | Path | None = None,
        cache_limit: int | str | None = None,
        photometric_on_device: bool = False,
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
        self.photometric_on_device = bool(photometric_on_device)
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
        # batches read ahead per worker (datakit.load.prefetch); default: 2 from an object store, 0 from local disk
        self.prefetch = int(prefetch) if prefetch is not None else (2 if remote else 0)
        if cache_limit is not None and cache_dir is None:
            raise ValueError(f"cache_limit={cache_limit!r}: expected None unless cache_dir is set")
        self.cache_dir = None if cache_dir is None else str(cache_dir)
        self.cache_limit = parse_byte_size(cache_limit)
        self._node = (
            None if cache_dir is None else NodeCache(cache_dir, self.cache_limit)
        )  # made here: fails early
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
        self._skips = Skips()  # this process's unreadable rows and skip count (datakit.load.batching)
        self._cache: ShardCache | None = None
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
        self._skips.count = 0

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
                # cleared in place: a read under way counts into this process's record
                self._pid = os.getpid()
                self._skips.clear()
            self._cache = (
                ShardCache(self.shard_cache)
                if self._node is None
                else CachedShardCache(self._node, self.shard_cache)
            )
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
        if info is not None:
            single_threaded_worker()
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
        """The stored arrays of one row, decoded whole and checked against the manifest's size."""
        return check_stored(self.fetch_row(row).decode(), self.rows.height[row], self.rows.width[row])

    def fetch_row(self, row: int) -> FetchedSample:
        """One row's chunks (fetched ahead, if they were), checksum-checked, their shapes and dtypes checked
        against the manifest; nothing decoded."""
        ahead = self._ahead if self.prefetch else None
        fetched = ahead.get(row) if ahead is not None else self._fetch_stored(row)
        return check_fetched(fetched, self.rows.height[row], self.rows.width[row])

    def _fetch_stored(self, row: int) -> FetchedSample:
        return self._reader().fetch(*self.rows.location(row))

    def read_ahead_threads(self) -> int:
        """Threads per worker that read ahead: enough ranged GETs in flight to hide an object store's latency
        (2 x batch, at most 16); through a node cache, which fetches whole shard files once, 4 (more only
        contend for the GIL with the worker's batch: measured by pipelines.bench_object_store --cache)."""
        return CACHED_READ_AHEAD_THREADS if self._node is not None else min(16, 2 * self.batch_size)

    def _fetch_ahead(self, row: int) -> FetchedSample:
        """Read-ahead's read: the fetch, then what no window changes decoded in the same thread."""
        return self._fetch_stored(row).predecode()

    def _schedule_ahead(self, step: int, stride: int, end: int | None) -> None:
        """Start reading the rows of this worker's batches ``step`` .. ``step + prefetch * stride``."""
        if not self.prefetch:
            return
        if self._ahead is None or self._ahead._pid not in (-1, os.getpid()):
            window = max(256, 4 * (self.prefetch + 1) * self.batch_size)
            self._ahead = ReadAhead(self._fetch_ahead, threads=self.read_ahead_threads(), window=window)
        seq = self.sequence()
        for k in range(self.prefetch + 1):
            t = step + k * stride
            if end is not None and t >= end:
                break
            start, n = self.batch_positions(t)
            self._ahead.schedule(zip(range(start, start + n), seq.rows_at(start, n).tolist()))

    def _read_or_substitute(
        self, position: int, row: int, decode: Callable[[int, FetchedSample], T]
    ) -> tuple[int, T]:
        """(row, ``decode(row, fetched)``) for ``position``: training replaces a row that cannot be fetched or
        decoded (``Sequence.substitute``); evaluation drops it."""
        substitute = None if self.mode == "sequential" else self.sequence().substitute
        return read_or_substitute(
            lambda r: decode(r, self.fetch_row(r)),
            self.rows,
            position,
            row,
            self._skips,
            substitute=substitute,
            max_retries=self.max_retries,
            source=self.source,
        )

    def make_batch(self, step: int, worker: int = 0) -> dict[str, Any]:
        """Per-rank batch ``step``, a pure function of (source, seed, rank, world size, step)."""
        start, n = self.batch_positions(step)
        random = self.train and self.augment.is_random
        batch = assemble_batch(
            self.rows,
            start,
            self.sequence().rows_at(start, n),
            self._read_or_substitute,
            size=self.resolution,
            augment=self.augment,
            seed=self.seed if random else None,
            shared=self.share_batches and get_worker_info() is not None,
            photometric_on_device=self.photometric_on_device,
        )
        return {**batch, "step": step, "skipped": self._skips.count, "worker": worker, "pid": self._pid}


def single_threaded_worker() -> None:
    """A DataLoader worker computes on one thread (torch and OpenCV): W workers already keep W cores busy, and
    threads beyond that only wait in lock-step for cores the trainer and the other workers hold. torch sets
    its workers to 1 thread itself; OpenCV's pool size is inherited at fork from whatever the parent set."""
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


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
