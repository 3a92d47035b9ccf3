"""Zarr v3 shard stores: the unit of writing, publishing and failure, and THE reader of them.

One shard is one zarr v3 group (a directory ``shards/<name>.zarr``) holding a few dozen samples. Inside it,
samples of one resolution share a subgroup ``r<H>x<W>`` with three arrays whose first axis is the sample
index and whose chunk is exactly one sample; zarr's sharding codec packs all chunks of an array into one
file with an index at its end, so a shard is a handful of files however many samples it holds, and a reader
fetches one sample with one ranged read per array. A shard is written whole by one task under a temporary
name and renamed into place, so a reader never sees a half-written shard.

Format 2 (``shard_format_version`` in the root group's attributes; format 1 shards stay readable):

* ``image``  uint8 (N, H, W, 3), codec ``datakit.image``: lossless planar delta + zstd by default, or an
  opt-in JPEG (``image_codec="jpeg:95"``); recorded in the group attributes and the manifest metadata.
* ``points`` float16 or float32 (N, H, W, 3), codec ``datakit.pointmap`` (lossless on the stored dtype;
  ``datakit.format.shard_codecs`` explains it). camera-space metres; invalid and sky pixels are 0. float16 (the
  default) rounds each coordinate to a relative error of at most 2^-11, so a stored point is within 2^-11
  ~ 4.9e-4 of its norm; ``points_dtype="float32"`` (the benchmark converters' default: far ground truth
  needs it) keeps the converter's values. A float16 group whose points would overflow (|coordinate| >
  65000 m) is stored as float32 instead; the dtype is recorded.
* ``mask``   uint8 (N, H, W), bytes + zstd: bit 0 = valid, bit 1 = sky.

Every stored chunk ends in a crc32c (zarr's ``crc32c`` codec, inner chunk codecs), and so does each shard
index: a flipped byte anywhere is a ``ShardCorruptError``, never silently wrong data. Format 1 had no
per-chunk checksum (its chunks are ``bytes`` + ``zstd``).

Reading: ``ShardReader`` gets its bytes through a ``datakit.store.core.Store`` (a local directory or an object
store): per array, its ``zarr.json`` once and its shard index once (one suffix read), then exactly one
ranged read per sample; chunks are decoded with numpy + numcodecs (``DirectArray``), ~8x faster than zarr's
generic path at 256. A layout it does not know goes through zarr's own API (the reference the direct path is
tested against). Chunks zarr never wrote (all fill value: a black image, a sample with neither valid nor sky
pixels) read as the fill value. Shard paths from a manifest are keys under the dataset root: ``..`` or an
absolute path is refused. Decoded points must be finite.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datakit.format.fetched import FetchedSample
from datakit.format.shard_codecs import ImageCodecSpec, zarr_codecs
from datakit.format.shard_direct import DirectArray, ShardCorruptError, _NotDirect
from datakit.schema import Sample
from datakit.store.core import Store, StoreError, atomic_dir, check_key, is_url, open_store

SHARD_FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
POINTS_DTYPE = "float16"
POINTS_DTYPES = ("float16", "float32")
POINTS_RELATIVE_ERROR = 2.0**-11
FLOAT16_SAFE_MAX = 65000.0
MASK_VALID = 1
MASK_SKY = 2
ZSTD_LEVEL = 3
SHARDS_DIR = "shards"
ARRAYS = ("image", "points", "mask")


class ShardFormatError(ValueError):
    """A shard of a format version this code does not read."""


@dataclass(frozen=True)
class StoredSample:
    """Where one sample of a written shard lives."""

    shard: str  # relative to the output root, e.g. "shards/shard_00003.zarr"
    group: str  # resolution subgroup, e.g. "r240x320"
    index: int
    points_dtype: str


def group_name(height: int, width: int) -> str:
    return f"r{height}x{width}"


def encode_mask(valid: np.ndarray, sky: np.ndarray) -> np.ndarray:
    return (valid.astype(np.uint8) * MASK_VALID) | (sky.astype(np.uint8) * MASK_SKY)


def decode_mask(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (mask & MASK_VALID) != 0, (mask & MASK_SKY) != 0


def check_points_dtype(points_dtype: str) -> str:
    if points_dtype not in POINTS_DTYPES:
        raise ValueError(f"points dtype {points_dtype!r}: allowed are {', '.join(POINTS_DTYPES)}")
    return points_dtype


def choose_points_dtype(points: np.ndarray, wanted: str = POINTS_DTYPE) -> str:
    """``wanted``, except float16 becomes float32 where a coordinate would overflow it."""
    if check_points_dtype(wanted) == "float32":
        return "float32"
    return "float16" if float(np.max(np.abs(points), initial=0.0)) <= FLOAT16_SAFE_MAX else "float32"


# --- writing ----------------------------------------------------------------------------------------------


def write_shard(
    out_root: str | Path,
    shard_name: str,
    samples: list[Sample],
    *,
    points_dtype: str = POINTS_DTYPE,
    image_codec: str | ImageCodecSpec = "lossless",
) -> list[StoredSample]:
    """Write ``samples`` as one shard, atomically; return where each sample landed (in input order).

    Any existing shard of that name is replaced (re-running a task is always safe).
    """
    import zarr
    from zarr.codecs import Crc32cCodec, ZstdCodec

    check_points_dtype(points_dtype)
    spec = ImageCodecSpec.parse(image_codec)
    out_root = Path(out_root)
    shards_dir = out_root / SHARDS_DIR
    shards_dir.mkdir(parents=True, exist_ok=True)
    final = shards_dir / f"{shard_name}.zarr"
    points_codec, image_serializer = zarr_codecs(ZSTD_LEVEL, spec)

    by_res: dict[str, list[int]] = {}
    for i, s in enumerate(samples):
        by_res.setdefault(group_name(s.height, s.width), []).append(i)

    placed: dict[int, StoredSample] = {}
    with atomic_dir(final) as tmp:  # .tmp-<pid>-<uuid>-<name>.zarr, renamed into place
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        root.attrs["shard_format_version"] = SHARD_FORMAT_VERSION
        for gname, idxs in by_res.items():
            group = root.create_group(gname)
            h, w = samples[idxs[0]].height, samples[idxs[0]].width
            images = np.stack([samples[i].image for i in idxs])
            points = np.stack([samples[i].points for i in idxs])
            masks = np.stack([encode_mask(samples[i].valid, samples[i].sky) for i in idxs])
            pdtype = choose_points_dtype(points, points_dtype)
            for name, arr, dtype, serializer, compressors in (
                ("image", images, "uint8", image_serializer, [Crc32cCodec()]),
                ("points", points, pdtype, points_codec, [Crc32cCodec()]),
                ("mask", masks, "uint8", "auto", [ZstdCodec(level=ZSTD_LEVEL), Crc32cCodec()]),
            ):
                a = group.create_array(
                    name,
                    shape=arr.shape,
                    chunks=(1, *arr.shape[1:]),
                    shards=arr.shape,
                    dtype=dtype,
                    serializer=serializer,
                    compressors=compressors,
                    fill_value=0,
                )
                a[...] = arr.astype(dtype, copy=False)
            group.attrs.update(
                {
                    "height": h,
                    "width": w,
                    "count": len(idxs),
                    "points_dtype": pdtype,
                    "image_codec": str(spec),
                }
            )
            for j, i in enumerate(idxs):
                placed[i] = StoredSample(f"{SHARDS_DIR}/{shard_name}.zarr", gname, j, pdtype)
    return [placed[i] for i in range(len(samples))]


# --- reading ----------------------------------------------------------------------------------------------


def _shard_key(shard: str) -> str:
    """The shard's key under the dataset root; a path leaving the root (``..``, absolute) is refused."""
    try:
        return check_key(shard)
    except ValueError as exc:
        raise ValueError(
            f"shard path {shard!r} refused: {exc} (shard paths are relative to the dataset root)"
        ) from exc


