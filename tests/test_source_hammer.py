"""HAMMER converter against analytic scenes in the ``_dataset_processed`` layout (polarization camera, mm GT)."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from datakit.sources.hammer import HammerOptions
from tests.fixtures.hammer import HOLE, write_hammer

# mm rounding: |dz| <= 5e-4 m, |ray| <= 1.26 -> 6.3e-4 m (+ float32).
TOL = 6.5e-4


def _src(root, **kw):
    return get_source("hammer")(root, HammerOptions(**kw))


def _err(sample, exp):
    v = sample.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


def test_decode_matches_analytic_scene(tmp_path):
    info = write_hammer(tmp_path)
    src = _src(tmp_path)
    refs = src.discover().refs
    assert sorted(r.id for r in refs) == sorted(
        [*info["expected"], *info["missing"]]
    )  # train scene 2 left out
    for ref in refs:
        if ref.id in info["missing"]:
            with pytest.raises(ValueError, match="_gt/000002.png"):
                src.load(ref)
            continue
        exp = info["expected"][ref.id]
        s = src.load(ref)
        assert np.array_equal(s.image, exp.image)
        assert np.array_equal(s.valid, exp.depth_m > 1e-3) and not s.valid[HOLE].any() and not s.sky.any()
        assert _err(s, exp) <= TOL, ref.id
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, atol=1e-5)
        m = s.meta
        assert m["bf1"] is True and m["has_sharp_boundary"] is True and m["depth_range"] == [1e-3, None]
        assert m["naked"] == ("naked" in ref.scene) and m["hammer_scene"] in (12, 13)


def test_split_options(tmp_path):
    write_hammer(tmp_path)
    assert {r.scene for r in _src(tmp_path, include_naked=False).discover().refs} == {"scene12_traj1_1"}
    assert [r.frame for r in _src(tmp_path, test_scenes=(12,), frame_stride=2).discover().refs] == [
        "000000",
        "000002",
    ]
    assert {r.scene for r in _src(tmp_path, test_scenes=(2,)).discover().refs} == {"scene2_traj1_1"}


def test_wrong_conventions_break_the_match(tmp_path):
    info = write_hammer(tmp_path)
    sid = "scene13_traj2_naked_1/polarization/000000"
    ref = next(r for r in _src(tmp_path).discover().refs if r.id == sid)
    exp = info["expected"][sid]
    assert _err(_src(tmp_path).load(ref), exp) <= TOL
    wrongs = (
        {"pixel_convention": "int-centre"},
        {"depth_kind": "ray"},
        {"intrinsics": (706.76, 707.51, 545.63, 389.93)},
    )
    for wrong in wrongs:
        assert _err(_src(tmp_path, **wrong).load(ref), exp) > 10 * TOL, wrong


def test_failures_land_in_failures_parquet(tmp_path):
    raw = tmp_path / "raw"
    info = write_hammer(raw)
    corrupt = raw / "test/scene12_traj1_1/polarization/_gt/000001.png"
    corrupt.write_bytes(corrupt.read_bytes()[:50])
    out = tmp_path / "out"
    report = convert(ConvertConfig(source="hammer", src=raw, out=out, use_ray=False, progress=False))
    assert (report.discovered, report.converted, report.failed) == (4, 2, 2)
    reasons = {f["id"]: f["reason"] for f in read_failures(out)}
    assert "_gt/000001.png" in reasons["hammer/scene12_traj1_1/polarization/000001"]
    assert "hammer/" + info["missing"][0] in reasons
