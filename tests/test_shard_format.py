"""Shard format 2's chunk codecs (datakit.format.shard_codecs): bit-exact on every input, small on point maps, and
the conversion options that choose them (point dtype, image codec) recorded in the manifest."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datakit.convert import engine as conv
from datakit.format import manifest as mf
from datakit.format.shard_codecs import (
    ChunkDecodeError,
    ImageCodecSpec,
    decode_image,
    decode_points,
    encode_image,
    encode_points,
)
from datakit.format.shards import ShardReader
from datakit.geometry import backproject, intrinsics_from_fov
from datakit.sources import get_source
from tests.analytic_scene import checker_image, render


def _bits(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint8)


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_points_codec_is_bit_exact_on_any_values(dtype) -> None:
    rng = np.random.default_rng(3)
    cases = [
        (rng.standard_normal((1, 17, 9, 3)) * 50).astype(dtype),
        np.zeros((1, 4, 6, 3), dtype),
        rng.integers(0, 2**16 if dtype == np.float16 else 2**32, (1, 5, 7, 3), dtype=np.uint64)
        .astype(np.uint16 if dtype == np.float16 else np.uint32)
        .view(dtype),  # every bit pattern: NaNs, infs, subnormals, -0
    ]
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-8, -65504.0], dtype)
    cases.append(np.resize(special, (1, 3, 7, 3)))
    for a in cases:
        back = decode_points(encode_points(a), a.shape, a.dtype)
        assert back.dtype == a.dtype and back.shape == a.shape
        np.testing.assert_array_equal(_bits(back), _bits(a))


def test_points_codec_on_a_pinhole_scene_is_small_and_exact() -> None:
    h, w = 96, 128
    k = intrinsics_from_fov(w, h, 70.0)
    scene = render(k, h, w, "outdoor")
    z = np.where(scene.sky, 0.0, scene.z)
    pts = backproject(z, k, "z").astype(np.float16)[None]
    enc = encode_points(pts)
    np.testing.assert_array_equal(_bits(decode_points(enc, pts.shape, pts.dtype)), _bits(pts))
    # x from z * x/z per column, y from z * y/z per row: a rounding step or two, not the full value
    assert len(enc) < 0.2 * pts.nbytes, len(enc) / pts.nbytes


def test_image_codec_lossless_and_jpeg() -> None:
    rng = np.random.default_rng(0)
    for img in (rng.integers(0, 256, (1, 13, 11, 3), dtype=np.uint8), checker_image(32, 48, 1)[None]):
        np.testing.assert_array_equal(decode_image(encode_image(img), img.shape), img)
    smooth = np.repeat(np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None], 48, 0)[None].repeat(3, -1)
    jpg = decode_image(encode_image(smooth, ImageCodecSpec.parse("jpeg:95")), smooth.shape)
    assert jpg.shape == smooth.shape and np.abs(jpg.astype(int) - smooth).max() <= 8
    with pytest.raises(ValueError, match="jpeg:Q"):
        ImageCodecSpec.parse("webp")
    with pytest.raises(ValueError, match="1..100"):
        ImageCodecSpec.parse("jpeg:0")
    assert str(ImageCodecSpec.parse("JPEG:80")) == "jpeg:80" and str(ImageCodecSpec.parse(None)) == "lossless"


def test_foreign_or_truncated_chunks_fail_to_decode() -> None:
    pts = np.ones((1, 4, 5, 3), np.float16)
    enc = encode_points(pts)
    with pytest.raises(ChunkDecodeError, match="does not match"):
        decode_points(enc, (1, 4, 6, 3), np.float16)
    with pytest.raises(ChunkDecodeError, match="does not match"):
        decode_points(enc, pts.shape, np.float32)
    with pytest.raises(ChunkDecodeError):
        decode_points(enc[:10], pts.shape, np.float16)
    img = np.zeros((1, 4, 5, 3), np.uint8)
    with pytest.raises(ChunkDecodeError):
        decode_image(encode_image(img), (1, 5, 4, 3))


def test_conversion_options_are_recorded_and_used(tmp_path: Path) -> None:
    from tests.test_shards_convert import _cfg  # the toy source (registered on import)

    out = tmp_path / "out"
    conv.convert(_cfg(tmp_path, options={"n": "4"}, points_dtype="float32", image_codec="jpeg:90"))
    meta = mf.manifest_metadata(out)
    assert meta["points_dtype"] == "float32" and meta["image_codec"] == "jpeg:90"
    assert meta["shard_format_version"] == "2"
    row = mf.read_manifest(out).to_pylist()[0]
    image, points, _ = ShardReader(out).read(row["shard"], row["group"], row["index"])
    assert points.dtype == np.float32 and row["points_dtype"] == "float32"
    original = checker_image(row["height"], row["width"], int(row["frame"]))
    assert not np.array_equal(image, original)  # lossy, as asked
    assert np.abs(image.astype(int) - original).mean() < 40
    with pytest.raises(RuntimeError, match="different conversion"):
        conv.convert(_cfg(tmp_path, options={"n": "4"}))  # same out, default storage: refused
    with pytest.raises(ValueError, match="float16, float32"):
        conv.convert(_cfg(tmp_path / "b", options={"n": "4"}, points_dtype="float64"))
    default = conv.convert(_cfg(tmp_path / "c", options={"n": "2"}))
    assert mf.manifest_metadata(default.out)["points_dtype"] == "float16"
    assert mf.manifest_metadata(default.out)["image_codec"] == "lossless"


BENCHMARKS = ("nyuv2", "kitti", "diode", "eth3d", "hammer", "ibims1", "booster")


def test_benchmark_converters_default_to_float32_points() -> None:
    for name in BENCHMARKS:
        assert get_source(name).points_dtype == "float32", name
    assert get_source("procedural").points_dtype == "float16"
    cfg = conv.ConvertConfig("kitti", ".", ".")
    assert conv.shard_storage(cfg, get_source("kitti")(".")).get("points_dtype") == "float32"
    cfg = conv.ConvertConfig("kitti", ".", ".", points_dtype="float16")
    assert conv.shard_storage(cfg, get_source("kitti")(".")).get("points_dtype") == "float16"


def test_cli_flags_reach_the_shards(tmp_path: Path, capsys) -> None:
    from datakit.cli import main
    from tests.test_shards_convert import ToySource  # noqa: F401 - registers the toy source

    out = tmp_path / "cli"
    argv = ["convert", "_toy", "--src", str(tmp_path), "--out", str(out), "--no-ray", "--quiet"]
    assert main([*argv, "--points-dtype", "float32", "--image-codec", "jpeg:80", "--option", "n=2"]) == 0
    meta = mf.manifest_metadata(out)
    assert (meta["points_dtype"], meta["image_codec"]) == ("float32", "jpeg:80")
    assert main([*argv[:-3], str(tmp_path / "bad"), "--no-ray", "--quiet", "--image-codec", "webp"]) == 2
    assert "image codec 'webp'" in capsys.readouterr().err
