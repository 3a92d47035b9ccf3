"""The direct read path of ``datakit.format.shards.ShardReader``: one array of a shard in ``write_shard``'s layout,
read through a ``datakit.store.core.Store`` with numpy + numcodecs instead of zarr's generic machinery.

Kept apart from ``datakit.format.shards`` only for size; ``ShardReader`` there is the one reader and decides when
this path applies (``_NotDirect`` sends it to zarr's API).
"""

from __future__ import annotations

import json
import os

import numpy as np

from datakit.format.array_passes import zstd_decode_into
from datakit.format.shard_codecs import IMAGE_CODEC, POINTMAP_CODEC, decode_image, decode_points
from datakit.store.core import Store, StoreError, open_store


class ShardCorruptError(ValueError):
    """A stored chunk or index fails its checksum or does not decode: the shard is damaged."""


_MAX_U64 = 2**64 - 1
_DIRECT_INNER = {
    ("bytes", "zstd"): "zstd",  # format 1 (no per-chunk checksum)
    ("bytes", "zstd", "crc32c"): "zstd",
    (POINTMAP_CODEC, "crc32c"): "points",
    (IMAGE_CODEC, "crc32c"): "image",
}


class _NotDirect(Exception):
    """The array is not in a layout ``DirectArray`` knows; read it through zarr instead."""


def _crc32c(data: memoryview) -> bytes:
    import google_crc32c

    return np.uint32(google_crc32c.value(data)).tobytes()


class DirectArray:
    """One array of a shard in ``write_shard``'s layout, read through a ``Store`` without zarr's machinery.

    That layout is one zarr v3 shard file per array (``sharding_indexed``, index at the end with a crc32c,
    inner chunk = one sample). Opening reads ``zarr.json`` and the index (one suffix read); reading sample k
    is one ranged read, a checksum and one decode. ``location`` is a store (with ``prefix`` the array's key
    inside it) or a local array directory. Anything it does not know raises ``_NotDirect``.
    """

    def __init__(self, location: str | os.PathLike | Store, prefix: str = "") -> None:
        self.store: Store = open_store(location) if isinstance(location, (str, os.PathLike)) else location
        base = f"{prefix.rstrip('/')}/" if prefix else ""
        meta = json.loads(self.store.read_bytes(base + "zarr.json"))
        shape = [int(v) for v in meta.get("shape", [])]
        try:
            (codec,) = meta["codecs"]
            cfg = codec["configuration"]
            inner = tuple(c["name"] for c in cfg["codecs"])
            ok = (
                codec["name"] == "sharding_indexed"
                and len(shape) >= 2
                and meta["chunk_grid"]["configuration"]["chunk_shape"] == shape
                and cfg["chunk_shape"] == [1, *shape[1:]]
                and inner in _DIRECT_INNER
                and cfg["codecs"][0].get("configuration", {}).get("endian", "little") == "little"
                and [c["name"] for c in cfg["index_codecs"]] == ["bytes", "crc32c"]
                and cfg.get("index_location", "end") == "end"
                and meta["chunk_key_encoding"]["name"] == "default"
                and meta["chunk_key_encoding"].get("configuration", {}).get("separator", "/") == "/"
            )
            dtype = np.dtype(meta["data_type"]).newbyteorder("<")
            fill = meta.get("fill_value", 0)
        except (KeyError, TypeError, ValueError) as exc:
            raise _NotDirect(str(exc)) from exc
        if not ok:
            raise _NotDirect(f"{self.store.join(base + 'zarr.json')}: not a layout the direct reader knows")
        self.kind = _DIRECT_INNER[inner]
        self.checksum = inner[-1] == "crc32c"
        self.key = base + "/".join(["c"] + ["0"] * len(shape))
        self.path = self.store.join(self.key)
        self.shape = tuple(shape)
        self.dtype = dtype
        self.fill_value = np.asarray(fill, dtype=dtype) if not isinstance(fill, str) else np.array(0, dtype)
        n = shape[0]
        nbytes = n * 16 + 4
        try:
            raw = memoryview(self.store.read_suffix(self.key, nbytes))
        except StoreError as exc:
            raise ShardCorruptError(
                f"{self.path}: too short for a shard index of {n} chunks ({exc})"
            ) from exc
        if _crc32c(raw[:-4]) != bytes(raw[-4:]):
            raise ShardCorruptError(f"{self.path}: shard index checksum mismatch (the shard is damaged)")
        self.index = np.frombuffer(raw[:-4], "<u8").reshape(n, 2)

    def __len__(self) -> int:
        return self.shape[0]

    def span(self, k: int) -> tuple[int, int] | None:
        """(offset, length) of sample ``k``'s stored chunk in the shard file; None if zarr never wrote it."""
        k = int(k)
        if not 0 <= k < self.shape[0]:
            raise IndexError(f"{self.path}: sample {k} out of range (the shard holds {self.shape[0]})")
        off, nb = (int(v) for v in self.index[k])
        return None if off == _MAX_U64 and nb == _MAX_U64 else (off, nb)

    def __getitem__(self, k: int) -> np.ndarray:
        span = self.span(k)
        return self.decode(k, None if span is None else self.store.read_range(self.key, *span))

    def decode(self, k: int, data: bytes | None) -> np.ndarray:
        """Sample ``k`` from its stored chunk bytes (None: the fill value, a chunk zarr did not write)."""
        return self.decode_payload(k, self.payload(k, data))

    def payload(self, k: int, data: bytes | None) -> memoryview | None:
        """The chunk's codec bytes, its crc32c checked and stripped (None stays None: the fill value)."""
        if data is None:
            return None
        buf = memoryview(data)
        if self.checksum:
            if len(buf) < 4 or _crc32c(buf[:-4]) != bytes(buf[-4:]):
                raise ShardCorruptError(f"{self.path}: chunk {k} checksum mismatch (the shard is damaged)")
            buf = buf[:-4]
        return buf

    def decode_payload(self, k: int, buf: memoryview | None) -> np.ndarray:
        """Sample ``k`` from its checked codec bytes (``payload``)."""
        if buf is None:
            return np.full(self.shape[1:], self.fill_value, self.dtype)
        try:
            if self.kind == "points":
                return decode_points(buf, self.shape[1:], self.dtype)
            if self.kind == "image":
                return decode_image(buf, self.shape[1:])
            # straight into the sample's array: no intermediate bytes, and the frame's size is checked
            return zstd_decode_into(buf, np.empty(self.shape[1:], self.dtype), "zstd")
        except Exception as exc:  # noqa: BLE001 - any decoder's error: a damaged chunk
            raise self.undecodable(k, exc) from exc

    def undecodable(self, k: int, exc: Exception) -> ShardCorruptError:
        """The error of a chunk whose checked bytes do not decode (``exc``: the decoder's)."""
        return ShardCorruptError(f"{self.path}: chunk {k} does not decode: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        close_key = getattr(self.store, "close_key", None)
        if close_key is not None:
            close_key(self.key)
