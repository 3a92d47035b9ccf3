"""TartanGround converter against analytic scenes written as float32-in-RGBA8 PNG depth with per-env sky values."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.raw.codecs import CodecError, read_png_float32_rgba, read_png_u8
from datakit.sources.tartanground import TartanGroundOptions, TartanGroundSource
from tests.fixtures.tartanground import OTHER_ENV_SKY_PIXEL, options_kwargs, write_tartanground

TOL_M = 2e-5  # the packing is lossless float32: only float32 rounding of the back-projection remains


def _max_err(sample, exp) -> float:
    v = exp.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


def _source(root, **kw) -> TartanGroundSource:
    return TartanGroundSource(root, TartanGroundOptions(**options_kwargs(), **kw))


def test_every_camera_of_every_robot_decodes_with_its_env_sky(tmp_path):
    expected = write_tartanground(tmp_path, frames=2)
    src = _source(tmp_path)
    refs = src.discover().refs
    assert sorted(r.id for r in refs) == sorted(expected)
    assert {r.scene for r in refs} == {
        "EnvA_omni_P0000",
        "EnvA_anymal_P2000",
        "EnvB_diff_P1000",
        "EnvC_omni_P0001",
    }
    for ref in refs:
        exp = expected[ref.id]
        s = src.load(ref)
        assert np.array_equal(s.sky, exp.sky), ref.id
        assert np.array_equal(s.valid, exp.valid), ref.id
        assert not s.sky[OTHER_ENV_SKY_PIXEL]  # the other environment's sky value is not sky here
        assert _max_err(s, exp) <= TOL_M
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, rtol=1e-6)
        if exp.disagree is None:
            assert s.meta["sky_source"] == "depth" and s.meta["counters"] == {"frames_sky_from_depth": 1}
        else:
            assert s.meta["sky_source"] == "seg"
            assert s.meta["counters"] == {"sky_sentinel_disagree_px": exp.disagree}
    by_env = {r.get("env"): src.load(r).meta["sky_values"] for r in refs}
    assert by_env == {"EnvA": [64], "EnvB": [160], "EnvC": []}


def test_camera_without_depth_folder_is_excluded(tmp_path):
    expected = write_tartanground(tmp_path)
    lonely = tmp_path / "EnvA/Data_omni/P0000/image_rcam_top/000000_rcam_top.png"
    lonely.parent.mkdir()
    lonely.write_bytes(
        (tmp_path / "EnvA/Data_omni/P0000/image_lcam_front/000000_lcam_front.png").read_bytes()
    )
    d = _source(tmp_path).discover()
    assert sorted(r.id for r in d.refs) == sorted(expected)
    assert [(e.path, e.reason) for e in d.excluded] == [
        ("EnvA/Data_omni/P0000/image_rcam_top", "camera rcam_top has no depth_rcam_top folder")
    ]


def test_byte_order_and_pixel_convention_discriminate(tmp_path):
    expected = write_tartanground(tmp_path)
    ref = _source(tmp_path).discover().refs[0]
    exp = expected[ref.id]
    assert _max_err(_source(tmp_path).load(ref), exp) <= TOL_M
    # PIL-style R,G,B,A as bytes 0..3: every valid pixel decodes to another float, and some to implausible ones,
    # which the depth contract (DEPTH_SPEC) refuses naming the file
    depth_path = tmp_path / ref.file("depth")
    wrong = read_png_float32_rgba(depth_path, channel_order="rgba")
    with np.errstate(invalid="ignore"):
        assert (~np.isclose(wrong, exp.points[..., 2], rtol=1e-3))[exp.valid].all()
    with pytest.raises(CodecError, match="outside the plausible 0.001..1e\\+07") as e:
        _source(tmp_path, depth_channel_order="rgba").load(ref)
    assert str(depth_path) in str(e.value)
    assert _max_err(_source(tmp_path, pixel_convention="int-centre").load(ref), exp) > 100 * TOL_M


def test_missing_seg_falls_back_to_depth(tmp_path):
    expected = write_tartanground(tmp_path)
    seg = next(tmp_path.glob("EnvB/Data_diff/P1000/seg_lcam_back/*.png"))
    assert read_png_u8(seg).max() == 160
    seg.unlink()
    src = _source(tmp_path, cameras=("lcam_back",))
    (ref,) = src.discover().refs
    s = src.load(ref)
    exp = expected[ref.id]
    assert s.meta["sky_source"] == "depth"
    sentinel_sky = exp.sky.copy()
    sentinel_sky[18, 37] = False  # the class-only sky pixel has finite depth
    sentinel_sky[16, 2] = True  # the sentinel-only pixel is sky by depth
    assert np.array_equal(s.sky, sentinel_sky)


def test_corrupt_depth_lands_in_failures(tmp_path):
    raw = tmp_path / "raw"
    write_tartanground(raw)
    bad = raw / "EnvA/Data_omni/P0000/depth_rcam_left/000000_rcam_left_depth.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
    cfg = ConvertConfig(
        source="tartanground",
        src=raw,
        out=tmp_path / "out",
        options=options_kwargs(),
        use_ray=False,
        progress=False,
    )
    report = convert(cfg)
    assert (report.converted, report.failed) == (4, 1)
    assert (
        report.counters["sky_sentinel_disagree_px"] == 2 * 3 and report.counters["frames_sky_from_depth"] == 1
    )
    failures = read_failures(tmp_path / "out")
    assert "000000_rcam_left_depth.png" in failures[0]["reason"]
