"""iBims-1 converter against analytic scenes in the official ``ibims1_core_raw`` layout."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from datakit.sources.ibims1 import Ibims1Options
from tests.fixtures.ibims1 import LISTED, UNRELIABLE, WINDOW, write_ibims1

# 50/65535 m steps: |dz| <= 3.9e-4 m, |ray| <= 1.27 -> 5e-4 m (+ float32).
TOL = 5.2e-4


def _src(root, **kw):
    return get_source("ibims1")(root, Ibims1Options(**kw))


def _err(sample, exp):
    v = sample.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


@pytest.mark.parametrize("at_core", [False, True], ids=["root-above-core", "root-is-core"])
def test_decode_matches_analytic_scene(tmp_path, at_core):
    expected = write_ibims1(tmp_path)
    root = tmp_path / "ibims1_core_raw" if at_core else tmp_path
    src = _src(root)
    refs = src.discover().refs
    assert [r.frame for r in refs] == list(LISTED)  # office_03 is on disk but not in imagelist.txt
    for ref in refs:
        if ref.frame == "storage_04":
            with pytest.raises(ValueError, match="storage_04.png"):
                src.load(ref)
            continue
        exp = expected[ref.frame]
        s = src.load(ref)
        want = exp.valid_gt & exp.opaque & (exp.depth_m > 0) & (exp.depth_m < 10.0)
        assert np.array_equal(s.valid, want), ref.id
        assert not s.valid[WINDOW].any() and not s.valid[UNRELIABLE].any() and not s.sky.any()
        assert _err(s, exp) <= TOL, ref.id
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, atol=1e-5)
        assert s.meta["bf1"] is True and s.meta["has_sharp_boundary"] is True
        assert s.meta["depth_range"] == [0.0, 10.0] and s.meta["transparent_masked"] is True
        assert s.meta["counters"]["ibims1_transparent_px"] == int(
            (exp.valid_gt & ~exp.opaque & (exp.depth_m < 10)).sum()
        )
    k2 = expected["kitchen_02"]
    assert (k2.valid_gt & k2.opaque & (k2.depth_m >= 10.0)).any()  # the 10 m limit does cut GT pixels


def test_transparent_mask_option_and_list_fallback(tmp_path):
    expected = write_ibims1(tmp_path)
    ref = _src(tmp_path).discover().refs[0]
    s = _src(tmp_path, use_transparent_mask=False).load(ref)
    assert s.valid[WINDOW].all() and s.meta["transparent_masked"] is False
    (tmp_path / "imagelist.txt").unlink()
    assert [r.frame for r in _src(tmp_path).discover().refs] == sorted(expected)  # no list: every rgb/*.png


def test_wrong_conventions_break_the_match(tmp_path):
    expected = write_ibims1(tmp_path)
    ref = _src(tmp_path).discover().refs[0]
    exp = expected[ref.frame]
    assert _err(_src(tmp_path).load(ref), exp) <= TOL
    for wrong in ({"pixel_convention": "int-centre"}, {"depth_kind": "ray"}, {"depth_scale": 1e-3}):
        assert _err(_src(tmp_path, **wrong).load(ref), exp) > 10 * TOL, wrong


def test_failures_land_in_failures_parquet(tmp_path):
    raw = tmp_path / "raw"
    write_ibims1(raw)
    (raw / "ibims1_core_raw/calib/kitchen_02.txt").write_text("fx=29 fy=29")
    out = tmp_path / "out"
    report = convert(ConvertConfig(source="ibims1", src=raw, out=out, use_ray=False, progress=False))
    assert (report.discovered, report.converted, report.failed) == (3, 1, 2)
    reasons = {f["id"]: f["reason"] for f in read_failures(out)}
    assert "calib/kitchen_02.txt" in reasons["ibims1/kitchen/rgb/kitchen_02"]
    assert "storage_04.png" in reasons["ibims1/storage/rgb/storage_04"]
