"""The one shard reader (datakit.format.shards.ShardReader): equal to zarr's own API on the same stores (every point
dtype, image codec, both formats, fill-value chunks), through the Store interface with one ranged read per
array and sample, loud on damage (120 real byte flips), refusing shard paths outside the dataset root."""

from __future__ import annotations

import gc
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from datakit.format import shards as sh
from datakit.format.manifest import manifest_row, write_manifest
from datakit.format.shards import DirectArray, ShardCorruptError, ShardFormatError, ShardReader, write_shard
from datakit.inspect import verify
from datakit.load.stream import PointMapStream
from datakit.schema import Sample
from datakit.store.core import LocalStore
from tests.fixtures.shards import coord_sample, write_dataset, write_v1_shard

SHARD = "shards/shard_00000.zarr"


def _empty_sample(number: int, h: int = 24, w: int = 40, black: bool = True) -> Sample:
    """Neither valid nor sky pixels (points and mask all 0) and, if ``black``, an all-zero image."""
    s = coord_sample("z", number, h, w)
    image = np.zeros_like(s.image) if black else s.image
    none = np.zeros((h, w), bool)
    return Sample(image, np.zeros_like(s.points), none, none.copy(), None, s.meta).validate()


def _dataset(tmp_path: Path) -> tuple[Path, list[tuple[str, str, int]]]:
    """Shards of every kind under one root: float16, float32 (forced and by overflow), JPEG images, format 1,
    and fill-value chunks (a black image, a sample with no valid and no sky pixel)."""
    out = tmp_path / "ds"
    far = coord_sample("f", 40)
    far.points[0, 0, 2] = 70000.0  # overflows float16: stored as float32
    mixed = [
        far,
        coord_sample("f", 41, sky_rows=3, invalid_cols=2),
        _empty_sample(2),
        _empty_sample(3, black=False),
    ]
    plan = [
        ("shard_00000", [coord_sample("f", i, sky_rows=2) for i in range(3)] + [_empty_sample(9)], {}),
        ("shard_00001", mixed, {}),
        ("shard_00002", [coord_sample("f", 10 + i, 30, 20) for i in range(3)], {"points_dtype": "float32"}),
        ("shard_00003", [coord_sample("f", 20 + i) for i in range(2)], {"image_codec": "jpeg:90"}),
    ]
    rows, where = [], []
    for name, samples, kw in plan:
        stored = write_shard(out, name, samples, **kw)
        rows += [manifest_row(s, st) for s, st in zip(samples, stored)]
        where += [(st.shard, st.group, st.index) for st in stored]
    v1 = [coord_sample("f", 30 + i, invalid_cols=3) for i in range(3)] + [_empty_sample(33)]
    stored = write_v1_shard(out, "shard_00004", v1)
    rows += [manifest_row(s, st) for s, st in zip(v1, stored)]
    where += [(st.shard, st.group, st.index) for st in stored]
    write_manifest(out, rows, "f", "test")
    return out, where


def test_direct_reader_equals_zarr_on_every_layout(tmp_path: Path) -> None:
    import zarr

    from datakit.format.shard_codecs import register_zarr_codecs

    register_zarr_codecs()  # all plain zarr needs to read format 2

    out, where = _dataset(tmp_path)
    fast, ref = ShardReader(out), ShardReader(out, direct=False)
    dtypes, fills, versions = set(), 0, set()
    for shard, group, i in where:
        a = fast.read(shard, group, i)
        b = ref.read(shard, group, i)
        g = zarr.open_group(str(out / shard), mode="r")[group]  # zarr's own API, nothing of ours but codecs
        c = (g["image"][i], g["points"][i], g["mask"][i])
        assert all(isinstance(x, DirectArray) for x in fast.arrays(shard, group))
        for x, y, z in zip(a, b, c):
            assert x.dtype == y.dtype == z.dtype and x.shape == y.shape == z.shape
            np.testing.assert_array_equal(x, y)
            np.testing.assert_array_equal(x, z)
        dtypes.add(a[1].dtype)
        fills += sum(int(arr.index[i][0] == 2**64 - 1) for arr in fast.arrays(shard, group))
        versions.add(fast.format_version(shard))
    assert dtypes == {np.dtype("float16"), np.dtype("float32")}
    assert versions == {1, 2}
    # 3 black empty samples (image, points, mask unwritten) + 1 empty one with an image: chunks zarr never
    # wrote, read as the fill value
    assert fills == 3 * 3 + 2
    assert verify(out, progress=False).ok  # both formats, every dtype and codec, fill chunks: all verify


