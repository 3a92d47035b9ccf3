"""The window decoders give, bit for bit, what the whole-sample decoders give after the loader's crop,
nearest-neighbour resample, mirror and channel split (``datakit.format.window_decode``), and
``FetchedSample`` gives the same through every read path (direct, zarr's API, format 1, fill values)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from datakit.format.array_passes import ChunkDecodeError
from datakit.format.shard_codecs import (
    ImageCodecSpec,
    decode_image,
    decode_points,
    encode_image,
    encode_points,
)
from datakit.format.shards import ShardReader
from datakit.format.window_decode import decode_image_window, decode_points_window, nearest_index
from tests.fixtures.shards import coord_sample, write_dataset, write_v1_shard


def _points(h: int, w: int, dtype: str, seed: int = 0) -> np.ndarray:
    """A pinhole-like point map with noise, zeros (invalid pixels), negative and tiny values, and (float16)
    values near its largest, so predictions hit rounding ties, subnormals and the overflow edge."""
    rng = np.random.default_rng(seed)
    z = (2.0 + 30.0 * rng.random((h, w))) * (1 + 0.01 * rng.standard_normal((h, w)))
    u, v = np.meshgrid((np.arange(w) - w / 2) / (0.8 * w), (np.arange(h) - h / 2) / (0.8 * w))
    pts = np.stack([u * z, v * z, z], axis=-1)
    pts[rng.random((h, w)) < 0.1] = 0.0
    pts[0, :5] = [[1e-7, -3e-6, 6e-5]] * 5  # float16 subnormals
    if dtype == "float16":
        pts[1, :3] = [[60000.0, -65000.0, 65000.0]] * 3
    else:
        pts[1, :3] = [[3e38, -2e37, 1e30]] * 3
    return pts.astype(dtype)


def _reference(points: np.ndarray, top: int, left: int, side: int, size: int, flip: bool) -> np.ndarray:
    """The loader's own steps on the whole decoded array (datakit.load.augment.apply_window)."""
    bits = points.view(np.int16 if points.dtype == np.float16 else np.int32)[
        top : top + side, left : left + side
    ]
    out = (
        cv2.resize(bits, (size, size), interpolation=cv2.INTER_NEAREST_EXACT) if side != size else bits.copy()
    )
    if flip:
        out = cv2.flip(out, 1).view(points.dtype).copy()
        out[..., 0] = -out[..., 0]
    return np.ascontiguousarray(out.view(points.dtype).transpose(2, 0, 1))


WINDOWS = [  # (top, left, side, size, flip): downscale, native crop, upscale, edges, 1 pixel
    (0, 0, 45, 32, False),
    (0, 18, 45, 32, True),
    (7, 30, 32, 32, False),
    (13, 31, 32, 32, True),
    (3, 5, 20, 32, True),
    (0, 63, 1, 4, False),
    (44, 0, 1, 1, True),
]


@pytest.mark.parametrize("dtype", ["float16", "float32"])
@pytest.mark.parametrize("window", WINDOWS)
def test_points_window_is_the_decoded_window_resampled(dtype: str, window: tuple) -> None:
    pts = _points(45, 64, dtype)
    buf = encode_points(pts[None])
    whole = decode_points(buf, (1, 45, 64, 3), np.dtype(dtype))[0]
    assert whole.tobytes() == pts.tobytes()
    top, left, side, size, flip = window
    out = np.empty((3, size, size), dtype)
    decode_points_window(buf, (1, 45, 64, 3), np.dtype(dtype), top, left, side, size, flip, out)
    assert out.tobytes() == _reference(whole, *window).tobytes()


def test_a_non_finite_point_is_refused_only_where_the_window_keeps_it() -> None:
    pts = _points(45, 64, "float32")
    pts[20, 40, 1] = np.inf
    buf = encode_points(pts[None])
    out = np.empty((3, 32, 32), np.float32)
    kept = int(nearest_index(45, 32)[14])  # a kept source row
    assert kept == 20
    with pytest.raises(ChunkDecodeError, match="1 points decode to non-finite"):
        decode_points_window(buf, (1, 45, 64, 3), np.dtype("float32"), 0, 19, 45, 32, False, out)
    decode_points_window(
        buf, (1, 45, 64, 3), np.dtype("float32"), 0, 0, 32, 32, False, out
    )  # column 40 is out
    assert np.isfinite(out).all()


def test_points_window_refuses_what_does_not_fit() -> None:
    buf = encode_points(_points(45, 64, "float16")[None])
    f16 = np.dtype("float16")
    with pytest.raises(ValueError, match="not inside"):
        decode_points_window(buf, (1, 45, 64, 3), f16, 0, 40, 45, 32, False, np.empty((3, 32, 32), f16))
    with pytest.raises(ValueError, match="out must be"):
        decode_points_window(buf, (1, 45, 64, 3), f16, 0, 0, 45, 32, False, np.empty((3, 32, 31), f16))
    with pytest.raises(ChunkDecodeError):
        decode_points_window(buf[:-9], (1, 45, 64, 3), f16, 0, 0, 45, 32, False, np.empty((3, 32, 32), f16))


