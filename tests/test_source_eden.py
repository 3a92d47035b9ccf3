"""EDEN converter: .mat depth and K (MATLAB v5 and v7.3), left and right cameras, non-finite sky."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.geometry import corner_k
from datakit.raw.codecs import CodecError, write_mat_v5
from datakit.sources import get_source
from datakit.sources.eden import EdenSource, standard_k
from tests.fixtures.eden import K_LEFT, K_RIGHT, H, W, write_eden

# depth is stored float32 (relative rounding 6e-8) and the rays are exact: 1e-6 of the point's norm is a
# tight bound that a half-pixel shift (0.5 / 20 = 2.5e-2) or a ray/z mix-up (up to 35%) breaks by far.
REL_TOL = 1e-6


def rel_err(sample, exp) -> float:
    p = exp.points[exp.valid]
    d = np.linalg.norm(sample.points[exp.valid].astype(np.float64) - p, axis=-1)
    return float((d / np.linalg.norm(p, axis=-1)).max())


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("eden")
    return root, write_eden(root)


def test_discovery(tree):
    root, expected = tree
    assert get_source("eden") is EdenSource
    refs = EdenSource(root).discover().refs
    assert sorted(r.id for r in refs) == sorted(expected)
    assert [r.id for r in refs] == sorted(
        (r.id for r in refs), key=lambda i: (i.rsplit("/", 2)[0], i[-4:], i)
    )
    ref = next(r for r in refs if r.id == "0001/sunset/right/0001")
    assert ref.files == (
        ("depth", "Depth/0001/sunset/0001_R.mat"),
        ("rgb", "RGB/0001/sunset/0001_R.png"),
        ("cam", "cam_matrix/0001/sunset/0001.mat"),
    )
    assert {r.camera for r in EdenSource(root, cameras=("L",)).discover().refs} == {"left"}


def test_points_sky_and_intrinsics_match(tree):
    root, expected = tree
    src = EdenSource(root)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref)
        assert not s.sky.any()  # default: non-finite depth is invalid, as in CUT3R's loader
        np.testing.assert_array_equal(s.valid, exp.valid)
        assert exp.sky.any() and (~exp.valid & ~exp.sky).sum() == 1  # inf present, one hole
        assert rel_err(s, exp) < REL_TOL, ref.id
        np.testing.assert_allclose(s.intrinsics, exp.k, atol=1e-6)


def test_v5_and_v73_files_decode_identically(tree):
    root, expected = tree
    src = EdenSource(root)
    refs = {r.id: r for r in src.discover().refs}
    a = src.load(refs["0001/clear/left/0000"])
    b = src.load(refs["0001/sunset/left/0000"])  # v7.3 with a transposed K_L
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.intrinsics, b.intrinsics)
    assert (root / refs["0001/sunset/left/0000"].file("depth")).read_bytes()[512:516] == b"\x89HDF"


def test_right_camera_uses_k_r_or_falls_back(tree):
    root, expected = tree
    src = EdenSource(root)
    refs = {r.id: r for r in src.discover().refs}
    right = src.load(refs["0001/clear/right/0000"])
    np.testing.assert_allclose(right.intrinsics, K_RIGHT, atol=1e-6)
    assert "counters" not in right.meta
    fallback = src.load(refs["0001/clear/right/0001"])
    np.testing.assert_allclose(fallback.intrinsics, K_LEFT, atol=1e-6)
    assert fallback.meta["counters"] == {"k_right_from_left": 1}
    with pytest.raises(ValueError, match="K_R"):
        EdenSource(root, right_k_fallback_left=False).load(refs["0001/clear/right/0001"])


def test_wrong_conventions_exceed_tolerance(tree):
    root, expected = tree
    ref = next(r for r in EdenSource(root).discover().refs if r.id == "0001/clear/left/0000")
    exp = expected[ref.id]
    assert rel_err(EdenSource(root, depth_kind="ray").load(ref), exp) > 1e4 * REL_TOL
    assert rel_err(EdenSource(root, pixel_convention="int-centre").load(ref), exp) > 1e4 * REL_TOL
    assert rel_err(EdenSource(root, depth_channel=1).load(ref), exp) > 0.1  # the decoy channel
    v73 = next(r for r in EdenSource(root).discover().refs if r.id == "0001/sunset/left/0000")
    with pytest.raises(ValueError, match="not a pinhole K"):  # the transposed K taken as is
        EdenSource(root, k_layout="standard").load(v73)


def test_k_helpers():
    k = np.array([[10.0, 0, 3.0], [0, 12.0, 2.0], [0, 0, 1]])
    np.testing.assert_array_equal(standard_k(k.T, "auto", "x"), k)
    np.testing.assert_array_equal(standard_k(k, "auto", "x"), k)
    assert corner_k(k, "corner")[0, 2] == 3.0
    assert corner_k(k, "int-centre")[0, 2] == 3.5
    assert corner_k(k, "one-based")[0, 2] == 2.5  # MATLAB centre of pixel 1 at 1
    with pytest.raises(ValueError, match="3x3"):
        standard_k(np.eye(2), "auto", "x")


def test_nonfinite_sky_option(tree):
    root, expected = tree
    ref = EdenSource(root).discover().refs[0]
    exp = expected[ref.id]
    s = EdenSource(root, nonfinite_is_sky=True).load(ref)
    np.testing.assert_array_equal(s.sky, exp.sky)
    np.testing.assert_array_equal(s.valid, exp.valid)
    assert EdenSource.Options().nonfinite_is_sky is False
    far = EdenSource(root, nonfinite_is_sky=True, sky_min_depth=10.0).load(ref)
    z = exp.depth
    np.testing.assert_array_equal(far.sky, exp.sky | (np.isfinite(z) & (z >= 10.0)))
    assert not (far.valid & far.sky).any()


def test_corrupt_mat_lands_in_failures(tmp_path):
    expected = write_eden(tmp_path / "raw")
    bad = tmp_path / "raw" / "Depth" / "0001" / "sunset" / "0001_L.mat"
    bad.write_bytes(bad.read_bytes()[:700])
    report = convert(
        ConvertConfig(
            source="eden", src=tmp_path / "raw", out=tmp_path / "out", use_ray=False, progress=False
        )
    )
    assert report.discovered == len(expected)
    assert report.failed == 1 and report.converted == len(expected) - 1
    assert report.counters.get("k_right_from_left") == 1
    (failure,) = read_failures(tmp_path / "out")
    assert failure["source"] == "Depth/0001/sunset/0001_L.mat" and "0001_L.mat" in failure["reason"]


def test_missing_files_and_bad_shapes_raise(tmp_path):
    write_mat_v5(tmp_path / "Depth" / "s" / "clear" / "0000_L.mat", {"Depth": np.ones((H, W, 1), np.float32)})
    src = EdenSource(tmp_path)
    (ref,) = src.discover().refs
    with pytest.raises(Exception, match="0000_L.png"):
        src.load(ref)
    with pytest.raises(FileNotFoundError, match="Depth"):
        EdenSource(tmp_path / "Depth").discover()
    write_mat_v5(tmp_path / "Depth" / "s" / "clear" / "0000_L.mat", {"Other": np.ones((H, W))})
    with pytest.raises(ValueError, match="Depth"):
        src.read_depth(tmp_path / "Depth" / "s" / "clear" / "0000_L.mat")


def test_depth_contract_refuses_implausible_metric_depth(tree):
    root, expected = tree
    ref = EdenSource(root).discover().refs[0]
    with pytest.raises(CodecError, match="EDEN depth .*outside the plausible 0.001..100000") as e:
        EdenSource(root, depth_scale=1e5).load(ref)  # a wrong scale makes kilometre-scale gardens
    assert ref.file("depth") in str(e.value)
    with pytest.raises(CodecError, match="outside the plausible"):
        EdenSource(root, depth_scale=1e-5).load(ref)  # values below 1 mm
