"""One batch of the stream's contract, assembled on the worker, and the policy for samples that cannot be read.

Batch contract (what crosses the DataLoader's process boundary): ``image`` (B,3,S,S) **uint8** RGB 0..255;
``points`` (B,3,S,S) camera-space metres (OpenCV axes; invalid and sky pixels 0) in **float16**, or float32
when any sample of the batch is stored as float32 (a shard group beyond float16's range, or a converter's
float32 option) -- in both cases exactly the stored values, never rounded; ``valid`` / ``sky`` (B,S,S) bool;
``id`` / ``dataset`` list[str] (the stream adds ``step``, ``skipped``, ``worker``, ``pid``). That is 11 bytes a
pixel instead of 26 with float32 image and points. Each sample is augmented straight into its slot of the
batch (no conversion pass, no batch-sized temporaries), and a DataLoader worker allocates the batch in shared
memory, so only a handle is sent (points stay float16 on the worker: widening there would double their bytes
for nothing). The trainer widens on its device with ``pointdit.train.batch.to_device``.

Failures. A sample that fails to read (corrupt chunk, missing shard, wrong size or dtype) is skipped, logged
once with its id and location, counted, and in training replaced by a deterministic substitute (the sequence's
``substitute``: a uniform draw from the same dataset seeded with (seed, position, attempt)), so batches stay
full and the sequence stays a pure function of the data. In evaluation it is dropped from its batch instead.
Too many unreadable samples in a row stop the stream: the data is badly damaged. ``datakit verify`` is where
corruption fails loudly.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from datakit.format.fetched import FetchedSample
from datakit.format.shards import MASK_SKY, MASK_VALID
from datakit.load.augment import PHOTO_COLUMNS, AugmentConfig, sample_rng
from datakit.load.row_index import RowIndex
from datakit.load.windowed import decode_window_into, finish_image_into, plan_fetched

# skips are the stream's to report: they are logged under its name, where users' log filters look for them
log = logging.getLogger("datakit.load.stream")

POINT_DTYPES = (np.dtype("float16"), np.dtype("float32"))  # what the batch contract carries, as stored
# a stored sample: image (H,W,3) uint8, points (H,W,3) float16 or float32, mask (H,W) uint8
Arrays = tuple[np.ndarray, np.ndarray, np.ndarray]


def _check_layout(shapes: tuple, dtypes: tuple, height: int, width: int) -> None:
    """(image, points, mask) shapes and dtypes against the manifest's size and the contract's dtypes."""
    (ish, psh, msh), (idt, pdt, mdt) = shapes, dtypes
    h, w = int(height), int(width)
    if ish != (h, w, 3) or psh != (h, w, 3) or msh != (h, w):
        raise ValueError(f"stored shapes {ish} {psh} {msh}, manifest says {h}x{w}")
    if idt != np.uint8 or mdt != np.uint8 or pdt not in POINT_DTYPES:
        raise ValueError(
            f"stored dtypes image {idt}, points {pdt}, mask {mdt}; the batch "
            "contract takes uint8 image and mask and float16 or float32 points"
        )


def check_stored(arrays: Arrays, height: int, width: int) -> Arrays:
    """The stored arrays of one row, checked against the manifest's size and the contract's dtypes."""
    _check_layout(tuple(a.shape for a in arrays), tuple(a.dtype for a in arrays), height, width)
    return arrays


def check_fetched(fetched: FetchedSample, height: int, width: int) -> FetchedSample:
    """A fetched row's stored shapes and dtypes (read from the arrays, nothing decoded), checked as
    ``check_stored`` checks decoded arrays."""
    _check_layout(fetched.shapes, fetched.dtypes, height, width)
    return fetched


# --- read or substitute ---------------------------------------------------------------------------------------


@dataclass
class Skips:
    """One process's unreadable samples: each bad row is tried (and logged) once, every attempt is counted."""

    count: int = 0  # cumulative, what ``batch["skipped"]`` reports
    bad_rows: set[int] = field(default_factory=set)

    def clear(self) -> None:
        """Start afresh (a new process: its parent's skips are the parent's to report)."""
        self.count, self.bad_rows = 0, set()


class Unreadable(Exception):
    """An evaluation sample that cannot be read: dropped from its batch (evaluation never substitutes)."""

    def __init__(self, row: int) -> None:
        super().__init__(row)
        self.row = row


def read_or_substitute(
    read_row: Callable[[int], Arrays],
    rows: RowIndex,
    position: int,
    row: int,
    skips: Skips,
    *,
    substitute: Callable[[int, int, int], int] | None,
    max_retries: int,
    source: str,
) -> tuple[int, Arrays]:
    """(row read, its arrays) for ``position``: ``row`` itself, or a substitute when it cannot be read.

    ``substitute(position, row, attempt)`` names the replacement (None: raise ``Unreadable`` instead)."""
    for attempt in range(max_retries + 1):
        if row not in skips.bad_rows:
            try:
                return row, read_row(row)
            except Exception as exc:  # noqa: BLE001 - any read failure is a skip, by design
                skips.bad_rows.add(row)
                root, shard, group, index = rows.location(row)
                log.warning(
                    "skipping unreadable sample %s (%s %s[%s][%d]): %s: %s",
                    rows.sample_id(row),
                    root,
                    shard,
                    group,
                    index,
                    type(exc).__name__,
                    exc,
                )
        skips.count += 1
        if substitute is None:
            raise Unreadable(row)
        row = substitute(position, row, attempt)
    raise RuntimeError(
        f"{source}: {max_retries + 1} unreadable samples in a row at position {position}; "
        "the data is badly damaged (run `datakit verify`)"
    )


