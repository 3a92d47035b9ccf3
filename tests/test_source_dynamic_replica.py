"""Dynamic Replica converter: float16-in-uint16 depth, PyTorch3D NDC intrinsics (both formats), both cameras."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.raw.codecs import read_png_u16, write_json_gz
from datakit.sources import get_source
from datakit.sources.dynamic_replica import DynamicReplicaSource, ndc_to_pixels
from tests.fixtures.dynamic_replica import K_PIX, SEQ, H, W, write_dynamic_replica

# float16 depth keeps 11 significant bits: each point is off by at most 2^-11 ~ 4.9e-4 of its norm (the rays are
# exact). 1e-3 relative leaves margin; a half-pixel principal-point shift moves points by 0.5 / fx ~ 2.8e-2 of z.
REL_TOL = 1e-3


def rel_err(sample, exp) -> float:
    p = exp.points[exp.valid]
    d = np.linalg.norm(sample.points[exp.valid].astype(np.float64) - p, axis=-1)
    return float((d / np.linalg.norm(p, axis=-1)).max())


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("dynrep")
    return root, write_dynamic_replica(root)


def test_ndc_conversion_worked_example():
    # datasets.md sec. 10: size [4, 6], focal 1.5, principal point (0.1, -0.2), isotropic -> s = 2
    assert ndc_to_pixels([1.5, 1.5], [0.1, -0.2], "ndc_isotropic", 6, 4) == pytest.approx(
        (3.0, 3.0, 2.8, 2.4)
    )
    # per-axis scale (3, 2) for ndc_norm_image_bounds
    assert ndc_to_pixels([1.5, 1.5], [0.1, -0.2], "ndc_norm_image_bounds", 6, 4) == pytest.approx(
        (4.5, 3.0, 2.7, 2.4)
    )
    assert ndc_to_pixels(2.0, [0, 0], "NDC_ISOTROPIC", 6, 4) == pytest.approx((4.0, 4.0, 3.0, 2.0))
    with pytest.raises(ValueError, match="intrinsics_format"):
        ndc_to_pixels([1, 1], [0, 0], "screen", 6, 4)


def test_discovery_both_cameras_and_real_excluded(tree):
    root, expected = tree
    assert get_source("dynamic_replica") is DynamicReplicaSource
    disc = DynamicReplicaSource(root).discover()
    assert [r.id for r in disc.refs] == sorted(expected)
    assert {r.camera for r in disc.refs} == {"left", "right"}
    assert all(r.hw == (H, W) for r in disc.refs)
    assert disc.refs[0].source == f"valid/{SEQ}_source_left/depths/{SEQ}_source_left_0000.geometric.png"
    assert len(disc.excluded) == 1 and "real" in disc.excluded[0].reason
    only_left = DynamicReplicaSource(root, cameras=("left",)).discover()
    assert {r.camera for r in only_left.refs} == {"left"}


def test_points_match_analytic_scene(tree):
    root, expected = tree
    src = DynamicReplicaSource(root)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref)
        np.testing.assert_array_equal(s.valid, exp.valid)
        assert exp.valid.sum() == H * W - 1 and not s.sky.any()
        assert rel_err(s, exp) < REL_TOL, ref.id
        np.testing.assert_allclose(s.intrinsics, exp.k, atol=1e-5)
        fx, fy, cx, cy = K_PIX[ref.camera]
        assert (
            s.intrinsics[0, 0],
            s.intrinsics[1, 1],
            s.intrinsics[0, 2],
            s.intrinsics[1, 2],
        ) == pytest.approx((fx, fy, cx, cy), abs=1e-5)
        assert s.meta["split"] == "valid" and s.meta["camera"] == ref.camera


def test_wrong_conventions_exceed_tolerance(tree):
    root, expected = tree
    refs = DynamicReplicaSource(root).discover().refs
    for ref in refs[:1] + refs[-1:]:  # one left (isotropic), one right (norm image bounds)
        exp = expected[ref.id]
        assert (
            rel_err(DynamicReplicaSource(root, pixel_convention="int-centre").load(ref), exp) > 10 * REL_TOL
        )
        # the other NDC format for the same numbers
        other = (
            "ndc_norm_image_bounds" if ref.get("intrinsics_format") == "ndc_isotropic" else "ndc_isotropic"
        )
        extra = tuple((k, other if k == "intrinsics_format" else v) for k, v in ref.extra)
        swapped = type(ref)(ref.scene, ref.frame, ref.camera, ref.files, ref.hw, extra)
        assert rel_err(DynamicReplicaSource(root).load(swapped), exp) > 10 * REL_TOL
        # the principal point without PyTorch3D's sign flip (cx = W/2 + p * s)
        pp = tuple(-v for v in ref.get("principal_point"))
        extra = tuple((k, pp if k == "principal_point" else v) for k, v in ref.extra)
        flipped = type(ref)(ref.scene, ref.frame, ref.camera, ref.files, ref.hw, extra)
        assert rel_err(DynamicReplicaSource(root).load(flipped), exp) > 10 * REL_TOL
    # reading the PNG as plain uint16 depth instead of float16 bit patterns is wildly off
    raw = read_png_u16(root / refs[0].source).astype(np.float64)
    z = expected[refs[0].id].points[..., 2]
    assert np.abs(raw - z)[expected[refs[0].id].valid].min() > 1000


@pytest.mark.parametrize("layout", ["flat", "split_beside"])
def test_other_layouts(tmp_path, layout):
    expected = write_dynamic_replica(tmp_path, layout=layout)
    src = DynamicReplicaSource(tmp_path)
    refs = src.discover().refs
    assert [r.id for r in refs] == sorted(expected)
    s = src.load(refs[-1])
    assert rel_err(s, expected[refs[-1].id]) < REL_TOL


def test_scale_adjustment_option(tmp_path):
    expected = write_dynamic_replica(tmp_path)
    import gzip
    import json

    annot = tmp_path / "valid" / "frame_annotations_valid.jgz"
    records = json.loads(gzip.decompress(annot.read_bytes()))
    for r in records:
        r["depth"]["scale_adjustment"] = 2.0
    write_json_gz(annot, records)
    ref = DynamicReplicaSource(tmp_path).discover().refs[0]
    exp = expected[ref.id]
    assert (
        rel_err(DynamicReplicaSource(tmp_path).load(ref), exp) < REL_TOL
    )  # ignored by default (official loader)
    scaled = DynamicReplicaSource(tmp_path, apply_scale_adjustment=True).load(ref)
    np.testing.assert_allclose(scaled.points[exp.valid], 2.0 * exp.points[exp.valid], rtol=REL_TOL, atol=1e-6)
    assert scaled.meta["scale_adjustment"] == 2.0


def test_corrupt_depth_lands_in_failures(tmp_path):
    expected = write_dynamic_replica(tmp_path / "raw")
    refs = DynamicReplicaSource(tmp_path / "raw").discover().refs
    bad = tmp_path / "raw" / refs[1].source
    bad.write_bytes(bad.read_bytes()[:40])
    report = convert(
        ConvertConfig(
            source="dynamic_replica",
            src=tmp_path / "raw",
            out=tmp_path / "out",
            use_ray=False,
            progress=False,
        )
    )
    assert report.discovered == len(expected) and report.excluded == 1
    assert report.failed == 1 and report.converted == len(expected) - 1
    (failure,) = read_failures(tmp_path / "out")
    assert failure["source"] == refs[1].source and bad.name in failure["reason"]


def test_bad_annotations_raise_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="frame_annotations"):
        DynamicReplicaSource(tmp_path).discover()
    write_json_gz(tmp_path / "valid" / "frame_annotations_valid.jgz", [{"sequence_name": "x"}])
    with pytest.raises(ValueError, match="record 0"):
        DynamicReplicaSource(tmp_path).discover()
    (tmp_path / "valid" / "frame_annotations_valid.jgz").write_bytes(b"\x1f\x8b garbage")
    with pytest.raises(ValueError, match="frame_annotations_valid.jgz"):
        DynamicReplicaSource(tmp_path).discover()


def test_depth_contract_refuses_a_plain_uint16_depth(tmp_path):
    """A millimetre uint16 PNG in the depths folder: its values read as float16 bits include negative depths."""
    from datakit.raw.codecs import CodecError, write_png_u16

    write_dynamic_replica(tmp_path)
    src = DynamicReplicaSource(tmp_path)
    ref = src.discover().refs[0]
    src.load(ref)
    mm = np.linspace(500, 60000, H * W).reshape(H, W).astype(np.uint16)  # 0.5 .. 60 m in mm
    write_png_u16(tmp_path / ref.source, mm)
    with pytest.raises(
        CodecError, match="Dynamic Replica depth: .* values lie outside the plausible 0..65504"
    ) as e:
        src.load(ref)
    assert ref.source in str(e.value)
