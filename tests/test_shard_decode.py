"""The fast format-2 decoders (datakit.format.shard_codecs) equal straightforward references bit for bit: the point
decoder against ``decode_points_reference`` and the encoder's input (random and pinhole point maps, float16 and
float32, with zero fill pixels), each pass it replaces (blocked running sums, cv2's float casts, cv2.merge)
against numpy, the image decoder against a plain cumsum, and the reader's finite check against np.isfinite."""

from __future__ import annotations

import numpy as np
import pytest
from numcodecs import Zstd

from datakit.format import array_passes
from datakit.format.array_passes import (
    ChunkDecodeError,
    _cv2_float16,
    all_finite,
    f16_to_f32,
    f32_to_f16,
    row_cumsum,
    zstd_decode_into,
)
from datakit.format.shard_codecs import (
    decode_image,
    decode_points,
    decode_points_reference,
    encode_image,
    encode_points,
)
from datakit.geometry import backproject, intrinsics_from_fov
from tests.analytic_scene import checker_image, render

F16_BITS = np.arange(2**16, dtype=np.uint32).astype(np.uint16)


def _same_bits(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(a.view(np.uint8), b.view(np.uint8))


def _pinhole(h: int, w: int, kind: str, invalid_cols: int = 0) -> np.ndarray:
    """An analytic pinhole point map, sky and the last ``invalid_cols`` columns zero (the shards' fill)."""
    k = intrinsics_from_fov(w, h, 70.0)
    scene = render(k, h, w, kind)
    z = np.where(scene.sky, 0.0, scene.z)
    pts = backproject(z, k, "z").astype(np.float32)
    if invalid_cols:
        pts[:, w - invalid_cols :] = 0.0
    return pts


def _cases() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    cases = [
        _pinhole(96, 128, "outdoor", invalid_cols=5),  # blocked running sum (128 = 8 blocks of 16)
        _pinhole(64, 256, "indoor"),
        _pinhole(37, 53, "outdoor", invalid_cols=3),  # odd sizes: numpy's cumsum path
        (rng.standard_normal((48, 64, 3)) * 40).astype(np.float32),
        np.zeros((32, 64, 3), np.float32),  # all fill
    ]
    noisy = _pinhole(80, 160, "outdoor")
    noisy[rng.random(noisy.shape[:2]) < 0.2] = 0.0  # scattered holes: zero pixels inside surfaces
    cases.append(noisy)
    return cases


@pytest.mark.parametrize("cv2_casts", [True, False], ids=["cv2", "numpy-fallback"])
@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_point_decoder_equals_the_reference_and_the_input(dtype, cv2_casts, monkeypatch) -> None:
    monkeypatch.setattr(array_passes, "_CV2_F16", cv2_casts)  # False: an OpenCV without float16 arithmetic
    for pts in _cases():
        a = pts.astype(dtype)[None]
        assert np.isfinite(a).all()
        enc = encode_points(a)
        fast = decode_points(enc, a.shape, dtype)
        _same_bits(fast, decode_points_reference(enc, a.shape, dtype))
        _same_bits(fast, a)
        assert fast.flags.c_contiguous and fast.flags.writeable


def test_point_decoder_on_every_float16_pattern() -> None:
    """NaNs, infs, subnormals and -0 in every position (z's left neighbour, the x / y predictions)."""
    rng = np.random.default_rng(1)
    a = rng.permutation(np.resize(F16_BITS, 64 * 128 * 3)).view(np.float16).reshape(1, 64, 128, 3)
    enc = encode_points(a)
    _same_bits(decode_points(enc, a.shape, np.float16), a)
    _same_bits(decode_points_reference(enc, a.shape, np.float16), a)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32])
@pytest.mark.parametrize("shape", [(512, 512), (96, 128), (8, 64), (37, 53), (3, 1024), (64, 64, 3)])
def test_blocked_running_sum_equals_cumsum(dtype, shape) -> None:
    a = np.random.default_rng(0).integers(0, np.iinfo(dtype).max, shape, dtype=np.uint64).astype(dtype)
    want = np.cumsum(a, axis=1, dtype=dtype)
    got = row_cumsum(a.copy())
    assert got.dtype == dtype
    np.testing.assert_array_equal(got, want)


