"""Booster converter against analytic scenes in the ``train/balanced`` layout (GT disparity + OpenCV calib)."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from datakit.sources.booster import BoosterOptions
from tests.fixtures.booster import NO_GT, write_booster

# float32 disparity: relative 2^-24 on z (< 12 m) -> |dP| < 1e-6 m.
TOL = 1e-5


def _src(root, **kw):
    return get_source("booster")(root, BoosterOptions(**kw))


def _err(sample, exp):
    v = sample.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


@pytest.mark.parametrize("sub", ["", "train", "train/balanced"])
def test_decode_matches_analytic_scene(tmp_path, sub):
    info = write_booster(tmp_path)
    src = _src(tmp_path / sub if sub else tmp_path)
    refs = src.discover().refs
    assert [r.id for r in refs] == ["Bathroom/camera_00/im0", "Bottle/camera_00/im0", "Kitchen/camera_00/im0"]
    for ref in refs:
        if ref.id in info["missing"]:
            with pytest.raises(ValueError, match="disp_00.npy"):
                src.load(ref)
            continue
        exp = info["expected"][ref.id]
        s = src.load(ref)
        want = exp.mask & (exp.depth_m > 1e-3) & (exp.depth_m < 10.0)
        assert np.array_equal(s.valid, want) and not s.valid[NO_GT].any() and not s.sky.any(), ref.id
        assert _err(s, exp) <= TOL, ref.id
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, atol=1e-5)
        assert np.array_equal(s.image, exp.image)
        m = s.meta
        assert m["bf1"] is True and m["has_sharp_boundary"] is True and m["depth_range"] == [1e-3, 10.0]
        assert m["k_source"] == "proj_matL" and m["baseline_m"] == pytest.approx(0.08)
    kitchen = info["expected"]["Kitchen/camera_00/im0"]
    assert (kitchen.mask & (kitchen.depth_m >= 10.0)).any()  # the 10 m limit cuts GT pixels


def test_image_and_scene_options(tmp_path):
    write_booster(tmp_path)
    ids = [r.id for r in _src(tmp_path, images="all", scenes=("Bathroom",)).discover().refs]
    assert ids == ["Bathroom/camera_00/im0", "Bathroom/camera_00/im1"]


def test_wrong_conventions_break_the_match(tmp_path):
    info = write_booster(tmp_path)
    ref = _src(tmp_path).discover().refs[0]
    exp = info["expected"][ref.id]
    assert _err(_src(tmp_path).load(ref), exp) <= TOL
    for wrong in ({"pixel_convention": "corner"}, {"baseline_scale": 0.0011}, {"k_key": "mtxL"}):
        assert _err(_src(tmp_path, **wrong).load(ref), exp) > 10 * TOL, wrong


def test_failures_land_in_failures_parquet(tmp_path):
    raw = tmp_path / "raw"
    info = write_booster(raw)
    (raw / "train/balanced/Kitchen/calib_00-02.xml").write_text(
        "<?xml version='1.0'?><opencv_storage><baselineLR>"
    )
    out = tmp_path / "out"
    report = convert(ConvertConfig(source="booster", src=raw, out=out, use_ray=False, progress=False))
    assert (report.discovered, report.converted, report.failed) == (3, 1, 2)
    reasons = {f["id"]: f["reason"] for f in read_failures(out)}
    assert "Kitchen/calib_00-02.xml" in reasons["booster/Kitchen/camera_00/im0"]
    assert "disp_00.npy" in reasons["booster/" + info["missing"][0]]
