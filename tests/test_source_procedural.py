"""procedural converter: uint16 mm planar z + sky mask + JSON intrinsics, from analytic scenes and from renders.

The fixture writer is ``write_analytic_tree`` below: the analytic scenes of tests/analytic_scene.py written with
``datakit.synth.write_scene``, i.e. in the dataset's own layout and encoding (kept here rather than in
tests/fixtures/ because the dataset's writer already lives in the package).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.geometry import camera_rays, intrinsics_matrix
from datakit.raw.codecs import write_png_u16
from datakit.sources import get_source
from datakit.sources.procedural import ProceduralSource
from datakit.synth import RenderedScene, SynthConfig, render_sample, write_raw, write_scene
from tests.analytic_scene import checker_image, render

H, W = 24, 40
K = intrinsics_matrix(30.0, 31.5, 20.3, 11.6)  # corner convention, fx != fy and off-centre: a swap shows


def tolerance(k: np.ndarray, h: int, w: int) -> np.ndarray:
    """Per-pixel bound on |point error|: 0.5 mm of z rounding scaled by the z = 1 ray length, plus float32."""
    return 0.5e-3 * np.linalg.norm(camera_rays(k, h, w, "corner"), axis=-1) + 1e-5


@dataclass
class Expected:
    points: np.ndarray  # float64 exact
    valid: np.ndarray
    sky: np.ndarray


def write_analytic_tree(root: Path) -> dict[str, Expected]:
    """scenes/analytic_indoor (no sky) and scenes/analytic_outdoor (sky beyond 60 m) under ``root``."""
    expected = {}
    for i, kind in enumerate(("indoor", "outdoor")):
        a = render(K, H, W, kind, "corner", max_distance=60.0)
        scene = RenderedScene(
            image=checker_image(H, W, seed=i),
            z=a.z,
            sky=a.sky,
            k=K,
            meta={"kind": kind},
            instance=np.where(a.sky, -1, 0).astype(np.int16),
            normal=np.zeros((H, W, 3), np.float32),
        )
        write_scene(root / "scenes" / f"analytic_{kind}", scene)
        expected[f"analytic_{kind}/cam0/0"] = Expected(a.points, ~a.sky, a.sky)
    return expected


@pytest.fixture()
def tree(tmp_path):
    return tmp_path, write_analytic_tree(tmp_path)


def point_error(sample, exp: Expected) -> np.ndarray:
    return np.linalg.norm(
        sample.points.astype(np.float64) - np.where(exp.valid[..., None], exp.points, 0), axis=-1
    )


def test_discovery(tree):
    root, expected = tree
    assert get_source("procedural") is ProceduralSource
    refs = ProceduralSource(root).discover().refs
    assert [r.id for r in refs] == sorted(expected)
    assert refs[0].files == (
        ("rgb", "scenes/analytic_indoor/rgb.png"),
        ("depth", "scenes/analytic_indoor/depth.png"),
        ("sky", "scenes/analytic_indoor/sky.png"),
        ("intrinsics", "scenes/analytic_indoor/intrinsics.json"),
    )
    assert refs[0].hw == (H, W)
    # the scenes/ folder itself as --src
    inner = ProceduralSource(root / "scenes").discover().refs
    assert [r.id for r in inner] == sorted(expected) and inner[0].files[0] == (
        "rgb",
        "analytic_indoor/rgb.png",
    )
    assert ProceduralSource(root / "scenes").load(inner[1]).sky.any()


def test_points_masks_intrinsics_match_analytic(tree):
    root, expected = tree
    src = ProceduralSource(root)
    tol = tolerance(K, H, W)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref)
        np.testing.assert_array_equal(s.sky, exp.sky)
        np.testing.assert_array_equal(s.valid, exp.valid)
        assert not (s.valid & s.sky).any()
        err = point_error(s, exp)
        assert np.all(err[exp.valid] <= tol[exp.valid]), (ref.id, float(err[exp.valid].max()))
        np.testing.assert_allclose(s.intrinsics, K, atol=1e-5)
        assert s.intrinsics.dtype == np.float32 and s.image.shape == (H, W, 3)
        assert (
            s.meta["counters"] == {"sky_sentinel_disagree_px": 0}
            and s.meta["kind"] == ref.scene.split("_")[1]
        )
    assert expected["analytic_outdoor/cam0/0"].sky.any() and not expected["analytic_indoor/cam0/0"].sky.any()


def test_wrong_conventions_exceed_tolerance(tree):
    root, expected = tree
    ref = ProceduralSource(root).discover().refs[0]  # indoor: every pixel valid
    exp = expected[ref.id]
    tol = tolerance(K, H, W)
    assert np.all(point_error(ProceduralSource(root).load(ref), exp) <= tol)
    # planar z read as ray distance: wrong by up to ~1 - 1/|ray| at the corners
    as_ray = ProceduralSource(root, depth_kind="ray").load(ref)
    assert (point_error(as_ray, exp) / tol).max() > 10
    # the same numbers declared int-centre shift the principal point by half a pixel
    intr_path = root / ref.file("intrinsics")
    intr = json.loads(intr_path.read_text())
    intr_path.write_text(json.dumps({**intr, "convention": "int-centre"}))
    shifted = ProceduralSource(root).load(ref)
    np.testing.assert_allclose(shifted.intrinsics[:2, 2], K[:2, 2] + 0.5, atol=1e-5)
    assert (point_error(shifted, exp) / tol).max() > 10


def test_sky_mask_wins_over_the_sentinel_and_counts_disagreement(tree):
    root, expected = tree
    ref = ProceduralSource(root).discover().refs[1]  # outdoor
    exp = expected[ref.id]
    depth_path = root / ref.file("depth")
    from datakit.raw.codecs import read_png_u16

    depth = read_png_u16(depth_path)
    r, c = np.argwhere(exp.sky)[0]
    vr, vc = np.argwhere(exp.valid)[0]
    depth[r, c] = 1234  # a sky pixel with a depth: still sky
    depth[vr, vc] = 0  # a non-sky pixel without depth: invalid, not sky
    write_png_u16(depth_path, depth)
    s = ProceduralSource(root).load(ref)
    assert s.sky[r, c] and not s.valid[r, c]
    assert not s.sky[vr, vc] and not s.valid[vr, vc]
    assert s.meta["counters"]["sky_sentinel_disagree_px"] == 2


def test_corrupt_and_missing_files_name_the_file(tree):
    root, _ = tree
    refs = ProceduralSource(root).discover().refs
    depth = root / refs[0].file("depth")
    depth.write_bytes(depth.read_bytes()[: len(depth.read_bytes()) // 2])  # truncated PNG
    with pytest.raises(ValueError, match="analytic_indoor/depth.png"):
        ProceduralSource(root).load(refs[0])
    (root / refs[1].file("intrinsics")).unlink()
    refs = ProceduralSource(root).discover().refs  # still discovered, size unknown
    assert len(refs) == 2 and refs[1].hw is None
    with pytest.raises(ValueError, match="analytic_outdoor/intrinsics.json"):
        ProceduralSource(root).load(refs[1])


def test_size_mismatch_names_the_file(tree):
    root, _ = tree
    ref = ProceduralSource(root).discover().refs[0]
    write_png_u16(root / ref.file("depth"), np.ones((H, W + 1), np.uint16))
    with pytest.raises(ValueError, match="depth.png.*differs"):
        ProceduralSource(root).load(ref)


def test_render_convert_read_back(tmp_path):
    """datakit synth -> convert (in-process) -> shards: the stored point map is the render's, a truncated PNG
    lands in failures.parquet naming the file while the other samples convert."""
    cfg = SynthConfig(n=4, size=(H, W), seed=5)
    write_raw(tmp_path / "raw", cfg, progress=False)
    bad = tmp_path / "raw" / "scenes" / "train_000002" / "rgb.png"
    bad.write_bytes(bad.read_bytes()[:100])
    report = convert(
        ConvertConfig(
            source="procedural", src=tmp_path / "raw", out=tmp_path / "out", use_ray=False, progress=False
        )
    )
    assert (report.discovered, report.converted, report.failed) == (4, 3, 1)
    assert report.counters.get("sky_sentinel_disagree_px", 0) == 0
    (failure,) = read_failures(tmp_path / "out")
    assert failure["id"] == "procedural/train_000002/cam0/0"
    assert "train_000002/rgb.png" in failure["reason"]
    from datakit import read_sample

    scene = render_sample(cfg, 0)
    s = read_sample(str(tmp_path / "out" / "manifest.parquet"), 0)
    assert s.meta["scene"] == "train_000000"
    np.testing.assert_array_equal(s.sky, scene.sky)
    np.testing.assert_array_equal(s.valid, ~scene.sky)
    np.testing.assert_array_equal(s.image, scene.image)
    exact = camera_rays(scene.k, H, W, "corner") * np.where(scene.sky, 0, scene.z)[..., None]
    err = np.linalg.norm(s.points.astype(np.float64) - exact, axis=-1)[s.valid]
    norm = np.linalg.norm(exact, axis=-1)[s.valid]
    assert np.all(err <= 1e-3 * norm + 1e-3)  # shards store float16 points (2^-11 relative) after mm rounding
