"""IRS converter: disparity -> planar z through f and B, per-folder baseline, principal point convention."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from datakit.sources.irs import IRSOptions, IRSSource, disparity_ratio, parse_baselines
from tests.fixtures.irs import BASELINE_BL2, H, W, centred_k, write_frame, write_irs

# float32 disparity -> z = f B / d: relative rounding ~1e-7; 1e-5 m at z = 2 m leaves room for it and is 200x
# smaller than the 2e-3 m a half-pixel principal-point shift causes (0.5 px * z / f = 0.5 * 2 / 480).
TOL_M = 1e-5


def max_err(sample, exp) -> float:
    return float(np.abs(sample.points[exp.valid].astype(np.float64) - exp.points[exp.valid]).max())


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("irs")
    return root, write_irs(root)


def test_registered_and_discovery(tree):
    root, expected = tree
    assert get_source("irs") is IRSSource
    disc = IRSSource(root).discover()
    assert [r.id for r in disc.refs] == sorted(
        expected, key=lambda i: (i.rsplit("/", 2)[0], int(i.rsplit("/", 1)[1]))
    )
    assert set(r.id for r in disc.refs) == set(expected)
    assert all(r.camera == "left" for r in disc.refs)  # IRS has no right disparity
    ref = disc.refs[0]
    assert ref.source.endswith(".exr") and ref.file("rgb").endswith(".png")


def test_points_match_analytic_scene(tree):
    root, expected = tree
    src = IRSSource(root)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref)
        assert s.image.shape == (H, W, 3) and s.image.dtype == np.uint8
        np.testing.assert_array_equal(s.valid, exp.valid)
        assert not s.sky.any()
        assert max_err(s, exp) < TOL_M, ref.id
        np.testing.assert_allclose(s.intrinsics, centred_k(480.0), atol=1e-6)
        assert s.meta["baseline_m"] == pytest.approx(BASELINE_BL2 if "_BL2" in ref.scene else 0.1)


def test_z_is_48_over_disparity(tree):
    root, expected = tree
    src = IRSSource(root)
    ref = next(r for r in src.discover().refs if r.id == "IRSDataset/Home/TestRoom/left/00001")
    s, exp = src.load(ref), expected[ref.id]
    z = s.points[..., 2][exp.valid]
    np.testing.assert_allclose(z, 48.0 / exp.disparity[exp.valid], rtol=1e-6)


def test_wrong_conventions_exceed_tolerance(tree):
    root, expected = tree
    refs = {r.id: r for r in IRSSource(root).discover().refs}
    ref = refs["IRSDataset/Home/TestRoom/left/00001"]
    exp = expected[ref.id]
    # CUT3R's int-centre reading of cx = W/2 shifts every point by half a pixel.
    assert max_err(IRSSource(root, pixel_convention="int-centre").load(ref), exp) > 100 * TOL_M
    # A _BL2 folder decoded with the default 0.1 m baseline is off by a factor of two in depth.
    bl2 = refs["IRSDataset/Home/TestRoom_BL2/left/00001"]
    wrong = IRSSource(root, baseline_by_suffix=()).load(bl2)
    assert max_err(wrong, expected[bl2.id]) > 0.5
    assert IRSSource(root, baseline_by_suffix=()).baseline_for("Home/TestRoom_BL2") == 0.1


def test_baseline_tokens():
    src = IRSSource("/nonexistent", baseline_by_suffix=("_BL2=0.2", "_NightFall_BL2=0.3"))
    assert src.baseline_for("Home/X_BL2") == 0.2
    assert src.baseline_for("Home/X_NightFall_BL2") == 0.3  # longest token wins
    assert src.baseline_for("Home/X_BL2_Dark") == 0.2
    assert src.baseline_for("Home/X_BL20") == 0.1  # a token, not a substring
    assert src.baseline_for("Home/X_Dark") == 0.1
    with pytest.raises(ValueError, match="TOKEN=METRES"):
        parse_baselines(("_BL2",))
    with pytest.raises(ValueError, match="TOKEN=METRES"):
        parse_baselines(("_BL2=-1",))


def test_exclude_suffix_lists_exclusions(tree):
    root, expected = tree
    disc = IRSSource(root, exclude_suffixes=("_BL2",)).discover()
    assert all("_BL2" not in r.scene for r in disc.refs)
    assert len(disc.excluded) == 2 and all("exclude_suffixes" in e.reason for e in disc.excluded)


def test_disparity_ratio_reveals_baseline(tree):
    root, _ = tree
    ratio = disparity_ratio(root, "IRSDataset/Home/TestRoom", "IRSDataset/Home/TestRoom_BL2")
    assert ratio == pytest.approx(BASELINE_BL2 / 0.1, rel=1e-6)
    assert np.isnan(disparity_ratio(root, "IRSDataset/Home/TestRoom", "IRSDataset/Office/Desk"))


def test_wide_fov_scene_with_focal_option(tmp_path):
    # f = 16 px shows the tilted wall and the box edges, so depth varies across the image.
    exp = write_frame(tmp_path / "Store" / "Wide", "00003", focal=16.0)
    assert np.ptp(exp.points[..., 2][exp.valid]) > 0.5
    src = IRSSource(tmp_path, IRSOptions(focal_px=16.0))
    (ref,) = src.discover().refs
    s = src.load(ref)
    np.testing.assert_array_equal(s.valid, exp.valid)
    err = np.abs(s.points[exp.valid] - exp.points[exp.valid]).max()
    assert err < 1e-5 * np.abs(exp.points[exp.valid]).max()


def test_corrupt_disparity_lands_in_failures(tmp_path):
    expected = write_irs(tmp_path / "raw")
    bad = tmp_path / "raw" / "IRSDataset" / "Office" / "Desk" / "d_12.exr"
    bad.write_bytes(bad.read_bytes()[:60])
    report = convert(
        ConvertConfig(source="irs", src=tmp_path / "raw", out=tmp_path / "out", use_ray=False, progress=False)
    )
    assert report.discovered == len(expected)
    assert report.failed == 1 and report.converted == len(expected) - 1
    (failure,) = read_failures(tmp_path / "out")
    assert failure["source"] == "IRSDataset/Office/Desk/d_12.exr"
    assert "d_12.exr" in failure["reason"]


def test_missing_rgb_and_size_mismatch_raise(tmp_path):
    write_frame(tmp_path / "Home" / "R", "00001")
    (tmp_path / "Home" / "R" / "l_00001.png").unlink()
    src = IRSSource(tmp_path)
    (ref,) = src.discover().refs
    with pytest.raises(Exception, match="l_00001.png"):
        src.load(ref)
    write_frame(tmp_path / "Home" / "S", "00001")
    from datakit.raw.codecs import write_png_rgb

    write_png_rgb(tmp_path / "Home" / "S" / "l_00001.png", np.zeros((H, W + 2, 3), np.uint8))
    ref = next(r for r in IRSSource(tmp_path).discover().refs if r.scene == "Home/S")
    with pytest.raises(ValueError, match="disparity"):
        src.load(ref)


def test_empty_root_is_fine_but_missing_root_raises(tmp_path):
    assert IRSSource(tmp_path).discover().refs == []
    with pytest.raises(FileNotFoundError):
        IRSSource(Path(tmp_path) / "nope").discover()
