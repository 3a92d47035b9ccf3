"""Virtual KITTI 2 converter against analytic scenes written in the dataset's encoding (cm planar z PNG)."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.raw.codecs import write_png_rgb, write_png_u8, write_png_u16
from datakit.sources import get_source
from datakit.sources.vkitti2 import VKitti2Options
from tests.fixtures.vkitti2 import CLASS_SKY_PIXEL, FAR_PIXEL, write_vkitti2

# Centimetre quantisation: |dz| <= 0.005 m, so |dP| <= 0.005 * |ray| (|ray| <= 1.3 for these cameras) + float32.
TOL_M = 0.0066


def _source(root, **opts):
    cls = get_source("vkitti2")
    return cls(root, VKitti2Options(**opts))


def _max_err(sample, exp) -> float:
    v = exp.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


@pytest.mark.parametrize("tars", [False, True], ids=["merged", "tar-folders"])
def test_decode_matches_analytic_scene(tmp_path, tars):
    expected = write_vkitti2(tmp_path, tars=tars)
    src = _source(tmp_path)
    refs = src.discover().refs
    assert sorted(r.id for r in refs) == sorted(expected)  # all scenes, variations, both cameras, all frames
    assert len(refs) == 2 * 2 * 2
    for ref in refs:
        exp = expected[ref.id]
        s = src.load(ref)
        assert s.image.shape == (24, 40, 3)
        assert np.array_equal(s.sky, exp.sky), ref.id
        assert np.array_equal(s.valid, exp.valid), ref.id
        assert _max_err(s, exp) <= TOL_M, ref.id
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, atol=1e-5)
        assert s.meta["counters"]["sky_sentinel_disagree_px"] == exp.disagree
        assert s.meta["camera"] == ref.camera and s.meta["variation"] in ("clone", "fog")


def test_wrong_pixel_convention_breaks_the_match(tmp_path):
    expected = write_vkitti2(tmp_path, scenes=(("Scene01", "clone"),), cameras=(0,), frames=(0,))
    ref = _source(tmp_path).discover().refs[0]
    good = _source(tmp_path).load(ref)
    bad = _source(tmp_path, pixel_convention="corner").load(ref)
    assert _max_err(good, expected[ref.id]) <= TOL_M
    assert _max_err(bad, expected[ref.id]) > 10 * TOL_M


def test_wrong_unit_breaks_the_match(tmp_path):
    expected = write_vkitti2(tmp_path, scenes=(("Scene01", "clone"),), cameras=(0,), frames=(0,))
    ref = _source(tmp_path).discover().refs[0]
    bad = _source(tmp_path, depth_scale=0.001).load(ref)
    assert _max_err(bad, expected[ref.id]) > 10 * TOL_M


def test_without_class_map_the_sentinel_gives_sky(tmp_path):
    write_vkitti2(tmp_path, scenes=(("Scene01", "clone"),), cameras=(0,), frames=(0,))
    next(tmp_path.glob("Scene01/clone/frames/classSegmentation/Camera_0/*.png")).unlink()
    src = _source(tmp_path)
    ref = src.discover().refs[0]
    assert not ref.has_file("class")
    s = src.load(ref)
    assert s.sky[FAR_PIXEL] and not s.sky[CLASS_SKY_PIXEL] and s.valid[CLASS_SKY_PIXEL]
    assert s.meta["sky_source"] == "sentinel" and s.meta["counters"] == {"frames_sky_from_sentinel": 1}


def test_camera_filter_and_missing_intrinsics_row(tmp_path):
    write_vkitti2(tmp_path, scenes=(("Scene01", "clone"),), frames=(0,))
    src = _source(tmp_path, cameras=("Camera_1",))
    refs = src.discover().refs
    assert [r.camera for r in refs] == ["Camera_1"]
    intr = tmp_path / "Scene01/clone/intrinsic.txt"
    intr.write_text("frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]\n0 0 30 31 18.3 10.6\n")
    with pytest.raises(ValueError, match="no row for frame 0 camera 1"):
        _source(tmp_path, cameras=("Camera_1",)).load(refs[0])


def test_corrupt_depth_lands_in_failures(tmp_path):
    raw = tmp_path / "raw"
    write_vkitti2(raw, tars=True, scenes=(("Scene01", "clone"),), cameras=(0,), frames=(0, 1))
    bad = raw / "vkitti_2.0.3_depth/Scene01/clone/frames/depth/Camera_0/depth_00001.png"
    bad.write_bytes(bad.read_bytes()[:40])
    report = convert(
        ConvertConfig(source="vkitti2", src=raw, out=tmp_path / "out", use_ray=False, progress=False)
    )
    assert (report.converted, report.failed) == (1, 1)
    assert report.counters["sky_sentinel_disagree_px"] == 2
    failures = read_failures(tmp_path / "out")
    assert len(failures) == 1 and "depth_00001.png" in failures[0]["reason"]
    assert failures[0]["id"] == "vkitti2/Scene01_clone/Camera_0/00001"


def test_documented_minimal_example(tmp_path):
    """datasets.md sec. 3: K = (5, 5, 2.5, 1.5) int-centre, pixel (r=1, c=0) = 1000 cm -> (-5, -1, 10) m."""
    sv = tmp_path / "Scene01" / "clone"
    depth = np.full((4, 6), 1000, np.uint16)
    depth[0] = 65535
    depth[3, 5] = 0
    labels = np.zeros((4, 6, 3), np.uint8)
    labels[0] = (90, 200, 255)
    write_png_rgb(
        sv / "frames/rgb/Camera_0/rgb_00000.jpg", np.zeros((4, 6, 3), np.uint8)
    )  # PNG bytes: decodes
    write_png_u16(sv / "frames/depth/Camera_0/depth_00000.png", depth)
    write_png_u8(sv / "frames/classSegmentation/Camera_0/classgt_00000.png", labels)
    (sv / "intrinsic.txt").write_text("frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]\n0 0 5.0 5.0 2.5 1.5\n")
    src = _source(tmp_path)
    s = src.load(src.discover().refs[0])
    np.testing.assert_allclose(s.points[1, 0], [-5.0, -1.0, 10.0], atol=1e-5)
    assert s.sky[0].all() and not s.sky[1:].any() and not s.valid[3, 5] and s.valid[1:].sum() == 17
    np.testing.assert_allclose(s.intrinsics[:2, 2], [3.0, 2.0])  # corner convention: +0.5 px
    assert s.meta["counters"]["sky_sentinel_disagree_px"] == 0
