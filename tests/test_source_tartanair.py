"""TartanAir v1 converter against analytic scenes written as float32 .npy planar depth in metres."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.raw.codecs import CodecError
from datakit.sources.tartanair import TartanAirOptions, TartanAirSource
from tests.fixtures.tartanair import INF_PIXEL, NAN_PIXEL, options_kwargs, write_tartanair

TOL_M = 2e-5  # float32 metres: relative 6e-8, < 1e-5 m at 80 m


def _max_err(sample, exp) -> float:
    v = exp.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


def _source(root, **kw) -> TartanAirSource:
    return TartanAirSource(root, TartanAirOptions(**options_kwargs(), **kw))


def test_discovery_finds_nested_variants_both_cameras_and_excludes(tmp_path):
    expected = write_tartanair(tmp_path)
    d = _source(tmp_path).discover()
    assert sorted(r.id for r in d.refs) == sorted(expected)
    assert {r.camera for r in d.refs if r.scene == "abandonedfactory_Easy_P000"} == {"left", "right"}
    assert {r.camera for r in d.refs if r.scene == "neighborhood_Hard_P001"} == {"left"}
    left = next(r for r in d.refs if r.scene == "neighborhood_Hard_P001")
    assert left.file("rgb").startswith("neighborhood/neighborhood/Hard/P001/image_left/")  # mixed nesting
    assert left.file("depth").startswith("neighborhood/Hard/P001/depth_left/")
    assert sorted((e.path, e.reason) for e in d.excluded) == [
        ("neighborhood/neighborhood/Hard/P001/image_right", "camera right has no depth_right folder"),
        (
            "zz_copy/abandonedfactory/Easy/P000/depth_left",
            "duplicate of abandonedfactory/Easy/P000/depth_left",
        ),
        (
            "zz_copy/abandonedfactory/Easy/P000/image_left",
            "duplicate of abandonedfactory/Easy/P000/image_left",
        ),
    ]
    assert _source(tmp_path, cameras=("left",)).discover().refs[0].camera == "left"


def test_decode_matches_analytic_scene(tmp_path):
    expected = write_tartanair(tmp_path)
    src = _source(tmp_path)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref)
        assert np.array_equal(s.sky, exp.sky) and np.array_equal(s.valid, exp.valid), ref.id
        assert s.sky[INF_PIXEL] and not s.valid[NAN_PIXEL] and not s.sky[NAN_PIXEL]
        assert _max_err(s, exp) <= TOL_M
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, rtol=1e-6)


def test_wrong_convention_and_default_intrinsics_break_the_match(tmp_path):
    expected = write_tartanair(tmp_path)
    ref = _source(tmp_path).discover().refs[0]
    exp = expected[ref.id]
    assert _max_err(_source(tmp_path, pixel_convention="corner").load(ref), exp) > 100 * TOL_M
    # the real-data defaults (320/320/320/240) are not this fixture's camera
    assert _max_err(TartanAirSource(tmp_path).load(ref), exp) > 100 * TOL_M


def test_sky_threshold_option(tmp_path):
    expected = write_tartanair(tmp_path)
    ref = _source(tmp_path).discover().refs[0]
    exp = expected[ref.id]
    s = _source(tmp_path, sky_depth_m=30.0).load(ref)
    far = exp.valid & (exp.points[..., 2] >= 30.0)
    assert far.any() and s.sky[far].all()
    none = _source(tmp_path, sky_depth_m=None).load(ref)
    assert not none.sky.any()
    finite_far = exp.sky.copy()
    finite_far[INF_PIXEL] = False
    assert not none.valid[INF_PIXEL] and none.valid[finite_far].all()  # 10000 m is then just a (far) value


def test_corrupt_npy_lands_in_failures(tmp_path):
    raw = tmp_path / "raw"
    write_tartanair(raw)
    bad = raw / "abandonedfactory/Easy/P000/depth_left/000001_left_depth.npy"
    bad.write_bytes(bad.read_bytes()[:60])
    cfg = ConvertConfig(
        source="tartanair",
        src=raw,
        out=tmp_path / "out",
        options=options_kwargs(),
        use_ray=False,
        progress=False,
    )
    report = convert(cfg)
    assert (report.converted, report.failed, report.excluded) == (5, 1, 3)
    failures = read_failures(tmp_path / "out")
    assert "000001_left_depth.npy" in failures[0]["reason"]


def _depth_file(root, frame: str = "000001") -> object:
    return root / f"abandonedfactory/Easy/P000/depth_left/{frame}_left_depth.npy"


def test_default_convention_is_int_centre_of_the_published_numbers(tmp_path):
    """cx = 320 of a 640-wide frame used int-centre (ImageFlow's grid) = 320.5 in the stored corner K."""
    write_tartanair(tmp_path)
    ref = _source(tmp_path).discover().refs[0]
    k = TartanAirSource(tmp_path).load(ref).intrinsics
    assert (k[0, 2], k[1, 2], k[0, 0]) == (320.5, 240.5, 320.0)


def test_uint16_npy_is_refused_not_read_as_metres(tmp_path):
    expected = write_tartanair(tmp_path)
    src = _source(tmp_path)
    ref = next(r for r in src.discover().refs if r.frame == "000001" and r.camera == "left")
    path = _depth_file(tmp_path)
    mm = np.nan_to_num(expected[ref.id].points[..., 2] * 1000, nan=0, posinf=65535).clip(0, 65535)
    np.save(path, mm.astype(np.uint16))  # a millimetre map in the depth folder
    with pytest.raises(CodecError, match="dtype uint16 is not float") as e:
        src.load(ref)
    assert str(path) in str(e.value) and "float metres" in str(e.value)


def test_garbage_in_npy_data_is_detected(tmp_path):
    write_tartanair(tmp_path)
    src = _source(tmp_path)
    ref = next(r for r in src.discover().refs if r.frame == "000001" and r.camera == "left")
    path = _depth_file(tmp_path)
    good = path.read_bytes()
    data = bytearray(good)
    data[-400:-368] = b"\xde\xad\xbe\xef" * 8  # 32 bytes overwritten: size and header intact
    path.write_bytes(bytes(data))
    with pytest.raises(CodecError, match="8 of 960 values lie outside the plausible 0.001..1e\\+07 or 0"):
        src.load(ref)
    path.write_bytes(good + bytes(32))  # 32 bytes appended
    with pytest.raises(CodecError, match="32 bytes after its float32"):
        src.load(ref)
    path.write_bytes(good)
    src.load(ref)


def test_directory_in_place_of_a_depth_file(tmp_path):
    raw = tmp_path / "raw"
    write_tartanair(raw)
    path = _depth_file(raw)
    path.unlink()
    path.mkdir()
    cfg = ConvertConfig(
        source="tartanair",
        src=raw,
        out=tmp_path / "out",
        options=options_kwargs(),
        use_ray=False,
        progress=False,
    )
    report = convert(cfg)
    assert (report.converted, report.failed) == (5, 1)
    (failure,) = read_failures(tmp_path / "out")
    assert "000001_left_depth.npy: is a directory, expected a file" in failure["reason"]
