"""KITTI Eigen-test converter against analytic outdoor scenes in the raw + annotated-depth layout."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_excluded, read_failures
from datakit.geometry import crop_intrinsics
from datakit.sources import get_source
from datakit.sources.kitti import EVAL_CROPS
from tests.fixtures.kitti import KB_HW, options, write_kitti

# value/256 m rounding: |dz| <= 1/512 m; |ray| <= 1.3 for these cameras; float32 at 80 m adds ~5e-6.
TOL = 2.6e-3
TOP, LEFT = 24 - KB_HW[0], (40 - KB_HW[1]) // 2


def _src(root, split, **kw):
    return get_source("kitti")(root, options(split, **kw))


def _crop(a):
    return a[TOP : TOP + KB_HW[0], LEFT : LEFT + KB_HW[1]]


def _eval_mask(hw, name):
    top, bottom, left, right = EVAL_CROPS[name]
    h, w = hw
    m = np.zeros(hw, bool)
    m[int(top * h) : int(bottom * h), int(left * w) : int(right * w)] = True
    return m


def _err(sample, points):
    v = sample.valid
    return float(np.abs(sample.points[v].astype(np.float64) - points[v]).max())


def test_discovery_honours_the_split(tmp_path):
    info = write_kitti(tmp_path)
    d = _src(tmp_path, info["split"]).discover()
    assert sorted(r.id for r in d.refs) == sorted([*info["expected"], *info["missing"]])
    assert [e.path for e in d.excluded] == info["excluded"] and "652" in d.excluded[0].reason
    assert not any("0000000077" in r.id for r in d.refs)  # on disk, not listed
    train = next(r for r in d.refs if r.id in info["expected"] and r.scene.startswith("2011_09_26"))
    assert (
        train.file("depth").startswith("train/") and train.file("calib") == "2011_09_26/calib_cam_to_cam.txt"
    )


def test_kb_crop_and_eigen_mask_match_analytic_scene(tmp_path):
    info = write_kitti(tmp_path)
    src = _src(tmp_path, info["split"])
    for ref in src.discover().refs:
        if ref.id not in info["expected"]:
            continue
        exp = info["expected"][ref.id]
        s = src.load(ref)
        assert s.image.shape == (*KB_HW, 3) and np.array_equal(s.image, _crop(exp.image))
        depth = _crop(exp.depth_m)
        want = (depth > 1e-5) & (depth < 80.0) & _eval_mask(KB_HW, "eigen")
        assert np.array_equal(s.valid, want), ref.id
        assert 20 < s.valid.sum() < want.size and not s.sky.any()
        assert _err(s, _crop(exp.points)) <= TOL, ref.id
        np.testing.assert_allclose(s.intrinsics, crop_intrinsics(exp.k_corner, TOP, LEFT), atol=1e-4)
        assert s.meta["kb_crop"] == [TOP, LEFT, *KB_HW] and s.meta["eval_crop"] == "eigen"
        assert s.meta["crop_applied_as"] == {"kb": "image crop", "eval": "mask"}
        assert s.meta["depth_range"] == [1e-5, 80.0] and s.meta["bf1"] is False


def test_no_crop_garg_and_range_options(tmp_path):
    info = write_kitti(tmp_path)
    sid = "2011_10_03_drive_0047_sync/image_02/0000000448"
    exp = info["expected"][sid]
    ref = next(r for r in _src(tmp_path, info["split"]).discover().refs if r.id == sid)
    full = _src(tmp_path, info["split"], kb_crop=False, eval_crop="none").load(ref)
    assert full.image.shape == (24, 40, 3) and full.meta["kb_crop"] is None and full.meta["eval_crop"] is None
    assert np.array_equal(full.valid, exp.depth_m > 0)
    assert _err(full, exp.points) <= TOL
    np.testing.assert_allclose(full.intrinsics, exp.k_corner, atol=1e-4)
    garg = _src(tmp_path, info["split"], eval_crop="garg").load(ref)
    assert np.array_equal(garg.valid, (_crop(exp.depth_m) > 0) & _eval_mask(KB_HW, "garg"))
    near = _src(tmp_path, info["split"], kb_crop=False, eval_crop="none", max_depth=10.0).load(ref)
    assert (
        np.array_equal(near.valid, (exp.depth_m > 0) & (exp.depth_m < 10.0))
        and near.valid.sum() < full.valid.sum()
    )


def test_wrong_conventions_break_the_match(tmp_path):
    info = write_kitti(tmp_path)
    sid = "2011_09_26_drive_0002_sync/image_02/0000000069"
    ref = next(r for r in _src(tmp_path, info["split"]).discover().refs if r.id == sid)
    pts = _crop(info["expected"][sid].points)
    assert _err(_src(tmp_path, info["split"]).load(ref), pts) <= TOL
    for wrong in ({"pixel_convention": "corner"}, {"depth_scale": 1 / 255}, {"depth_kind": "ray"}):
        assert _err(_src(tmp_path, info["split"], **wrong).load(ref), pts) > 10 * TOL, wrong


def test_split_focal_must_match_the_calibration(tmp_path):
    info = write_kitti(tmp_path)
    text = info["split"].read_text().replace(" 27.0", " 721.5377")
    info["split"].write_text(text)
    ref = next(r for r in _src(tmp_path, info["split"]).discover().refs if "0047" in r.id)
    with pytest.raises(ValueError, match="differs from the split's focal 721.5377"):
        _src(tmp_path, info["split"]).load(ref)
    assert _src(tmp_path, info["split"], check_split_focal=False).load(ref).valid.any()


def test_failures_land_in_failures_parquet(tmp_path):
    raw = tmp_path / "raw"
    info = write_kitti(raw)
    corrupt = raw / "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000054.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
    out = tmp_path / "out"
    report = convert(
        ConvertConfig(
            source="kitti", src=raw, out=out, options=options(info["split"]), use_ray=False, progress=False
        )
    )
    assert (report.discovered, report.converted, report.failed, report.excluded) == (4, 2, 2, 1)
    failures = {f["id"]: f for f in read_failures(out)}
    bad = "kitti/2011_09_26_drive_0002_sync/image_02/0000000054"
    assert "0000000054.png" in failures[bad]["reason"] and failures[bad]["source"].endswith("0000000054.png")
    assert "kitti/" + info["missing"][0] in failures
    assert [e["path"] for e in read_excluded(out)] == info["excluded"]