def test_cv2_float_casts_equal_numpy() -> None:
    assert _cv2_float16()  # this environment's OpenCV (5.x) does float16: the fast casts are what is tested
    f16 = F16_BITS.view(np.float16).reshape(256, 256)
    # every float16 pattern but the signalling NaNs (cv2 returns them quiet)
    quiet = ~(np.isnan(f16) & ((F16_BITS.reshape(256, 256) & 0x0200) == 0))
    _same_bits(f16_to_f32(f16)[quiet], f16.astype(np.float32)[quiet])
    # float32 -> float16: every float16 midpoint (a tie: round to even), one float32 step either side, the
    # subnormal range, the overflow edge (65504 .. 65520 .. inf) and random patterns
    mid = (f16[np.isfinite(f16)].astype(np.float64)).ravel()
    mid = np.sort(mid)
    ties = ((mid[1:] + mid[:-1]) / 2).astype(np.float32)
    steps = ties.view(np.uint32)
    edge = np.array([65504.0, 65519.99, 65520.0, 65536.0, 6e-8, 5.9604645e-08, 2.98e-8, 1e-10], np.float32)
    rnd = np.random.default_rng(2).integers(0, 2**32, 2**20, dtype=np.uint64).astype(np.uint32)
    rnd = rnd[~np.isnan(rnd.view(np.float32)) | ((rnd & 0x00400000) != 0)]  # quiet NaNs only
    bits = np.concatenate(
        [steps, steps - 1, steps + 1, edge.view(np.uint32), edge.view(np.uint32) | 2**31, rnd]
    )
    f32 = bits.view(np.float32)
    f32 = f32[: f32.size // 64 * 64].reshape(-1, 64)
    with np.errstate(over="ignore"):
        _same_bits(f32_to_f16(f32), f32.astype(np.float16))


def test_image_decoder_equals_a_plain_cumsum() -> None:
    rng = np.random.default_rng(4)
    for img in (
        rng.integers(0, 256, (1, 64, 96, 3), dtype=np.uint8),
        checker_image(48, 64, 2)[None],
        np.zeros((1, 16, 16, 3), np.uint8),
    ):
        enc = encode_image(img)
        got = decode_image(enc, img.shape)
        d = np.frombuffer(Zstd().decode(memoryview(enc)[20:]), np.uint8).reshape(img.shape)
        np.testing.assert_array_equal(got, np.cumsum(d, axis=2, dtype=np.uint8))
        np.testing.assert_array_equal(got, img)


def test_zstd_decode_into_checks_the_size() -> None:
    frame = Zstd(level=3).encode(np.arange(300, dtype=np.uint16))
    np.testing.assert_array_equal(zstd_decode_into(frame, np.empty(300, np.uint16), "x"), np.arange(300))
    for n in (299, 301):
        with pytest.raises(ChunkDecodeError, match="600 bytes"):
            zstd_decode_into(frame, np.empty(n, np.uint16), "x")
    with pytest.raises(ChunkDecodeError, match="does not decode"):
        zstd_decode_into(b"not a zstd frame", np.empty(4, np.uint8), "x")


def test_finite_check_equals_isfinite() -> None:
    f16 = F16_BITS.view(np.float16)
    for v in f16:  # every float16 value, alone among finite points
        a = np.full((4, 5, 3), 1.5, np.float16)
        a[2, 3, 1] = v
        assert all_finite(a) == bool(np.isfinite(v)), v
    assert all_finite(np.zeros((0, 3), np.float16))
    for v in (np.inf, -np.inf, np.nan, 3.4e38, -0.0):
        a = np.ones((3, 4, 3), np.float32)
        a[1, 2, 0] = v
        assert all_finite(a) == bool(np.isfinite(v))


@pytest.mark.parametrize(
    "dtype, digest",
    [
        ("float16", "be9417df5d07ee2c66d9b9cc1719a7ac21ce845594ded3761866ad632ee07cf7"),
        ("float32", "dd70738c71c2b8c4d2a796431def3a1b57caac600e695bb55c69fb36aa8c7279"),
    ],
)
def test_point_encoder_bytes_are_pinned(dtype, digest) -> None:
    """Format 2 is fixed: the encoder's bytes are those of the first format-2 encoder (digests taken with it;
    a faster encoder must not move a byte, or shards written before and after would differ)."""
    import hashlib

    a = _pinhole(48, 64, "outdoor", invalid_cols=3).astype(dtype)[None]
    assert hashlib.sha256(encode_points(a)).hexdigest() == digest