def test_format_2_round_trip_and_precision(tmp_path: Path) -> None:
    out, where = _dataset(tmp_path)
    reader = ShardReader(out)
    table = pq.read_table(out / "manifest.parquet").to_pylist()
    originals = {}
    for name, samples in (("shard_00000", [coord_sample("f", i, sky_rows=2) for i in range(3)]),):
        for k, s in enumerate(samples):
            originals[(f"shards/{name}.zarr", "r24x40", k)] = s
    for key, s in originals.items():
        image, points, mask = reader.read_arrays(*key)
        np.testing.assert_array_equal(image, s.image)  # lossless by default
        valid, sky = sh.decode_mask(mask)
        np.testing.assert_array_equal(valid, s.valid)
        np.testing.assert_array_equal(sky, s.sky)
        err = np.linalg.norm(points - s.points, axis=-1)
        assert np.all(err <= sh.POINTS_RELATIVE_ERROR * np.linalg.norm(s.points, axis=-1) + 1e-12)
    # float32 points are stored exactly; a JPEG image is close but lossy
    f32 = coord_sample("f", 10, 30, 20)
    np.testing.assert_array_equal(reader.read("shards/shard_00002.zarr", "r30x20", 0)[1], f32.points)
    jpg = reader.read("shards/shard_00003.zarr", "r24x40", 0)[0].astype(int)
    assert 0 < np.abs(jpg - coord_sample("f", 20).image).mean() < 8
    assert len(table) == len(where)


def test_reader_goes_through_the_store_once_per_file(tmp_path: Path) -> None:
    """One suffix read per shard file (its index), one ranged read per array and sample, metadata once."""
    out = write_dataset(tmp_path / "d", "d", 6, shard_size=6)

    class Counting(LocalStore):
        def __init__(self, root):
            super().__init__(root)
            self.calls: dict[str, int] = {}

        def _count(self, name):
            self.calls[name] = self.calls.get(name, 0) + 1

        def read_bytes(self, key):
            self._count("read_bytes")
            return super().read_bytes(key)

        def read_range(self, key, start, length):
            self._count("read_range")
            return super().read_range(key, start, length)

        def read_suffix(self, key, length):
            self._count("read_suffix")
            return super().read_suffix(key, length)

    store = Counting(out)
    reader = ShardReader(store)
    for _ in range(2):
        for i in range(6):
            reader.read(SHARD, "r24x40", i)
    # read_suffix itself ranged-reads once per call in LocalStore: subtract those
    assert store.calls["read_suffix"] == 3
    assert store.calls["read_range"] - store.calls["read_suffix"] == 3 * 12
    assert store.calls["read_bytes"] == 1 + 3  # the shard's zarr.json (version) and each array's zarr.json


def _chunk_spans(out: Path) -> list[tuple[Path, int, int]]:
    """(file, offset, length) of every stored chunk of every array of one shard, from its index."""
    spans = []
    for name in sh.ARRAYS:
        arr = DirectArray(out / SHARD / "r24x40" / name)
        for off, nb in arr.index:
            if int(off) != 2**64 - 1:
                spans.append((Path(arr.path), int(off), int(nb)))
        arr.close()
    return spans


