"""UrbanSyn converter against analytic scenes written as EXR (metres / 1e5), trainId sky, mm camera metadata."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources.urbansyn import UrbanSynOptions, UrbanSynSource
from tests.fixtures.urbansyn import FOCAL_MM, SENSOR_H_MM, SENSOR_W_MM, write_urbansyn

# float32 EXR of metres / 1e5: relative error ~1e-7, i.e. < 1e-5 m at 80 m.
TOL_M = 1e-4


def _max_err(sample, exp) -> float:
    v = exp.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


@pytest.mark.parametrize("kind", ["z", "ray"])
def test_decode_matches_analytic_scene_and_kind_discriminates(tmp_path, kind):
    expected = write_urbansyn(tmp_path, depth_kind=kind)
    other = "ray" if kind == "z" else "z"
    src = UrbanSynSource(tmp_path, UrbanSynOptions(depth_kind=kind))
    wrong = UrbanSynSource(tmp_path, UrbanSynOptions(depth_kind=other))
    refs = src.discover().refs
    assert [r.frame for r in refs] == ["0001", "0002"]
    assert refs[1].file("depth") == "depth/depth_0002.exr.1"  # the .exr.1 fallback
    for ref in refs:
        exp = expected[ref.frame]
        s = src.load(ref)
        assert np.array_equal(s.sky, exp.sky) and np.array_equal(s.valid, exp.valid)
        assert _max_err(s, exp) <= TOL_M
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, rtol=1e-6)
        assert _max_err(wrong.load(ref), exp) > 100 * TOL_M  # planar vs ray is a discriminating choice


def test_wrong_pixel_convention_and_scale_break_the_match(tmp_path):
    expected = write_urbansyn(tmp_path, ids=("0001",))
    ref = UrbanSynSource(tmp_path).discover().refs[0]
    for opts in (UrbanSynOptions(pixel_convention="int-centre"), UrbanSynOptions(depth_scale=1e4)):
        assert _max_err(UrbanSynSource(tmp_path, opts).load(ref), expected["0001"]) > 100 * TOL_M


def test_camera_from_options_when_metadata_is_missing(tmp_path):
    expected = write_urbansyn(tmp_path, ids=("0001",), with_camera=False, ss_channels=3)
    ref = UrbanSynSource(tmp_path).discover().refs[0]
    with pytest.raises(FileNotFoundError, match="camera_metadata.json"):
        UrbanSynSource(tmp_path).load(ref)
    opts = UrbanSynOptions(
        focal_length_mm=FOCAL_MM, sensor_width_mm=SENSOR_W_MM, sensor_height_mm=SENSOR_H_MM
    )
    s = UrbanSynSource(tmp_path, opts).load(ref)
    assert _max_err(s, expected["0001"]) <= TOL_M
    assert np.array_equal(s.sky, expected["0001"].sky)  # 3-channel ss read through channel 0


def test_max_depth_option_marks_far_pixels_invalid_not_sky(tmp_path):
    expected = write_urbansyn(tmp_path, ids=("0001",))
    ref = UrbanSynSource(tmp_path).discover().refs[0]
    s = UrbanSynSource(tmp_path, UrbanSynOptions(max_depth_m=20.0)).load(ref)
    exp = expected["0001"]
    far = exp.valid & (exp.points[..., 2] > 20.0)
    assert far.any() and not s.valid[far].any() and not s.sky[far].any()


def test_corrupt_exr_lands_in_failures(tmp_path):
    raw = tmp_path / "raw"
    write_urbansyn(raw, ids=("0001", "0002"), exr1_ids=())
    (raw / "depth" / "depth_0002.exr").write_bytes(b"not an exr at all")
    report = convert(
        ConvertConfig(source="urbansyn", src=raw, out=tmp_path / "out", use_ray=False, progress=False)
    )
    assert (report.converted, report.failed) == (1, 1)
    failures = read_failures(tmp_path / "out")
    assert "depth_0002.exr" in failures[0]["reason"]
