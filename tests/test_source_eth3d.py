"""ETH3D converter against analytic scenes seen through a THIN_PRISM_FISHEYE and a PINHOLE COLMAP camera."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.geometry import backproject, intrinsics_matrix
from datakit.sources import get_source
from datakit.sources.eth3d import Eth3dOptions, thin_prism_fisheye_rays
from tests.fixtures.eth3d import FISHEYE, OCCLUDED, fisheye_rays_reference, write_eth3d

# float32 depth, |P| < 6 m: |dP| < 1e-6 m; the fisheye inversion converges to < 1e-12 in normalised units.
TOL = 1e-5


def _src(root, split, **kw):
    return get_source("eth3d")(root, Eth3dOptions(split=str(split), **kw))


def _err(sample, exp):
    v = sample.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


@pytest.mark.parametrize("layout", ["official", "marigold"])
def test_decode_matches_analytic_scene(tmp_path, layout):
    info = write_eth3d(tmp_path, layout)
    src = _src(tmp_path, info["split"])
    refs = src.discover().refs
    assert sorted(r.id for r in refs) == sorted([*info["expected"], *info["missing"]])
    assert not set(info["unlisted"]) & {r.id for r in refs}  # written but not listed
    for ref in refs:
        if ref.id in info["missing"]:
            with pytest.raises(FileNotFoundError, match="DSC_0222.JPG"):
                src.load(ref)
            continue
        exp = info["expected"][ref.id]
        s = src.load(ref)
        assert np.array_equal(s.valid, np.isfinite(exp.depth) & (exp.depth > 1e-5)), ref.id
        assert not s.valid[OCCLUDED].any() and not s.sky.any()
        assert _err(s, exp) <= TOL, ref.id
        assert np.array_equal(s.image, exp.image)  # the JPEG's decoded RGB, channel order kept
        assert s.meta["layout"] == layout and s.meta["bf1"] is False and s.meta["depth_range"] == [1e-5, None]
        if exp.k_corner is None:
            assert s.intrinsics is None and s.meta["camera_model"] == "THIN_PRISM_FISHEYE"
        else:
            np.testing.assert_allclose(s.intrinsics, exp.k_corner, atol=1e-5)
            assert s.meta["camera_id"] == 2  # images.txt picks camera 2, not camera 1


def test_fisheye_inversion_matches_reference_rays():
    rays = thin_prism_fisheye_rays(FISHEYE, 24, 40)
    np.testing.assert_allclose(rays, fisheye_rays_reference(FISHEYE), atol=1e-11)


def test_wrong_conventions_break_the_match(tmp_path):
    info = write_eth3d(tmp_path, "official")
    refs = {r.id: r for r in _src(tmp_path, info["split"]).discover().refs}
    for sid in ("office/dslr/DSC_0219", "electro/dslr/DSC_9302"):  # fisheye and pinhole
        exp = info["expected"][sid]
        good = _src(tmp_path, info["split"]).load(refs[sid])
        assert _err(good, exp) <= TOL
        for wrong in ({"pixel_convention": "int-centre"}, {"depth_kind": "ray"}):
            assert _err(_src(tmp_path, info["split"], **wrong).load(refs[sid]), exp) > 100 * TOL, (sid, wrong)
    # ignoring the distortion (a pinhole through the fisheye's fx fy cx cy) is far off too
    exp = info["expected"]["office/dslr/DSC_0219"]
    pinhole = backproject(np.nan_to_num(exp.depth, posinf=0.0), intrinsics_matrix(*FISHEYE[:4]))
    v = np.isfinite(exp.depth)
    assert np.abs(pinhole[v] - exp.points[v]).max() > 100 * TOL


def test_calibration_and_size_errors_are_clear(tmp_path):
    info = write_eth3d(tmp_path, "official")
    ref = next(r for r in _src(tmp_path, info["split"]).discover().refs if r.scene == "electro")
    cams = tmp_path / "electro" / "dslr_calibration_jpg" / "cameras.txt"
    cams.write_text(cams.read_text().replace(" 40 24 28.0", " 80 48 28.0"))
    with pytest.raises(ValueError, match="image is 40x24 but camera 2 is 80x48"):
        _src(tmp_path, info["split"]).load(ref)
    other = _src(tmp_path, info["split"], calibration_dir="dslr_calibration_undistorted")
    with pytest.raises(FileNotFoundError, match="dslr_calibration_undistorted/cameras.txt"):
        other.load(next(r for r in other.discover().refs if r.scene == "electro"))


def test_failures_land_in_failures_parquet(tmp_path):
    raw = tmp_path / "raw"
    info = write_eth3d(raw, "marigold")
    corrupt = raw / "depth/office_dslr_depth/office/ground_truth_depth/dslr_images/DSC_0220.JPG"
    corrupt.write_bytes(corrupt.read_bytes()[:-8])  # truncated raw float32
    out = tmp_path / "out"
    report = convert(
        ConvertConfig(
            source="eth3d",
            src=raw,
            out=out,
            options=Eth3dOptions(split=str(info["split"])),
            use_ray=False,
            progress=False,
        )
    )
    assert (report.discovered, report.converted, report.failed) == (4, 2, 2)
    reasons = {f["id"]: f["reason"] for f in read_failures(out)}
    assert (
        "DSC_0220.JPG" in reasons["eth3d/office/dslr/DSC_0220"]
        and "bytes, expected 3840" in reasons["eth3d/office/dslr/DSC_0220"]
    )
    assert "DSC_0222.JPG" in reasons["eth3d/office/dslr/DSC_0222"]