def _check_location(shard: str, group: str) -> str:
    """``_shard_key``, and the group must be a plain subgroup name."""
    key = _shard_key(shard)
    if not isinstance(group, str) or not group or "/" in group or "\\" in group or group in (".", ".."):
        raise ValueError(f"group {group!r} of shard {shard!r} is not a subgroup name")
    return key


class ShardReader:
    """Reads samples from the shards under one dataset root (a directory or an object-store URL).

    Each (shard, group) is opened once and kept (LRU, ``capacity``); shard format versions are checked once
    per shard. ``direct=False`` reads through zarr (the reference). Create it in the process that reads.
    """

    def __init__(self, root: str | Path | Store, *, direct: bool = True, capacity: int = 64) -> None:
        if isinstance(root, (str, Path)):
            self.root = str(root)
            try:
                self.store: Store | None = open_store(self.root)
            except StoreError:
                if not is_url(self.root):
                    raise
                self.store = None  # a URL scheme datakit.store.core does not serve yet: zarr reads it
        else:
            self.store, self.root = root, root.url
        self.direct = direct
        self.capacity = capacity
        self._open: OrderedDict[tuple[str, str], tuple[Any, Any, Any]] = OrderedDict()
        self._versions: dict[str, int] = {}
        self._lock = (
            threading.RLock()
        )  # the loader's read-ahead threads share one reader (datakit.load.prefetch)
        self._opening: dict[tuple[str, str], threading.Lock] = {}  # one opener per group, groups in parallel

    def _url(self, key: str) -> str:
        return self.store.join(key) if self.store is not None else self.root.rstrip("/") + "/" + key

    def format_version(self, shard: str) -> int:
        """The shard's ``shard_format_version`` (1 if absent); an unknown version is refused clearly."""
        key = _shard_key(shard)
        v = self._versions.get(key)
        if v is None:
            if self.store is not None:
                try:
                    attrs = json.loads(self.store.read_bytes(f"{key}/zarr.json")).get("attributes", {})
                except json.JSONDecodeError as exc:
                    raise ShardCorruptError(f"{self._url(key)}/zarr.json: not JSON ({exc})") from exc
            else:
                import zarr

                attrs = dict(zarr.open_group(self._url(key), mode="r").attrs)
            v = int(attrs.get("shard_format_version", 1))
            if v not in READABLE_FORMAT_VERSIONS:
                raise ShardFormatError(
                    f"{self._url(key)}: shard format version {v}; this datakit reads versions "
                    f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))} (convert again, or upgrade datakit)"
                )
            self._versions[key] = v
        return v

    def _open_arrays(self, key: str, group: str) -> tuple[Any, Any, Any]:
        if self.direct and self.store is not None:
            try:
                return tuple(DirectArray(self.store, f"{key}/{group}/{name}") for name in ARRAYS)
            except _NotDirect:
                pass
        import zarr

        from datakit.format.shard_codecs import _zarr_codecs

        _zarr_codecs()  # format 2's codecs must be registered before zarr opens the arrays
        g = zarr.open_group(self._url(key), mode="r")[group]
        return tuple(g[name] for name in ARRAYS)

    def arrays(self, shard: str, group: str) -> tuple[Any, Any, Any]:
        """(image, points, mask) array objects of one group (``DirectArray`` or zarr arrays)."""
        key = _check_location(shard, group)
        k = (key, group)
        with self._lock:
            arrs = self._open.get(k)
            if arrs is not None:
                self._open.move_to_end(k)
                return arrs
            opening = self._opening.setdefault(k, threading.Lock())
        # opening costs round trips on an object store: threads opening other groups do not wait for this one
        with opening:
            with self._lock:
                arrs = self._open.get(k)
            if arrs is None:
                self.format_version(shard)
                arrs = self._open_arrays(key, group)
                with self._lock:
                    self._open[k] = arrs
                    self._opening.pop(k, None)
                    while len(self._open) > self.capacity:
                        _, old = self._open.popitem(last=False)
                        for a in old:
                            if isinstance(a, DirectArray):
                                a.close()
        return arrs

    def read(self, shard: str, group: str, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image uint8 HxWx3, points HxWx3 as stored (float16 or float32), mask uint8 HxW); read-only.

        Raises ``ShardCorruptError`` on a checksum mismatch, an undecodable chunk or non-finite points."""
        (out,) = self.read_many([(shard, group, index)])
        if isinstance(out, Exception):
            raise out
        return out

    def read_many(self, items: list[tuple[str, str, int]]) -> list[tuple[np.ndarray, ...] | Exception]:
        """Several samples at once (``fetch_many``, then each decoded whole and its points checked finite).
        Each entry is the sample's arrays or the exception that reading it raised."""
        out: list[Any] = []
        for fetched in self.fetch_many(items):
            try:
                out.append(fetched if isinstance(fetched, Exception) else fetched.decode())
            except Exception as exc:  # noqa: BLE001 - reported per sample
                out.append(exc)
        return out

    def fetch(self, shard: str, group: str, index: int) -> FetchedSample:
        """One sample's chunks, fetched and checksum-checked, not decoded (``datakit.format.fetched``)."""
        (out,) = self.fetch_many([(shard, group, index)])
        if isinstance(out, Exception):
            raise out
        return out

    def fetch_many(self, items: list[tuple[str, str, int]]) -> list[FetchedSample | Exception]:
        """Several samples' chunks at once: on a store with ``read_ranges`` (an object store) every chunk of
        every sample is fetched in one concurrent call, so a batch waits for about one round trip
        (read-ahead). Each entry is a ``FetchedSample`` or the exception that fetching it raised (one bad
        sample never fails the others)."""
        results: list[Any] = [None] * len(items)
        plans: list[tuple[int, tuple[Any, ...], tuple[str, str, int], list[int | None]]] = []
        requests: list[tuple[str, int, int]] = []
        for j, (shard, group, index) in enumerate(items):
            try:
                arrs = self.arrays(shard, group)
                spans = []
                for a in arrs:
                    if isinstance(a, DirectArray):
                        span = a.span(index)
                        spans.append(None if span is None else len(requests))
                        if span is not None:
                            requests.append((a.key, *span))
                    else:
                        spans.append(-1)  # zarr reads it
                plans.append((j, arrs, (shard, group, int(index)), spans))
            except Exception as exc:  # noqa: BLE001 - reported per sample
                results[j] = exc
        batched = getattr(self.store, "read_ranges", None)
        data: list[bytes] | None = None
        if batched is not None and len(requests) > 1:
            try:
                data = batched(requests)
            except Exception:  # noqa: BLE001 - fall back to one read per chunk: errors then name their sample
                data = None
        for j, arrs, (shard, group, index), spans in plans:
            try:
                chunks: list[Any] = []
                for a, r in zip(arrs, spans):
                    if r == -1:
                        chunks.append(np.asarray(a[index]))
                    elif r is None:
                        chunks.append(None)
                    else:
                        raw = data[r] if data is not None else self.store.read_range(*requests[r])
                        chunks.append(a.payload(index, raw))
                where = f"{self._url(shard)}[{group}][{index}]"
                results[j] = FetchedSample(where, arrs, index, chunks)
            except Exception as exc:  # noqa: BLE001 - reported per sample
                results[j] = exc
        return results

    def read_arrays(self, shard: str, group: str, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image uint8 HxWx3, points float32 HxWx3, mask uint8 HxW)."""
        image, points, mask = self.read(shard, group, index)
        return image, points.astype(np.float32), mask

    def close(self) -> None:
        while self._open:
            _, arrs = self._open.popitem()
            for a in arrs:
                if isinstance(a, DirectArray):
                    a.close()


class ShardCache:
    """Readers for several dataset roots (a mixture), one ``ShardReader`` per root; the loader's reader."""

    def __init__(self, capacity: int = 64, direct: bool = True) -> None:
        self.capacity = capacity
        self.direct = direct
        self._readers: dict[str, ShardReader] = {}
        self._lock = threading.Lock()  # read-ahead threads share the cache

    def reader(self, root: str) -> ShardReader:
        r = self._readers.get(root)
        if r is None:
            with self._lock:
                r = self._readers.get(root)
                if r is None:
                    r = self._readers[root] = self._new_reader(root)
        return r

    def _new_reader(self, root: str) -> ShardReader:
        """The reader of one root (a subclass may read through another store, datakit.load.cached_shards)."""
        return ShardReader(root, direct=self.direct, capacity=self.capacity)

    def arrays(self, root: str, shard: str, group: str) -> tuple[Any, Any, Any]:
        return self.reader(root).arrays(shard, group)

    def read(
        self, root: str, shard: str, group: str, index: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.reader(root).read(shard, group, index)

    def fetch(self, root: str, shard: str, group: str, index: int) -> FetchedSample:
        return self.reader(root).fetch(shard, group, index)


# --- samples from manifest rows ---------------------------------------------------------------------------


def sample_from_row(reader: ShardReader, row: dict) -> Sample:
    """Rebuild a Sample from its manifest row and shard."""
    image, points, mask = reader.read_arrays(row["shard"], row["group"], int(row["index"]))
    valid, sky = decode_mask(mask)
    k = None
    if row.get("fx") is not None and not _isnan(row.get("fx")):
        k = np.array(
            [[row["fx"], 0.0, row["cx"]], [0.0, row["fy"], row["cy"]], [0.0, 0.0, 1.0]], dtype=np.float32
        )
    meta = json.loads(row["meta_json"]) if row.get("meta_json") else {}
    return Sample(image=image, points=points, valid=valid, sky=sky, intrinsics=k, meta=meta)


def _isnan(x) -> bool:
    return isinstance(x, float) and x != x
