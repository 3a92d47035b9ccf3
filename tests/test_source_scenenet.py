"""SceneNet-RGBD converter against analytic scenes written in the dataset's encoding (uint16 mm ray length)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from datakit.sources.scenenet import SceneNetOptions, read_background_ids
from tests.fixtures.scenenet import (
    WINDOW_DEPTH_PIXEL,
    ZERO_PIXEL,
    write_dataset,
    write_protobuf,
    write_trajectory,
)

# Millimetre rounding: |d - d_true| <= 0.5 mm along the unit ray, so |dP| <= 0.5 mm; plus float32 rounding.
TOL_M = 0.0005 + 1e-6


def _source(root, **opts):
    return get_source("scenenet")(root, SceneNetOptions(**opts))


def _max_err(sample, exp) -> float:
    v = exp.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


def test_decode_matches_analytic_scene(tmp_path):
    expected = write_dataset(tmp_path)
    src = _source(tmp_path)
    refs = src.discover().refs
    assert [r.id for r in refs] == [f"{s}/cam0/{n}" for s in sorted(expected) for n in sorted(expected[s])]
    for ref in refs:
        exp = expected[ref.scene][int(ref.frame)]
        s = src.load(ref).validate()
        assert s.image.shape == (24, 40, 3) and s.image.dtype == np.uint8
        assert np.array_equal(s.valid, exp.valid), ref.id
        assert not s.sky.any(), "default: BACKGROUND is invalid, not sky"
        assert _max_err(s, exp) <= TOL_M, ref.id
        # 60 x 45 degree FoV, corner convention: fx = 20/tan30, fy = 12/tan22.5, c = (20, 12).
        k = np.array([[20 / np.tan(np.pi / 6), 0, 20], [0, 12 / np.tan(np.pi / 8), 12], [0, 0, 1]])
        np.testing.assert_allclose(s.intrinsics, k, rtol=1e-6)
        c = s.meta["counters"]
        assert c["background_px"] == exp.window.sum() and c["background_nonzero_depth_px"] == 1
        assert c["zero_depth_px"] == exp.window.sum()  # window minus its depth pixel, plus ZERO_PIXEL
        assert s.meta["background_from"] == "protobuf"
    assert {r.hw for r in refs} == {(24, 40)}  # sniffed from the PNG header at discovery


def test_official_fov_intrinsics_at_full_resolution(tmp_path):
    write_trajectory(tmp_path / "0" / "1", frames=(0,), h=240, w=320)
    s = _source(tmp_path).load(_source(tmp_path).discover().refs[0])
    # camera_pose_and_intrinsics_example.py: 277.13, 289.71, 160, 120.
    np.testing.assert_allclose(
        s.intrinsics[[0, 1, 0, 1], [0, 1, 2, 2]], [277.1281, 289.7056, 160, 120], atol=1e-3
    )


@pytest.mark.parametrize(
    "wrong",
    [{"depth_kind": "z"}, {"pixel_convention": "int-centre"}, {"fov_y_deg": 40.0}, {"depth_scale": 0.0011}],
    ids=["depth-as-z", "int-centre", "paper-40deg-vfov", "scale"],
)
def test_wrong_convention_breaks_the_match(tmp_path, wrong):
    exp = write_trajectory(tmp_path / "val" / "0" / "0", frames=(0,))[0]
    ref = _source(tmp_path).discover().refs[0]
    assert _max_err(_source(tmp_path).load(ref), exp) <= TOL_M
    assert _max_err(_source(tmp_path, **wrong).load(ref), exp) > 10 * TOL_M


def test_background_as_sky_option(tmp_path):
    exp = write_trajectory(tmp_path / "0" / "0", frames=(0,))[0]
    src = _source(tmp_path, background="sky")
    s = src.load(src.discover().refs[0]).validate()
    assert np.array_equal(s.sky, exp.window)  # the whole window, the pixel with a depth value included
    assert s.sky[WINDOW_DEPTH_PIXEL] and not s.valid[WINDOW_DEPTH_PIXEL]
    assert np.array_equal(s.valid, exp.valid) and not s.valid[ZERO_PIXEL] and not s.sky[ZERO_PIXEL]


def test_background_ids_without_protobuf_come_from_the_option(tmp_path):
    exp = write_trajectory(tmp_path / "0" / "0", frames=(0,), background_id=4)[0]
    wrong = _source(tmp_path)  # default id 0 is geometry here: the window is then only depth-0 invalid
    s = wrong.load(wrong.discover().refs[0])
    assert s.meta["background_from"] == "option"
    assert s.valid[WINDOW_DEPTH_PIXEL] and not np.array_equal(s.valid, exp.valid)
    right = _source(tmp_path, background_instance_ids=(4,))
    s = right.load(right.discover().refs[0])
    assert np.array_equal(s.valid, exp.valid) and s.meta["background_ids"] == [4]
    # Option strings as the CLI passes them.
    opts = get_source("scenenet").Options
    from datakit.sources import parse_options

    assert parse_options(opts, {"background_instance_ids": "4,7"}).background_instance_ids == (4, 7)


@pytest.mark.parametrize("level", ["dataset", "split", "part", "trajectory"])
def test_layout_variants_give_the_same_samples(tmp_path, level):
    expected = write_dataset(tmp_path / "raw")
    src_dir = {
        "dataset": tmp_path / "raw",
        "split": tmp_path / "raw" / "val",
        "part": tmp_path / "raw" / "val" / "0",
        "trajectory": tmp_path / "raw" / "val" / "0" / "0",
    }[level]
    if level != "dataset":  # the val protobuf beside the split root's content
        shutil.copy(tmp_path / "raw" / "scenenet_rgbd_val.pb", src_dir / "scenenet_rgbd_val.pb")
    split = "" if level == "dataset" else "val"
    src = _source(src_dir, split=split)
    refs = src.discover().refs
    scenes = sorted(expected) if level == "dataset" else ["val/0/0"]
    assert sorted({r.scene for r in refs}) == scenes
    for ref in refs:
        exp = expected[ref.scene][int(ref.frame)]
        s = src.load(ref)
        assert np.array_equal(s.valid, exp.valid), (level, ref.id)
        assert _max_err(s, exp) <= TOL_M


def test_protobuf_split_ambiguity_is_an_error(tmp_path):
    write_dataset(tmp_path / "raw")
    loose = tmp_path / "loose"  # a trajectory outside any train/ or val/ folder, both protobufs beside it
    shutil.copytree(tmp_path / "raw" / "val" / "0" / "0", loose / "0" / "0")
    for name in ("scenenet_rgbd_val.pb", "scenenet_rgbd_train_0.pb"):
        shutil.copy(tmp_path / "raw" / name, loose / name)
    with pytest.raises(ValueError, match="different BACKGROUND ids"):
        _source(loose).discover()  # both list 0/0 and the split is unknown
    refs = _source(loose, split="val").discover().refs
    assert refs[0].get("background_ids") == (3,) and refs[0].scene == "val/0/0"
    refs = _source(loose, split="train").discover().refs
    assert refs[0].get("background_ids") == (0,) and refs[0].scene == "train/0/0"


def test_protobuf_reader(tmp_path):
    p = tmp_path / "x.pb"
    write_protobuf(p, {"0/223": 0, "3/17": 12, "4/1": -2})
    assert read_background_ids(str(p)) == {"0/223": (0,), "3/17": (12,), "4/1": (-2,)}
    bad = tmp_path / "bad.pb"
    bad.write_bytes(p.read_bytes()[:-7])
    with pytest.raises(ValueError, match="bad.pb: truncated protobuf"):
        read_background_ids(str(bad))


def test_corrupt_and_missing_files_land_in_failures(tmp_path):
    raw = tmp_path / "raw"
    write_dataset(raw)
    (raw / "val/0/0/depth/25.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    (raw / "train/0/0/photo/25.jpg").unlink()
    report = convert(
        ConvertConfig(source="scenenet", src=raw, out=tmp_path / "out", use_ray=False, progress=False)
    )
    assert report.discovered == 6 and report.converted == 4 and report.failed == 2
    failures = {f["id"]: f for f in read_failures(tmp_path / "out")}
    assert set(failures) == {"scenenet/val/0/0/cam0/25", "scenenet/train/0/0/cam0/25"}
    assert "val/0/0/depth/25.png" in failures["scenenet/val/0/0/cam0/25"]["reason"]
    assert "train/0/0/photo/25.jpg" in failures["scenenet/train/0/0/cam0/25"]["reason"]
    assert report.counters["background_nonzero_depth_px"] == 4


def test_missing_instance_map(tmp_path):
    exp = write_trajectory(tmp_path / "val" / "0" / "0", frames=(0,))[0]
    (tmp_path / "val/0/0/instance/0.png").unlink()
    ref = _source(tmp_path).discover().refs[0]
    with pytest.raises(Exception, match="instance/0.png"):
        _source(tmp_path).load(ref)
    s = _source(tmp_path, require_instance=False).load(ref)  # BACKGROUND unknown: only depth 0 is invalid
    assert s.meta["background_from"] == "none"
    assert s.valid[WINDOW_DEPTH_PIXEL] and np.array_equal(s.valid | exp.window, exp.valid | exp.window)
