"""OmniWorld-Game converter against analytic scenes written with the official non-linear 16-bit depth code."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources.omniworld_game import OmniWorldGameOptions, OmniWorldGameSource, decode_depth
from tests.fixtures.omniworld_game import NEAR_PIXEL, SCENE_A, SCENE_B, write_omniworld_game


def _errors(sample, exp) -> tuple[np.ndarray, np.ndarray]:
    """Per valid pixel: point error, and the tolerance = half a code step of depth times the ray length
    (plus float32 rounding)."""
    v = exp.valid
    err = np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max(axis=-1)
    ray = np.abs(exp.points[v] / exp.points[v][:, 2:3]).max(axis=-1)
    tol = exp.z_tol[v] * ray * 1.001 + 1e-5 * np.abs(exp.points[v]).max(axis=-1)
    return err, tol


def test_decode_formula_matches_the_documented_values():
    raw = np.array([58305, 65437, 65498, 65500], np.uint16)
    z = decode_depth(raw)
    assert abs(z[0] - 2.000) < 1e-4
    np.testing.assert_allclose(z[1:], [100.10, 159.75, 162.9], atol=0.06)


def test_discovery_indexes_splits_and_excludes_frames_without_camera(tmp_path):
    expected = write_omniworld_game(tmp_path)
    d = OmniWorldGameSource(tmp_path).discover()
    assert sorted(r.id for r in d.refs) == sorted(expected)
    by_frame = {(r.scene, r.frame): (r.get("split"), r.get("index")) for r in d.refs}
    assert by_frame[(SCENE_A, "000003")] == (1, 0) and by_frame[(SCENE_A, "000004")] == (1, 1)
    assert by_frame[(SCENE_B, "000000")] == (0, 0)  # one level deeper (OmniWorld-Game/<scene_id>)
    assert [(e.path, e.reason) for e in d.excluded] == [
        (f"{SCENE_A}/color/000002.png", "frame in no split: no camera")
    ]


def test_decode_matches_analytic_scene_within_the_code_step(tmp_path):
    expected = write_omniworld_game(tmp_path)
    src = OmniWorldGameSource(tmp_path)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref)
        assert np.array_equal(s.sky, exp.sky) and np.array_equal(s.valid, exp.valid), ref.id
        assert not s.valid[NEAR_PIXEL] and not s.sky[NEAR_PIXEL]
        err, tol = _errors(s, exp)
        assert (err <= tol).all(), (ref.id, float((err - tol).max()))
        np.testing.assert_allclose(s.intrinsics, exp.k_corner, rtol=1e-6)  # per-frame / per-split camera
        assert s.meta["split"] == ref.get("split")


@pytest.mark.parametrize(
    "opts", [OmniWorldGameOptions(pixel_convention="int-centre"), OmniWorldGameOptions(metric_scale=0.1)]
)
def test_wrong_convention_or_scale_breaks_the_match(tmp_path, opts):
    expected = write_omniworld_game(tmp_path)
    ref = OmniWorldGameSource(tmp_path).discover().refs[0]
    err, tol = _errors(OmniWorldGameSource(tmp_path, opts).load(ref), expected[ref.id])
    assert (err > tol).mean() > 0.5


def test_wrong_camera_index_breaks_the_match(tmp_path):
    expected = write_omniworld_game(tmp_path)
    src = OmniWorldGameSource(tmp_path)
    ref = next(r for r in src.discover().refs if r.frame == "000001")  # split 0, index 1
    wrong = type(ref)(ref.scene, ref.frame, ref.camera, ref.files, ref.hw, (("split", 0), ("index", 0)))
    err, tol = _errors(src.load(wrong), expected[ref.id])
    assert (err > tol).mean() > 0.5


def test_metric_scale_scales_points(tmp_path):
    write_omniworld_game(tmp_path)
    ref = OmniWorldGameSource(tmp_path).discover().refs[0]
    a = OmniWorldGameSource(tmp_path).load(ref)
    b = OmniWorldGameSource(tmp_path, OmniWorldGameOptions(metric_scale=0.1)).load(ref)
    np.testing.assert_allclose(b.points[a.valid], 0.1 * a.points[a.valid], rtol=1e-5)


def test_corrupt_camera_lands_in_failures(tmp_path):
    raw = tmp_path / "raw"
    write_omniworld_game(raw)
    (raw / SCENE_A / "camera" / "split_1.json").write_text("{}")
    out = tmp_path / "out"
    report = convert(ConvertConfig(source="omniworld_game", src=raw, out=out, use_ray=False, progress=False))
    assert (report.converted, report.failed, report.excluded) == (3, 2, 1)
    failures = read_failures(out)
    assert all("split_1.json" in f["reason"] for f in failures)
