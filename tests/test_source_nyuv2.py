"""NYUv2 benchmark converter against analytic scenes written as the labeled .mat and as Marigold's PNGs."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from tests.fixtures.nyuv2 import (
    EIGEN_BOX,
    HOLE,
    K_CORNER,
    options,
    write_nyuv2_bts,
    write_nyuv2_mat,
    write_nyuv2_png,
    write_split,
)

# .mat: float32 metres -> |dP| <= 2^-24 * 6 m * |ray| ~ 5e-7 m. PNG: mm rounding -> |dz| <= 5e-4 m, |ray| <= 1.26.
TOL_MAT = 1e-5
TOL_PNG = 6.5e-4
TOL_BTS = 1.3e-3  # BTS truncates to whole mm: |dz| < 1e-3 m, |ray| <= 1.26


def _src(root, split, **kw):
    return get_source("nyuv2")(root, options(split, **kw))


def _err(sample, exp) -> float:
    v = sample.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


def _expected_valid(depth_m: np.ndarray) -> np.ndarray:
    box = np.zeros(depth_m.shape, bool)
    top, bottom, left, right = EIGEN_BOX
    box[top:bottom, left:right] = True
    return (depth_m > 1e-3) & (depth_m < 10.0) & box


def test_mat_layout_matches_analytic_scene(tmp_path):
    info = write_nyuv2_mat(tmp_path)
    src = _src(tmp_path, info["split"])
    refs = src.discover().refs
    assert [r.id for r in refs] == [
        "kitchen_0004/rgb/0001",
        "kitchen_0004/rgb/0002",
        "office_0005/rgb/0004",
        "office_0005/rgb/0007",  # listed, beyond the file: discovered, fails at load
    ]  # image 3 is in the file but not listed: not converted
    for ref in refs[:3]:
        exp = info["expected"][int(ref.get("index"))]
        s = src.load(ref)
        assert np.array_equal(s.image, exp.image)
        assert np.array_equal(s.valid, _expected_valid(exp.raw_m)), ref.id
        assert not s.valid[HOLE].any() and not s.sky.any()
        assert _err(s, exp) <= TOL_MAT, ref.id
        np.testing.assert_allclose(s.intrinsics, K_CORNER, atol=1e-5)
        m = s.meta
        assert m["benchmark"] == "nyuv2" and m["bf1"] is False and m["has_sharp_boundary"] is False
        assert (
            m["depth_range"] == [0.001, 10.0] and m["eval_crop"] == "eigen" and m["crop_applied_as"] == "mask"
        )
        assert m["depth_source"] == "raw" and m["scene"] == exp.scene
    with pytest.raises(ValueError, match="outside the file's 1..4"):
        src.load(refs[3])


def test_filled_depth_and_range_option(tmp_path):
    info = write_nyuv2_mat(tmp_path, listed=(2,), beyond=())
    ref = _src(tmp_path, info["split"]).discover().refs[0]
    exp = info["expected"][2]
    filled = _src(tmp_path, info["split"], depth="filled").load(ref)
    assert filled.valid[HOLE].all() and filled.meta["depth_source"] == "filled"
    assert np.array_equal(filled.valid, _expected_valid(exp.filled_m))
    cut = _src(tmp_path, info["split"], max_depth=4.5, eigen_crop=()).load(ref)
    assert np.array_equal(cut.valid, (exp.raw_m > 1e-3) & (exp.raw_m < 4.5))
    assert 0 < cut.valid.sum() < (exp.raw_m > 0).sum() and cut.meta["eval_crop"] is None


def test_png_layout_matches_and_split_is_honoured(tmp_path):
    info = write_nyuv2_png(tmp_path, listed=(1, 2, 4), missing=(4,))
    src = _src(tmp_path, info["split"])
    refs = src.discover().refs
    assert [int(r.get("index")) for r in refs] == [1, 2, 4]  # image 3 exists on disk but is not listed
    for ref in refs[:2]:
        exp = info["expected"][int(ref.get("index"))]
        s = src.load(ref)
        assert np.array_equal(s.valid, _expected_valid(exp.raw_m)), ref.id
        assert _err(s, exp) <= TOL_PNG, ref.id
    with pytest.raises(ValueError, match="rgb_0004.png"):
        src.load(refs[2])


def test_wrong_conventions_break_the_match(tmp_path):
    info = write_nyuv2_png(tmp_path, listed=(1,), missing=())
    ref = _src(tmp_path, info["split"]).discover().refs[0]
    exp = info["expected"][1]
    assert _err(_src(tmp_path, info["split"]).load(ref), exp) <= TOL_PNG
    for wrong in ({"pixel_convention": "corner"}, {"pixel_convention": "int-centre"}, {"depth_kind": "ray"}):
        assert _err(_src(tmp_path, info["split"], **wrong).load(ref), exp) > 10 * TOL_PNG, wrong


def test_splits_mat_and_scene_check(tmp_path):
    info = write_nyuv2_mat(tmp_path)
    src = _src(tmp_path, tmp_path / "splits.mat")
    assert [r.id for r in src.discover().refs] == [
        "kitchen_0004/rgb/0001",
        "kitchen_0004/rgb/0002",
        "office_0005/rgb/0004",
    ]  # scenes read from the .mat's cell array
    bad = write_split(tmp_path / "bad.txt", [("kitchen_0004", 3)])  # image 3 is an office_0005 frame
    ref = _src(tmp_path, bad).discover().refs[0]
    with pytest.raises(ValueError, match="belongs to scene 'office_0005'"):
        _src(tmp_path, bad).load(ref)
    assert info["expected"][3].scene == "office_0005"


def test_default_crop_on_wrong_size_is_a_clear_error(tmp_path):
    info = write_nyuv2_mat(tmp_path, listed=(1,), beyond=())
    src = _src(tmp_path, info["split"], eigen_crop=(45, 471, 41, 601))
    with pytest.raises(ValueError, match="eigen_crop .* does not fit the 24x40 image"):
        src.load(src.discover().refs[0])


def test_failures_land_in_failures_parquet(tmp_path):
    raw = tmp_path / "raw"
    info = write_nyuv2_png(raw, listed=(1, 2, 4), missing=(4,))
    corrupt = raw / "test" / "kitchen_0004" / "depth_0002.png"
    corrupt.write_bytes(corrupt.read_bytes()[:40])  # truncated PNG
    report = convert(
        ConvertConfig(
            source="nyuv2",
            src=raw,
            out=tmp_path / "out",
            options=options(info["split"]),
            use_ray=False,
            progress=False,
        )
    )
    assert (report.discovered, report.converted, report.failed) == (3, 1, 2)
    failures = {f["id"]: f for f in read_failures(tmp_path / "out")}
    assert set(failures) == {"nyuv2/kitchen_0004/rgb/0002", "nyuv2/office_0005/rgb/0004"}
    assert "depth_0002.png" in failures["nyuv2/kitchen_0004/rgb/0002"]["reason"]
    assert "rgb_0004.png" in failures["nyuv2/office_0005/rgb/0004"]["reason"]


@pytest.mark.parametrize("base", ["official_splits/test", "."])
def test_bts_layout_zero_based_names_and_mm_depth(tmp_path, base):
    info = write_nyuv2_bts(tmp_path, listed=(1, 2, 4), missing=(4,), base=base)
    src = _src(tmp_path, info["split"])  # auto-detected; Marigold's list, one-based
    refs = src.discover().refs
    assert [r.id for r in refs] == ["kitchen_0004/rgb/0001", "kitchen_0004/rgb/0002", "office_0005/rgb/0004"]
    prefix = "" if base == "." else f"{base}/"
    assert refs[0].files == (
        ("rgb", f"{prefix}kitchen/rgb_00000.jpg"),
        ("depth", f"{prefix}kitchen/sync_depth_00000.png"),
    )
    for ref in refs[:2]:
        exp = info["expected"][int(ref.get("index"))]
        s = src.load(ref)
        assert np.array_equal(s.valid, _expected_valid(exp.raw_m)), ref.id
        assert _err(s, exp) <= TOL_BTS, ref.id
        assert (
            _err(_src(tmp_path, info["split"], png_depth_scale=2e-4).load(ref), exp) > 0.5
        )  # TUM-style 1/5000 m units
    with pytest.raises(ValueError, match="office/rgb_00003.jpg: file not found"):
        src.load(refs[2])  # listed, not on disk: a failure naming the expected file
    # BTS's own list format gives the same images (scene = the scene-type folder)
    bts = _src(tmp_path, info["bts_split"])
    assert [r.id for r in bts.discover().refs] == ["kitchen/rgb/0001", "kitchen/rgb/0002", "office/rgb/0004"]
    np.testing.assert_array_equal(bts.load(bts.discover().refs[1]).points, src.load(refs[1]).points)


def test_bts_index_base_is_checked_and_filled_refused(tmp_path):
    info = write_nyuv2_bts(tmp_path, listed=(1, 2, 3, 4), missing=())
    wrong = write_split(tmp_path / "wrong.txt", [("kitchen_0004", 3)])  # image 3 is an office frame
    ref = _src(tmp_path, wrong).discover().refs[0]
    with pytest.raises(ValueError, match="lies in folder 'office' but the split lists scene 'kitchen_0004'"):
        _src(tmp_path, wrong).load(ref)
    with pytest.raises(ValueError, match="raw depth only"):
        _src(tmp_path, info["split"], depth="filled").discover()
    with pytest.raises(FileNotFoundError, match="layout=bts but no"):
        (tmp_path / "empty").mkdir()
        _src(tmp_path / "empty", info["split"], layout="bts").discover()


def test_accepted_layouts_are_listed():
    cls = get_source("nyuv2")
    for layout in ("nyu_depth_v2_labeled.mat", "rgb_XXXX.png", "rgb_XXXXX.jpg", "sync_depth_XXXXX.png"):
        assert layout in cls.layout
    assert "BTS" in cls.description and "Marigold" in cls.description


def test_depth_contract_refuses_implausible_depth(tmp_path):
    from datakit.raw.codecs import CodecError, write_png_u16

    info = write_nyuv2_png(tmp_path, listed=(1,), missing=())
    ref = _src(tmp_path, info["split"]).discover().refs[0]
    depth = np.full((24, 40), 3000, np.uint16)
    depth[2, 2] = 65000  # 65 m from a Kinect: another encoding (e.g. 1/5000 m units)
    write_png_u16(tmp_path / ref.file("depth"), depth)
    with pytest.raises(CodecError, match="1 of 960 values lie outside the plausible 0.001..20"):
        _src(tmp_path, info["split"]).load(ref)


def test_directory_in_place_of_the_labeled_mat(tmp_path):
    info = write_nyuv2_mat(tmp_path, listed=(1,), beyond=())
    (tmp_path / "nyu_depth_v2_labeled.mat").unlink()
    (tmp_path / "nyu_depth_v2_labeled.mat").mkdir()
    src = _src(tmp_path, info["split"], layout="mat")
    with pytest.raises(ValueError, match="nyu_depth_v2_labeled.mat: is a directory, expected a file"):
        src.load(src.discover().refs[0])