# --- assembly -------------------------------------------------------------------------------------------------


def assemble_batch(
    rows: RowIndex,
    start: int,
    row_numbers: np.ndarray,
    read: Callable[[int, int], tuple[int, Arrays]],
    *,
    size: int,
    augment: AugmentConfig,
    seed: int | None,
    shared: bool,
    photometric_on_device: bool = False,
) -> dict[str, Any]:
    """The contract's tensors, ids and datasets for positions ``start``, ``start + 1``, ... (rows ``row_numbers``).

    ``read(position, row, decode)`` fetches a row (``FetchedSample``) and returns (row read, ``decode(row,
    fetched)``), substituting another row when either fails, or raises ``Unreadable`` (the sample is
    dropped). ``decode`` plans the window, writes the kept points and mask into the batch and returns the
    image's window (``datakit.load.windowed``: only what the window keeps is decoded); the image is then
    resampled and its photometry drawn, the same values ``augment_into`` gives for the decoded arrays;
    ``seed``: the augmentation draws ``sample_rng(seed, position, id)`` (None: no random augmentation);
    ``shared``: allocate in shared memory (inside a DataLoader worker); ``photometric_on_device``: ship each
    sample's photometric draws as ``photometric`` (B, len(PHOTO_COLUMNS)) float64 instead of applying them
    (``augment_into``'s ``photo_row``; the trainer applies them with ``pointdit.train.device_augment``)."""
    n = len(row_numbers)
    # written per sample straight into the contract's layout (uint8 image, points as stored): no conversion
    # pass and no batch-sized temporaries on the worker; pointdit.train.batch.to_device widens on the device
    image_t = batch_tensor((n, 3, size, size), torch.uint8, shared)
    points_t = batch_tensor((n, 3, size, size), torch.float16, shared)
    msk = np.empty((n, size, size), np.uint8)
    photo_t = batch_tensor((n, len(PHOTO_COLUMNS)), torch.float64, shared) if photometric_on_device else None
    ids, datasets = [], []
    keep = np.ones(n, bool)
    for j, row in enumerate(row_numbers):
        g = start + j

        def decode(row: int, fetched: FetchedSample, j: int = j, g: int = g) -> tuple[Any, ...]:
            # inside the read's substitution loop: a damaged chunk or a non-finite kept point is a skip
            nonlocal points_t
            if fetched.dtypes[1] != np.float16 and points_t.dtype == torch.float16:
                # a float32-stored sample: the whole batch goes float32 (the samples so far widen exactly)
                points_t = batch_tensor((n, 3, size, size), torch.float32, shared).copy_(points_t)
            sid = rows.sample_id(row)
            rng = sample_rng(seed, g, sid) if seed is not None else None
            win = plan_fetched(fetched, size, augment, rng)
            image = decode_window_into(fetched, win, size, points_t[j].numpy(), msk[j])
            return sid, rng, win, image

        try:
            row, (sid, rng, win, image) = read(g, int(row), decode)
        except Unreadable:
            keep[j] = False  # evaluation never substitutes: the sample is dropped from its batch
            continue
        photo_row = None if photo_t is None else photo_t[j].numpy()
        finish_image_into(image, win, size, augment, rng, image_t[j].numpy(), photo_row)
        ids.append(sid)
        datasets.append(rows.comps[rows.comp_code[row]])
    if not keep.all():
        sel = torch.from_numpy(np.flatnonzero(keep))
        image_t, points_t, msk = image_t[sel], points_t[sel], msk[keep]
        photo_t = None if photo_t is None else photo_t[sel]
    valid_t, sky_t = (batch_tensor(msk.shape, torch.bool, shared) for _ in range(2))
    mask_bit(msk, MASK_VALID, valid_t.numpy())
    mask_bit(msk, MASK_SKY, sky_t.numpy())
    out = {
        "image": image_t,
        "points": points_t,
        "valid": valid_t,
        "sky": sky_t,
        "id": ids,
        "dataset": datasets,
    }
    if photo_t is not None:
        out["photometric"] = photo_t
    return out


def mask_bit(mask: np.ndarray, bit: int, out: np.ndarray) -> np.ndarray:
    """``out[...] = (mask & bit) != 0`` (bool), 4x faster: the shifted bit is 0 or 1, which is a bool's byte."""
    if bit & (bit - 1) or bit <= 0:
        raise ValueError(f"mask bit {bit} is not a single bit")
    raw = out.view(np.uint8)
    np.right_shift(mask, bit.bit_length() - 1, out=raw)
    np.bitwise_and(raw, 1, out=raw)
    return out


def batch_tensor(shape: tuple[int, ...], dtype: torch.dtype, shared: bool) -> torch.Tensor:
    """An uninitialised batch tensor; in a DataLoader worker, in shared memory from the start.

    Sending a tensor to the trainer's process moves its storage into shared memory, a copy of the whole
    batch plus fresh pages on every batch, unless it is there already (then only a handle travels):
    torch's own ``default_collate`` allocates its batches in workers the same way, for the same reason."""
    if not shared:
        return torch.empty(shape, dtype=dtype)
    numel = math.prod(shape)
    storage = torch.UntypedStorage._new_shared(numel * torch.empty((), dtype=dtype).element_size())
    return torch.empty((0,), dtype=dtype).set_(storage, 0, shape)


__all__ = [
    "POINT_DTYPES",
    "Skips",
    "Unreadable",
    "assemble_batch",
    "batch_tensor",
    "check_fetched",
    "check_stored",
    "mask_bit",
    "read_or_substitute",
]