def test_byte_flips_inside_chunks_are_all_caught(tmp_path: Path, caplog) -> None:
    out = write_dataset(tmp_path / "d", "d", 8, shard_size=8)
    spans = _chunk_spans(out)
    rng = np.random.default_rng(7)
    caught = 0
    for k in range(120):
        path, off, nb = spans[k % len(spans)]
        pos = off + int(rng.integers(0, nb))
        data = bytearray(path.read_bytes())
        original = data[pos]
        data[pos] ^= 1 << int(rng.integers(0, 8))
        path.write_bytes(bytes(data))
        reader = ShardReader(out)  # a fresh reader: nothing cached
        try:
            for i in range(8):
                reader.read(SHARD, "r24x40", i)
        except ShardCorruptError as exc:
            assert "checksum mismatch" in str(exc) and str(path) in str(exc)
            caught += 1
        reader.close()
        data[pos] = original
        path.write_bytes(bytes(data))
    assert caught == 120
    # verify reports the damaged sample; the stream skips it, counts it and logs it, never a batch
    path, off, nb = spans[1]  # image chunk of sample 1
    data = bytearray(path.read_bytes())
    data[off + nb // 2] ^= 0x10
    path.write_bytes(bytes(data))
    result = verify(out, progress=False)
    assert not result.ok and len(result.problems) == 1 and "checksum mismatch" in result.problems[0]
    stream = PointMapStream(out, 16, batch_size=4, train=False)
    batches = list(stream)
    assert [len(b["id"]) for b in batches] == [3, 4] and stream.skipped == 1
    assert any("checksum mismatch" in r.getMessage() for r in caplog.records)


def test_non_finite_points_are_a_bad_sample(tmp_path: Path) -> None:
    good = coord_sample("n", 0)

    def with_nan(i: int, at: tuple[int, int]) -> Sample:
        s = coord_sample("n", i)
        points = s.points.copy()
        points[at] = np.nan  # written without validation: what a bit flip before format 2 could produce
        return Sample(s.image, points, s.valid, s.sky, None, s.meta)

    # at 16 the centre window of a 24x40 sample keeps source rows and columns 8 + (0, 2, 3, 5, 6, ...)
    kept, unkept = with_nan(1, (5, 13)), with_nan(3, (5, 5))
    samples = [good, kept, coord_sample("n", 2), unkept]
    stored = write_shard(tmp_path, "shard_00000", samples)
    write_manifest(tmp_path, [manifest_row(s, st) for s, st in zip(samples, stored)], "n", "t")
    for k in (1, 3):  # read whole, either is refused
        with pytest.raises(ShardCorruptError, match="1 points decode to non-finite"):
            ShardReader(tmp_path).read(SHARD, "r24x40", k)  # float32 (the writer keeps NaN out of float16)
    write_v1_shard(tmp_path, "v1", [good, kept])  # format 1 forced float16: a NaN there is float16 too
    with pytest.raises(ShardCorruptError, match="1 points decode to non-finite"):
        ShardReader(tmp_path).read("shards/v1.zarr", "r24x40", 1)
    # the stream decodes only the pixels its window keeps: the kept NaN skips its sample, the other NaN
    # never reaches the batch, which holds only finite points
    stream = PointMapStream(tmp_path, 16, batch_size=4, train=False)
    (batch,) = list(stream)
    assert [i.rsplit("/", 1)[1] for i in batch["id"]] == ["00000", "00002", "00003"] and stream.skipped == 1
    assert torch.isfinite(batch["points"]).all()
    assert not verify(tmp_path, progress=False).ok  # verify decodes every sample whole


def test_fill_value_samples_convert_verify_and_stream(tmp_path: Path) -> None:
    samples = [_empty_sample(0), coord_sample("z", 1), _empty_sample(2, black=False)]
    out = write_dataset(tmp_path / "z", "z", 0, samples=samples)
    arr = DirectArray(out / SHARD / "r24x40" / "mask")
    assert int(arr.index[0][0]) == 2**64 - 1  # zarr did not write the all-zero mask chunk
    assert verify(out, progress=False).ok
    stream = PointMapStream(out, 16, batch_size=3, train=False)
    (batch,) = list(stream)
    assert len(batch["id"]) == 3 and stream.skipped == 0
    assert not batch["valid"][0].any() and not batch["sky"][0].any()
    assert int(batch["image"][0].sum()) == 0


def test_shard_paths_outside_the_root_are_refused(tmp_path: Path, caplog) -> None:
    outside = write_dataset(tmp_path / "outside", "o", 2)  # readable data a crafted row points at
    ds = write_dataset(tmp_path / "root" / "ds", "o", 2)
    table = pq.read_table(ds / "manifest.parquet")
    rows = table.to_pylist()
    rows[0]["shard"] = "../../outside/" + SHARD
    rows[1]["shard"] = str(outside / SHARD)  # absolute
    from datakit.format.manifest import write_table_at  # a crafted manifest with a checksum of its own

    write_table_at(
        ds / "manifest.parquet", pq.read_table(ds / "manifest.parquet").from_pylist(rows, schema=table.schema)
    )
    result = verify(ds, progress=False)
    assert len(result.problems) == 2 and all("refused" in p for p in result.problems)
    import datakit

    with pytest.raises(ValueError, match="refused"):
        list(datakit.iter_samples(ds / "manifest.parquet"))
    stream = PointMapStream(ds, 16, batch_size=2, train=False)
    (batch,) = list(stream)
    assert batch["id"] == [] and stream.skipped == 2
    assert sum("refused" in r.getMessage() for r in caplog.records) == 2
    with pytest.raises(ValueError, match="not a subgroup name"):
        ShardReader(ds).read(SHARD, "../r24x40", 0)


def test_unknown_format_version_is_refused(tmp_path: Path) -> None:
    out = write_dataset(tmp_path / "v", "v", 2)
    meta_path = out / SHARD / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"]["shard_format_version"] = 99
    meta_path.write_text(json.dumps(meta))
    for direct in (True, False):
        with pytest.raises(ShardFormatError, match="format version 99.*reads versions 1, 2"):
            ShardReader(out, direct=direct).read(SHARD, "r24x40", 0)


def test_missing_shard_error_without_del_noise(tmp_path: Path, monkeypatch) -> None:
    out = write_dataset(tmp_path / "m", "m", 2)
    shutil.rmtree(out / SHARD)
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    with pytest.raises(FileNotFoundError, match="shard_00000"):
        ShardReader(out).read(SHARD, "r24x40", 0)
    with pytest.raises(FileNotFoundError):
        DirectArray(out / SHARD / "r24x40" / "image")
    gc.collect()
    assert unraisable == []


def test_reader_on_an_object_store_is_direct_and_batched(s3_env, tmp_path: Path, monkeypatch) -> None:
    """On S3 (moto's server on 127.0.0.1) the same bytes, the direct path, all chunks of a batch in one call."""
    import uuid

    from datakit.store.core import open_store, publish_shard

    out, where = _dataset(tmp_path)
    url = f"s3://{s3_env.bucket}/reader-{uuid.uuid4().hex[:8]}"
    store = open_store(url)
    publish_shard(store, out, "ds")
    calls = []
    real = type(store).read_ranges

    def counting(self, requests):
        calls.append(len(requests))
        return real(self, requests)

    monkeypatch.setattr(type(store), "read_ranges", counting)
    remote, local = ShardReader(f"{url}/ds"), ShardReader(out)
    got = remote.read_many(where)
    assert calls and max(calls) == 3 * len(where) - 11  # every written chunk of the batch in one call
    for item, arrs in zip(where, got):
        assert all(isinstance(a, DirectArray) for a in remote.arrays(item[0], item[1]))
        for x, y in zip(arrs, local.read(*item)):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
    # a damaged object on the store is a checksum error naming the object, for that sample only
    arr = DirectArray(out / SHARD / "r24x40" / "points")
    off, nb = (int(v) for v in arr.index[1])
    data = bytearray(Path(arr.path).read_bytes())
    data[off + nb // 3] ^= 0x04
    store.write_bytes(f"ds/{SHARD}/r24x40/points/c/0/0/0/0", bytes(data))
    fresh = ShardReader(f"{url}/ds").read_many([(SHARD, "r24x40", i) for i in range(3)])
    assert isinstance(fresh[1], ShardCorruptError) and "s3://" in str(fresh[1])
    assert not isinstance(fresh[0], Exception) and not isinstance(fresh[2], Exception)
