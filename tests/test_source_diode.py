"""DIODE val converter against analytic indoor/outdoor scenes in the official .png/.npy layout."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.sources import get_source
from tests.fixtures.diode import GLASS, K_CORNER, MISSING, UNLISTED, options, write_diode

# float32 metres: relative 2^-24, |P| < 400 m here -> |dP| < 3e-5 m.
TOL = 1e-4


def _src(root, split, **kw):
    return get_source("diode")(root, options(split, **kw))


def _err(sample, exp):
    v = sample.valid
    return float(np.abs(sample.points[v].astype(np.float64) - exp.points[v]).max())


@pytest.mark.parametrize("root_is_val", [False, True], ids=["root-above-val", "root-is-val"])
def test_decode_matches_analytic_scene(tmp_path, root_is_val):
    info = write_diode(tmp_path)
    root = tmp_path / "val" if root_is_val else tmp_path
    src = _src(root, info["split"])
    refs = src.discover().refs
    assert [r.frame for r in refs] == sorted(
        [*(set(info["expected"]) - {UNLISTED}), MISSING], key=lambda s: ("outdoor" in s, s)
    )
    assert UNLISTED not in {r.frame for r in refs}  # on disk, not listed
    for ref in refs:
        if ref.frame == MISSING:
            continue
        exp = info["expected"][ref.frame]
        s = src.load(ref)
        want = exp.mask & (exp.depth_m > 0.6) & (exp.depth_m < 350.0)
        assert np.array_equal(s.valid, want) and not s.valid[GLASS].any() and not s.sky.any()
        assert np.array_equal(s.image, exp.image)
        assert _err(s, exp) <= TOL, ref.id
        np.testing.assert_allclose(s.intrinsics, K_CORNER, atol=1e-5)
        assert s.meta["domain"] == ref.get("domain") and s.meta["depth_range"] == [0.6, 350.0]
        assert s.meta["bf1"] is False and s.meta["benchmark"] == "diode"
        if ref.get("domain") == "outdoor":  # ground beyond 350 m has a return but is out of range
            assert np.any(exp.mask & (exp.depth_m >= 350.0))


def test_subset_and_defaults(tmp_path):
    info = write_diode(tmp_path)
    assert [r.get("domain") for r in _src(tmp_path, info["split"], subset="indoors").discover().refs] == [
        "indoors"
    ]
    k = get_source("diode")(tmp_path).options
    assert (k.fx, k.fy, k.cx, k.cy) == (886.81, 927.06, 512.0, 384.0)


def test_wrong_conventions_break_the_match(tmp_path):
    info = write_diode(tmp_path)
    ref = next(r for r in _src(tmp_path, info["split"]).discover().refs if r.get("domain") == "indoors")
    exp = info["expected"][ref.frame]
    assert _err(_src(tmp_path, info["split"]).load(ref), exp) <= TOL
    wrongs = (
        {"pixel_convention": "int-centre"},
        {"depth_kind": "ray"},
        {"fy": K_CORNER[0, 0]},
    )  # fx = fy guess
    for wrong in wrongs:
        assert _err(_src(tmp_path, info["split"], **wrong).load(ref), exp) > 100 * TOL, wrong


def test_failures_land_in_failures_parquet(tmp_path):
    raw = tmp_path / "raw"
    info = write_diode(raw)
    stem = next(s for s in info["expected"] if "indoors" in s)
    corrupt = next(raw.rglob(f"{stem}_depth.npy"))
    corrupt.write_bytes(corrupt.read_bytes()[:70])  # header survives, data truncated
    out = tmp_path / "out"
    report = convert(
        ConvertConfig(
            source="diode", src=raw, out=out, options=options(info["split"]), use_ray=False, progress=False
        )
    )
    assert (report.discovered, report.converted, report.failed) == (3, 1, 2)
    reasons = {f["id"].split("/")[-1]: f["reason"] for f in read_failures(out)}
    assert f"{stem}_depth.npy" in reasons[stem]
    assert f"{MISSING}.png" in reasons[MISSING]


def test_depth_npy_contract(tmp_path):
    """A uint16 .npy or one with overwritten data bytes fails naming the file (datakit.raw.arrayspec)."""
    from datakit.raw.codecs import CodecError

    info = write_diode(tmp_path)
    src = _src(tmp_path, info["split"])
    ref = next(r for r in src.discover().refs if r.frame != MISSING)
    path = tmp_path / ref.file("depth")
    good = np.load(path)
    np.save(path, (good * 1000).astype(np.uint16))
    with pytest.raises(CodecError, match="DIODE depth: dtype uint16 is not float"):
        src.load(ref)
    np.save(path, good)
    data = bytearray(path.read_bytes())
    data[-64:-32] = b"\xde\xad\xbe\xef" * 8
    path.write_bytes(bytes(data))
    with pytest.raises(CodecError, match="8 of .* values lie outside the plausible"):
        src.load(ref)