@pytest.mark.parametrize("spec", ["lossless", "jpeg:90"])
@pytest.mark.parametrize(
    "window", [(0, 0, 45, 64), (0, 19, 45, 45), (7, 31, 33, 33), (44, 63, 1, 1), (3, 2, 5, 1)]
)
def test_image_window_is_the_decoded_window(spec: str, window: tuple) -> None:
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 256, (45, 64, 3), dtype=np.uint8), (5, 5), 1.5)
    buf = encode_image(img[None], ImageCodecSpec.parse(spec))
    whole = decode_image(buf, (1, 45, 64, 3))[0]
    top, left, h, w = window
    got = decode_image_window(buf, (1, 45, 64, 3), top, left, h, w)
    assert got.flags.c_contiguous and np.array_equal(got, whole[top : top + h, left : left + w])
    with pytest.raises(ValueError, match="not inside"):
        decode_image_window(buf, (1, 45, 64, 3), 0, 1, 45, 64)


def _fetched_outputs(reader: ShardReader, shard: str, group: str, k: int, window: tuple) -> tuple:
    top, left, side, size, flip = window
    f = reader.fetch(shard, group, k)
    pts = np.empty((3, size, size), f.dtypes[1])
    msk = np.empty((size, size), np.uint8)
    f.points_window(top, left, side, size, flip, pts)
    f.mask_window(top, left, side, size, flip, msk)
    return f.image_window(top, left, side, side), pts, msk, f.decode()


@pytest.mark.parametrize("window", [(0, 3, 24, 16, True), (4, 10, 16, 16, False), (2, 2, 12, 16, True)])
def test_every_read_path_gives_the_same_window(tmp_path: Path, window: tuple) -> None:
    samples = [coord_sample("w", i, 24, 40, invalid_cols=3, sky_rows=2) for i in range(3)]
    ds = write_dataset(tmp_path / "w", "w", 0, samples=samples)
    write_v1_shard(ds, "v1", samples)
    top, left, side, size, flip = window
    outputs = []
    for reader, shard in (
        (ShardReader(ds), "shards/shard_00000.zarr"),  # direct format 2
        (ShardReader(ds, direct=False), "shards/shard_00000.zarr"),  # zarr's API
        (ShardReader(ds), "shards/v1.zarr"),  # format 1 (float16 points, no chunk checksum)
    ):
        outputs.append(_fetched_outputs(reader, shard, "r24x40", 1, window))
    image, points, mask = outputs[0][3]
    ref_pts = _reference(points, *window)
    ref_mask = cv2.resize(
        mask[top : top + side, left : left + side], (size, size), interpolation=cv2.INTER_NEAREST_EXACT
    )
    ref_mask = cv2.flip(ref_mask, 1) if flip else ref_mask
    for img, pts, msk, _ in outputs:
        assert np.array_equal(img, image[top : top + side, left : left + side])
        np.testing.assert_array_equal(pts.astype(np.float32), ref_pts.astype(np.float32))
        assert np.array_equal(msk, ref_mask)
    assert outputs[0][1].tobytes() == outputs[1][1].tobytes()  # same stored dtype: the same bits


def test_fill_value_chunks_window_as_zeros(tmp_path: Path) -> None:
    s = coord_sample("z", 0)
    none = np.zeros_like(s.valid)
    black = type(s)(np.zeros_like(s.image), np.zeros_like(s.points), none, none.copy(), None, s.meta)
    ds = write_dataset(tmp_path / "z", "z", 0, samples=[black, coord_sample("z", 1)])
    assert ShardReader(ds).fetch("shards/shard_00000.zarr", "r24x40", 0).chunks[0] is None  # not written
    img, pts, msk, _ = _fetched_outputs(
        ShardReader(ds), "shards/shard_00000.zarr", "r24x40", 0, (0, 8, 24, 16, True)
    )
    assert not img.any() and not msk.any() and np.isfinite(pts).all()


@pytest.mark.parametrize("field", [4, 12])  # Blosc's decoded size, its compressed size
def test_a_forged_blosc_header_is_refused_before_blosc_reads_it(field: int) -> None:
    """Blosc trusts its header's sizes as the buffer's bounds: a chunk whose checksum matches (a hostile
    writer's) but whose header lies must not reach it, whole or by window."""
    import struct

    from datakit.format.shard_codecs import _PM_HEADER

    buf = bytearray(encode_points(_points(45, 64, "float16")[None]))
    first = _PM_HEADER.size + 4 * (64 + 45) + 4  # the first plane's Blosc header
    struct.pack_into("<I", buf, first + field, 10**8)
    f16 = np.dtype("float16")
    with pytest.raises(ChunkDecodeError, match="plane"):
        decode_points(bytes(buf), (1, 45, 64, 3), f16)
    with pytest.raises(ChunkDecodeError, match="plane"):
        decode_points_window(bytes(buf), (1, 45, 64, 3), f16, 0, 0, 45, 32, False, np.empty((3, 32, 32), f16))
