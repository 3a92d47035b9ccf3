"""Synscapes converter against analytic scenes written as EXR channel Z, labelId classes and meta JSON."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources.synscapes import SynscapesOptions, SynscapesSource
from tests.fixtures.synscapes import CLASS_SKY_PIXEL, FAR_PIXEL, NAN_PIXEL, write_synscapes

TOL_M = 1e-4  # float32 EXR in metres: < 1e-5 m at 80 m


def _max_err(sample, exp) -> float:
    v = exp.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


@pytest.mark.parametrize("top", [False, True], ids=["root", "Synscapes-folder"])
def test_decode_matches_analytic_scene(tmp_path, top):
    expected = write_synscapes(tmp_path, frames=(1, 2, 10), top=top)
    src = SynscapesSource(tmp_path)
    refs = src.discover().refs
    assert [r.frame for r in refs] == ["1", "2", "10"]  # unpadded names, natural order
    for ref in refs:
        exp = expected[ref.frame]
        s = src.load(ref)
        assert np.array_equal(s.sky, exp.sky) and np.array_equal(s.valid, exp.valid)
        assert _max_err(s, exp) <= TOL_M
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, rtol=1e-6)  # frame 2: rescaled from 80x48
        assert s.meta["counters"] == {"sky_sentinel_disagree_px": exp.disagree}
    first = src.load(refs[0])
    assert not first.valid[FAR_PIXEL] and not first.sky[FAR_PIXEL] and first.sky[CLASS_SKY_PIXEL]


def test_wrong_pixel_convention_breaks_the_match(tmp_path):
    expected = write_synscapes(tmp_path, frames=(1,))
    ref = SynscapesSource(tmp_path).discover().refs[0]
    bad = SynscapesSource(tmp_path, SynscapesOptions(pixel_convention="corner")).load(ref)
    assert _max_err(bad, expected["1"]) > 100 * TOL_M


def test_missing_channel_is_a_clear_error(tmp_path):
    write_synscapes(tmp_path, frames=(1,))
    ref = SynscapesSource(tmp_path).discover().refs[0]
    with pytest.raises(ValueError, match=r"1\.exr.*missing EXR channel"):
        SynscapesSource(tmp_path, SynscapesOptions(depth_channel="Y")).load(ref)


def test_corrupt_meta_lands_in_failures(tmp_path):
    raw = tmp_path / "raw"
    write_synscapes(raw, frames=(1, 2))
    (raw / "meta" / "2.json").write_text('{"camera": {"intrinsic": ')
    report = convert(
        ConvertConfig(source="synscapes", src=raw, out=tmp_path / "out", use_ray=False, progress=False)
    )
    assert (report.converted, report.failed) == (1, 1)
    assert report.counters["sky_sentinel_disagree_px"] == 2
    failures = read_failures(tmp_path / "out")
    assert "meta/2.json" in failures[0]["reason"]


def test_sky_from_far_depth_alone_without_class_maps(tmp_path):
    expected = write_synscapes(tmp_path, frames=(1, 2))
    for f in (tmp_path / "img" / "class").iterdir():
        f.unlink()  # class maps not downloaded
    (tmp_path / "img" / "class").rmdir()
    src = SynscapesSource(tmp_path, SynscapesOptions(sky_source="depth"))
    refs = src.discover().refs
    assert len(refs) == 2
    for ref in refs:
        exp = expected[ref.frame]
        s = src.load(ref)
        depth_sky = exp.sky.copy()
        depth_sky[CLASS_SKY_PIXEL] = False  # labelled sky, finite ground depth: the depth rule keeps it
        depth_sky[FAR_PIXEL] = True  # 5000 m beyond far_depth_m: sky by the depth rule
        np.testing.assert_array_equal(s.sky, depth_sky)
        valid = ~depth_sky
        valid[NAN_PIXEL] = False
        np.testing.assert_array_equal(s.valid, valid)
        assert _max_err(s, exp) <= TOL_M
        assert s.meta["sky_source"] == "depth" and s.meta["counters"] == {"frames_sky_from_depth": 1}
    with pytest.raises(ValueError, match="class/1.png"):  # the default still needs the class maps
        SynscapesSource(tmp_path).load(refs[0])
    with pytest.raises(ValueError, match="sky_source=depth needs far_depth_m"):
        SynscapesSource(tmp_path, SynscapesOptions(sky_source="depth", far_depth_m=None))


def test_depth_contract(tmp_path):
    from datakit.raw.codecs import CodecError, write_exr

    write_synscapes(tmp_path, frames=(1,))
    ref = SynscapesSource(tmp_path).discover().refs[0]
    z = np.full((24, 40), 10.0, np.float32)
    z[3, 4] = 1e9  # no Synscapes depth is 1,000,000 km
    write_exr(tmp_path / ref.file("depth"), {"Z": z})
    with pytest.raises(CodecError, match="1 of 960 values lie outside the plausible 0.001..100000"):
        SynscapesSource(tmp_path).load(ref)
