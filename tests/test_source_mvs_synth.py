"""MVS-Synth converter: float32 EXR planar depth, +inf sky, per-frame JSON intrinsics, GTA-unit scale option."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from datakit.sources.mvs_synth import MVSSynthSource
from tests.fixtures.mvs_synth import INTRINSICS, H, W, write_broken_gtav540, write_mvs_synth

# float32 depth (relative rounding 6e-8) through exact rays: 1e-6 of the norm; a half-pixel shift of the
# principal point moves points by 0.5 / 22 ~ 2.3e-2 of z.
REL_TOL = 1e-6


def rel_err(sample, exp, scale: float = 1.0) -> float:
    p = exp.points[exp.valid] * scale
    d = np.linalg.norm(sample.points[exp.valid].astype(np.float64) - p, axis=-1)
    return float((d / np.linalg.norm(p, axis=-1)).max())


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("mvs")
    return root, write_mvs_synth(root)


def test_discovery_layouts(tree, tmp_path):
    root, expected = tree
    assert get_source("mvs_synth") is MVSSynthSource
    refs = MVSSynthSource(root).discover().refs
    assert [r.id for r in refs] == sorted(expected)
    assert refs[0].files == (
        ("depth", "GTAV_720/0000/depths/0000.exr"),
        ("rgb", "GTAV_720/0000/images/0000.png"),
        ("pose", "GTAV_720/0000/poses/0000.json"),
    )
    # the archive folder itself as --src keeps the same ids
    assert [r.id for r in MVSSynthSource(root / "GTAV_720").discover().refs] == sorted(expected)
    assert MVSSynthSource(root, archives=("GTAV_540",)).discover().refs == []
    flat = write_mvs_synth(tmp_path, archive="")
    assert [r.id for r in MVSSynthSource(tmp_path).discover().refs] == sorted(flat)


def test_points_sky_and_intrinsics_match(tree):
    root, expected = tree
    src = MVSSynthSource(root)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref)
        np.testing.assert_array_equal(s.sky, exp.sky)
        np.testing.assert_array_equal(s.valid, exp.valid)
        assert exp.sky.any() and (~exp.valid & ~exp.sky).sum() == 2  # the 0 and the NaN pixel
        assert rel_err(s, exp) < REL_TOL, ref.id
        fx, fy, cx, cy = INTRINSICS[ref.frame]
        np.testing.assert_allclose(s.intrinsics, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], atol=1e-6)
        assert s.meta["depth_scale"] == 1.0 and s.image.shape == (H, W, 3)


def test_gta_unit_scale_option(tmp_path):
    # raw files in GTA units with the map-anything claim 1 unit = 0.1 m
    expected = write_mvs_synth(tmp_path, units_to_m=0.1)
    ref = MVSSynthSource(tmp_path).discover().refs[1]
    exp = expected[ref.id]
    metric = MVSSynthSource(tmp_path, depth_scale=0.1).load(ref)
    assert rel_err(metric, exp) < REL_TOL and metric.meta["depth_scale"] == 0.1
    raw = MVSSynthSource(tmp_path).load(ref)  # default: raw units
    assert rel_err(raw, exp, scale=10.0) < REL_TOL
    capped = MVSSynthSource(tmp_path, depth_scale=0.1, max_depth=5.0).load(ref)
    assert not (capped.valid & (np.nan_to_num(exp.points[..., 2], posinf=0) > 5.0)).any()
    np.testing.assert_array_equal(capped.sky, exp.sky)


def test_wrong_conventions_exceed_tolerance(tree):
    root, expected = tree
    ref = MVSSynthSource(root).discover().refs[1]
    exp = expected[ref.id]
    wrong = MVSSynthSource(root, pixel_convention="corner", k_check="off").load(ref)
    assert rel_err(wrong, exp) > 1e4 * REL_TOL
    # decoding this planar z as ray distance would be wrong by up to ~35% at the corners
    from datakit.geometry import backproject

    s = MVSSynthSource(root).load(ref)
    as_ray = backproject(np.where(exp.valid, s.points[..., 2], 0), s.intrinsics.astype(np.float64), "ray")
    d = np.linalg.norm(as_ray[exp.valid] - exp.points[exp.valid], axis=-1)
    assert (d / np.linalg.norm(exp.points[exp.valid], axis=-1)).max() > 1e4 * REL_TOL


def test_channel_fallback_and_missing_channel(tmp_path):
    expected = write_mvs_synth(tmp_path / "a", channel="Z")  # a lone channel of another name is accepted
    ref = MVSSynthSource(tmp_path / "a").discover().refs[0]
    assert rel_err(MVSSynthSource(tmp_path / "a").load(ref), expected[ref.id]) < REL_TOL
    from datakit.raw.codecs import write_exr

    depth = tmp_path / "a" / ref.file("depth")
    write_exr(depth, {"A": np.ones((H, W), np.float32), "B": np.ones((H, W), np.float32)})
    with pytest.raises(ValueError, match="Y"):
        MVSSynthSource(tmp_path / "a").load(ref)


def test_corrupt_pose_lands_in_failures(tmp_path):
    expected = write_mvs_synth(tmp_path / "raw")
    bad = tmp_path / "raw" / "GTAV_720" / "0000" / "poses" / "0001.json"
    bad.write_text('{"f_x": 22.0, "f_y": ')
    report = convert(
        ConvertConfig(
            source="mvs_synth", src=tmp_path / "raw", out=tmp_path / "out", use_ray=False, progress=False
        )
    )
    assert report.discovered == len(expected)
    assert report.failed == 1 and report.converted == len(expected) - 1
    (failure,) = read_failures(tmp_path / "out")
    assert failure["id"] == "mvs_synth/GTAV_720/0000/cam0/0001"
    assert "poses/0001.json" in failure["reason"]
    from datakit import read_sample

    s = read_sample(str(tmp_path / "out" / "manifest.parquet"), 0)
    exp = expected["GTAV_720/0000/cam0/0000"]
    np.testing.assert_array_equal(s.sky, exp.sky)
    assert rel_err(s, exp) < 1e-3  # shards store float16 points (2^-11 relative)


@pytest.mark.parametrize("width", [960, 810])
def test_old_gtav540_intrinsics_fail_by_default_and_are_corrected_on_request(tmp_path, width):
    raw = tmp_path / "raw"
    sid, exp, pose = write_broken_gtav540(raw, width)
    report = convert(
        ConvertConfig(source="mvs_synth", src=raw, out=tmp_path / "a", use_ray=False, progress=False)
    )
    assert (report.converted, report.failed) == (0, 1)
    (failure,) = read_failures(tmp_path / "a")
    reason = failure["reason"]
    assert f"poses/0000.json: intrinsics do not fit the {width}x540 image" in reason
    assert "k_check=correct_gtav540" in reason
    assert ("c_x=" in reason) == (width == 960) and ("f_x/f_y=" in reason) == (width == 810)
    src = MVSSynthSource(raw, k_check="correct_gtav540")
    (ref,) = src.discover().refs
    s = src.load(ref)
    assert (
        ref.id == sid and s.meta["intrinsics_corrected"] and s.meta["counters"] == {"k_corrected_gtav540": 1}
    )
    np.testing.assert_allclose(s.intrinsics, exp.k, rtol=1e-6)
    assert rel_err(s, exp) < REL_TOL
    trusted = MVSSynthSource(raw, k_check="off").load(
        ref
    )  # the stored numbers taken as they are: wrong points
    assert rel_err(trusted, exp) > 0.05


def test_intrinsics_check_tolerance_and_refused_correction(tmp_path):
    root, _ = tmp_path, write_mvs_synth(tmp_path)
    ref = MVSSynthSource(root).discover().refs[1]  # frame 0001: 0.75% / 1.4% off, inside the 2% defaults
    MVSSynthSource(root).load(ref)
    with pytest.raises(
        ValueError, match="c_x=19.2 is -0.3 px from the centre 19.5; c_y=11.7 .*pose file belongs"
    ):
        MVSSynthSource(root, k_centre_tol=0.005).load(ref)
    with pytest.raises(ValueError, match="f_x/f_y=0.9859"):
        MVSSynthSource(root, k_aspect_tol=0.01).load(ref)
    # a K the GTAV_540 correction cannot explain stays a failure even with the option
    raw = tmp_path / "b"
    write_broken_gtav540(raw, 960)
    pose = raw / "GTAV_540/0000/poses/0000.json"
    from datakit.raw.codecs import read_json, write_json

    numbers = read_json(pose)
    numbers["c_y"] = 200.0
    write_json(pose, numbers)
    (ref,) = MVSSynthSource(raw).discover().refs
    with pytest.raises(ValueError, match="with the GTAV_540 correction still: c_y=200"):
        MVSSynthSource(raw, k_check="correct_gtav540").load(ref)


def test_depth_contract(tmp_path):
    from datakit.raw.codecs import CodecError, write_exr

    write_mvs_synth(tmp_path)
    ref = MVSSynthSource(tmp_path).discover().refs[0]
    depth = tmp_path / ref.file("depth")
    write_exr(depth, {"Y": np.arange(H * W, dtype=np.uint32).reshape(H, W)})  # an id map, not depth
    with pytest.raises(CodecError, match="MVS-Synth depth: dtype uint32 is not float"):
        MVSSynthSource(tmp_path).load(ref)
    z = np.full((H, W), 20.0, np.float32)
    z[4, 5:9] = -3.0  # no depth is negative
    write_exr(depth, {"Y": z})
    with pytest.raises(CodecError, match="4 of 960 values lie outside the plausible 0.001..1e\\+06"):
        MVSSynthSource(tmp_path).load(ref)
