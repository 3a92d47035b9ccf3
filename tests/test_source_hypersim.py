"""Hypersim converter: exact M_cam_from_uv cameras (all 482 real rows), analytic fixtures in the official encoding,
the real ai_037_002 frame's planar room, release/split selection, tone mapping and failures."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures
from datakit.geometry import camera_rays, intrinsics_matrix, points_from_rays, rays_from_matrix
from datakit.raw.codecs import read_hdf5, write_hdf5
from datakit.sources import get_source
from datakit.sources.hypersim import HypersimOptions, read_camera_table
from pipelines.real_data import missing_reason, real_data_path
from tests.fixtures.hypersim import (
    CAMERAS,
    NAN_PIXEL,
    H,
    W,
    camera_row,
    pixel_to_ray,
    write_camera_csv,
    write_frame,
    write_split_csv,
)

REAL = real_data_path("hypersim")
REAL_CSV = REAL / "metadata_camera_parameters.csv"
needs_real = pytest.mark.skipif(not REAL_CSV.is_file(), reason=missing_reason(REAL_CSV))

# float16 depth: round-to-nearest error <= 2^-11 of the value (half an ulp), carried along the unit ray; + float32.
REL_TOL = 2.0**-11
ABS_TOL = 2e-6
NAIVE_FOCAL_1024 = (
    886.81  # the one focal Marigold / Depth-Anything-V2 / Lotus use for every scene (at W = 1024)
)


def _source(root, **opts):
    return get_source("hypersim")(root, HypersimOptions(**opts))


def _excess(points, exp_points, valid) -> float:
    """max over valid pixels of |error| - tolerance (<= 0 means within the float16 tolerance everywhere)."""
    p = points[valid].astype(np.float64)
    e = exp_points[valid]
    tol = REL_TOL * np.linalg.norm(e, axis=-1) + ABS_TOL
    return float(np.max(np.linalg.norm(p - e, axis=-1) - tol))


def _naive_points(depth: np.ndarray) -> np.ndarray:
    """What the widely used loaders do: one centred pinhole with focal 886.81 px (scaled to the width)."""
    h, w = depth.shape
    f = NAIVE_FOCAL_1024 * w / 1024.0
    return points_from_rays(camera_rays(intrinsics_matrix(f, f, w / 2, h / 2), h, w, "corner"), depth, "ray")


def _land(rays_cv: np.ndarray, p_proj: np.ndarray, w: int, h: int) -> np.ndarray:
    """Corner-convention pixel where the dataset's own OpenGL projection M_proj puts a point on each ray."""
    gl = rays_cv * np.array([1.0, -1.0, -1.0]) * 3.7  # OpenCV -> OpenGL camera axes, a point 3.7 units out
    clip = np.c_[gl, np.ones(len(gl))] @ p_proj.T
    ndc = clip[:, :2] / clip[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) * w / 2, (1 - ndc[:, 1]) * h / 2], axis=-1)


def _real_rows() -> list[dict]:
    with REAL_CSV.open(newline="") as fh:
        return list(csv.DictReader(fh))


# -- every camera of the dataset --------------------------------------------------------------------------------


@needs_real
def test_every_real_camera_row_projects_back_onto_its_pixels():
    """For each of the 482 rows: the converter's pixel->ray map, projected with that row's own M_proj (the
    dataset's OpenGL projection, independent of M_cam_from_uv), lands on the pixel centre. The naive centred
    camera misses by pixels on more than half of the rows."""
    rows = _real_rows()
    cams = read_camera_table(str(REAL_CSV))
    assert len(rows) == len(cams) == 482
    kinds = {"standard": 0, "shift": 0, "tilt": 0}
    worst, worst_rect, naive_miss = 0.0, 0.0, 0
    for row in rows:
        cam = cams[row["scene_name"]]
        w, h = cam.width, cam.height
        p_proj = np.array([float(row[f"M_proj_{i}{j}"]) for i in range(4) for j in range(4)]).reshape(4, 4)
        cols = np.r_[np.arange(0, w, 37), w - 1]
        rws = np.r_[np.arange(0, h, 29), h - 1]
        cc, rr = np.meshgrid(cols + 0.5, rws + 0.5)
        pix = np.stack([cc.ravel(), rr.ravel(), np.ones(cc.size)], axis=-1)

        rays = pix @ cam.pixel_to_ray().T
        assert np.all(rays[:, 2] > 0), row["scene_name"]  # every pixel looks forward (OpenCV +z)
        worst = max(worst, float(np.abs(_land(rays, p_proj, w, h) - pix[:, :2]).max()))
        k_rect, r = cam.rectification()
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.linalg.det(r) > 0
        assert (
            k_rect[1, 0] == 0
            and k_rect[2, 0] == 0
            and k_rect[2, 1] == 0
            and k_rect[0, 0] > 0
            and k_rect[1, 1] > 0
        )
        proj = (r @ rays.T).T @ k_rect.T  # pinhole K' in the rotated frame reproduces the pixels too
        worst_rect = max(worst_rect, float(np.abs(proj[:, :2] / proj[:, 2:] - pix[:, :2]).max()))
        k = cam.intrinsics()
        if k is not None:
            proj = rays @ k.T
            assert np.abs(proj[:, :2] / proj[:, 2:] - pix[:, :2]).max() < 1e-6
        m = cam.m
        kinds["tilt" if cam.tilted else "shift" if (m[0, 2] or m[1, 2]) else "standard"] += 1
        assert (k is None) == cam.tilted
        f = NAIVE_FOCAL_1024 * w / 1024.0
        naive = pix @ np.linalg.inv(intrinsics_matrix(f, f, w / 2, h / 2)).T
        naive_miss += float(np.abs(_land(naive, p_proj, w, h) - pix[:, :2]).max()) > 1.0
    assert worst < 1e-6 and worst_rect < 1e-6
    assert kinds == {"standard": 194, "shift": 10, "tilt": 278}  # datasets.md's count of the table
    assert naive_miss > len(rows) / 2, naive_miss  # measured: 278 + 10 rows of 482


@needs_real
def test_every_real_camera_row_converts_an_analytic_scene_exactly(tmp_path):
    """End to end (files -> discover -> load) for all 482 cameras at 12 x 16 px (M_cam_from_uv is resolution free):
    the converted points match the analytic scene within float16 precision for every row, in both output frames;
    the naive centred conversion breaks the tolerance on more than half of the rows."""
    h, w = 12, 16
    rows = _real_rows()
    fixture_rows, expected = [], {}
    for row in rows:
        m = tuple(float(row[f"M_cam_from_uv_{i}{j}"]) for i in range(3) for j in range(3))
        fixture_rows.append(camera_row(row["scene_name"], m, h, w))
        expected[row["scene_name"]] = write_frame(
            tmp_path, row["scene_name"], "cam_00", 0, m, h, w, entity=False, nan_rows=0
        )
    write_camera_csv(tmp_path / "metadata_camera_parameters.csv", fixture_rows)
    cam_src, rect_src = _source(tmp_path), _source(tmp_path, axes="rectified")
    refs = cam_src.discover().refs
    assert len(refs) == 482
    naive_fail = 0
    for ref in refs:
        exp = expected[ref.scene]
        s = cam_src.load(ref).validate()
        assert np.array_equal(s.valid, exp.valid), ref.scene
        assert _excess(s.points, exp.points, exp.valid) <= 0, ref.scene
        assert (s.intrinsics is None) == (s.meta["camera_model"] == "tilt-shift"), ref.scene
        if s.intrinsics is not None:  # untilted: the rotation is the identity and K is K'
            np.testing.assert_allclose(s.intrinsics, exp.k_rectified, rtol=1e-6, atol=1e-6)
        sr = rect_src.load(ref).validate()
        assert _excess(sr.points, exp.points_rectified, exp.valid) <= 0, ref.scene
        np.testing.assert_allclose(sr.intrinsics, exp.k_rectified, rtol=1e-5, atol=1e-4)
        depth = read_hdf5(tmp_path / ref.file("depth"))
        naive_fail += _excess(_naive_points(depth), exp.points, exp.valid) > 0
    assert naive_fail > len(refs) / 2, naive_fail


# -- analytic fixtures at 30 x 44 -------------------------------------------------------------------------------


@pytest.fixture
def tree(tmp_path):
    rows, expected, split = [], {}, []
    for scene, m in CAMERAS.items():
        rows.append(camera_row(scene, m))
        for fid in (0, 1):
            expected[f"{scene}/cam_00/{fid:04d}"] = write_frame(tmp_path, scene, "cam_00", fid, m)
            split.append((scene, "cam_00", fid, True, "", "train"))
    write_camera_csv(tmp_path / "metadata_camera_parameters.csv", rows)
    write_split_csv(tmp_path / "metadata_images_split_scene_v1.csv", split)
    return tmp_path, expected


def test_decode_matches_analytic_scene(tree):
    root, expected = tree
    src = _source(root)
    refs = src.discover().refs
    assert [r.id for r in refs] == sorted(expected)
    for ref in refs:
        exp = expected[ref.id]
        s = src.load(ref).validate()
        assert s.image.shape == (H, W, 3)
        assert np.array_equal(s.valid, exp.valid) and not s.valid[NAN_PIXEL], ref.id
        assert not s.sky.any()
        assert _excess(s.points, exp.points, exp.valid) <= 0, ref.id
        assert np.array_equal(s.image, exp.image), ref.id  # official tone map, render_entity_id mask
        assert s.meta["tonemap_mask"] == "render_entity_id" and s.meta["partition"] == "train"
        assert s.meta["counters"]["nan_entity_disagree_px"] == 0
        tilted = CAMERAS[ref.scene][6] != 0 or CAMERAS[ref.scene][7] != 0
        assert s.meta["counters"]["tilted_camera_frames"] == int(tilted)
        if tilted:
            assert s.intrinsics is None
            b = np.asarray(s.meta["pixel_to_ray"])  # the exact camera is carried in meta instead
            np.testing.assert_allclose(b, pixel_to_ray(CAMERAS[ref.scene], H, W), rtol=1e-12)
        else:
            np.testing.assert_allclose(s.intrinsics, exp.k_rectified, rtol=1e-6)
    centred = src.load(
        refs[0]
    )  # ai_001_001: fx = W / (2 * 0.57735), fy = H / (2 * 0.43301), c = (22, 15) corner
    np.testing.assert_allclose(centred.intrinsics, [[38.1051, 0, 22], [0, 34.6410, 15], [0, 0, 1]], atol=1e-3)


def test_rectified_frame_is_an_exact_pinhole(tree):
    root, expected = tree
    src = _source(root, axes="rectified")
    for ref in src.discover().refs:
        exp = expected[ref.id]
        s = src.load(ref).validate()
        assert _excess(s.points, exp.points_rectified, exp.valid) <= 0, ref.id
        np.testing.assert_allclose(s.intrinsics, exp.k_rectified, rtol=1e-5, atol=1e-4)
        # the same geometry: the two frames differ by the rotation R only
        cam = _source(root).load(ref)
        np.testing.assert_allclose(cam.points[exp.valid] @ exp.r.T, s.points[exp.valid], atol=1e-5)
    k = _source(root, axes="rectified").load(next(r for r in src.discover().refs if r.scene == "ai_026_006"))
    assert abs(k.meta["tilt_deg"] - 41.5) < 0.01  # datasets.md: the worst row, ai_026_006, is tilted 41.5 deg
    assert k.intrinsics[1, 2] > H  # principal point far below the image (cy = 971.6 of 768 at full size)
    np.testing.assert_allclose(k.intrinsics[1, 2] / H, 971.617566 / 768, rtol=1e-5)


def test_wrong_conventions_break_the_match(tree):
    """Each classic mistake, applied to the same files, exceeds the float16 tolerance."""
    root, expected = tree
    src = _source(root)
    for ref in src.discover().refs:
        exp = expected[ref.id]
        depth = read_hdf5(root / ref.file("depth"))
        b = pixel_to_ray(CAMERAS[ref.scene], H, W)
        good = points_from_rays(rays_from_matrix(b, H, W, "corner"), depth, "ray")
        assert _excess(good, exp.points, exp.valid) <= 0
        half_pixel = points_from_rays(rays_from_matrix(b, H, W, "int-centre"), depth, "ray")
        assert _excess(half_pixel, exp.points, exp.valid) > 0.01, ref.id
        as_z = points_from_rays(rays_from_matrix(b, H, W, "corner"), depth, "z")
        assert _excess(as_z, exp.points, exp.valid) > 0.05, ref.id
        if ref.scene != "ai_001_001":  # the one centred camera is what the naive loaders assume
            assert _excess(_naive_points(depth), exp.points, exp.valid) > 0.01, ref.id
    # and the shipped converter is not one of them
    s = src.load(src.discover().refs[-1])
    assert _excess(s.points, expected[s.sample_id.split("/", 1)[1]].points, s.valid) <= 0


def test_no_geometry_rule_and_entity_mask(tree):
    root, expected = tree
    ref = _source(root).discover().refs[0]
    exp = expected[ref.id]
    s = _source(root, no_geometry="sky").load(ref).validate()
    assert np.array_equal(s.sky, ~exp.valid) and np.array_equal(s.valid, exp.valid)
    # render_entity_id -1 on a pixel with finite depth: invalid (and counted), unless the mask is switched off
    ent_path = root / ref.file("entity")
    ids = read_hdf5(ent_path)
    ids[20, 20] = -1
    write_hdf5(ent_path, ids)
    s = _source(root).load(ref)
    assert not s.valid[20, 20] and s.meta["counters"]["nan_entity_disagree_px"] == 1
    assert _source(root, use_entity_mask=False).load(ref).valid[20, 20]
    # without the optional entity file the tone map falls back to the finite-depth mask
    ent_path.unlink()
    s = _source(root).load(ref)
    assert s.meta["tonemap_mask"] == "finite_depth" and np.array_equal(s.valid, exp.valid)
    assert np.array_equal(s.image, exp.image)


def test_tonemap_without_mask_would_differ(tree):
    """The NaN block covers > 10 % of pixels with brightness 1000: an unmasked percentile darkens everything."""
    from datakit.sources.hypersim import tonemap

    root, expected = tree
    ref = _source(root).discover().refs[0]
    rgb = read_hdf5(root / ref.file("rgb"))
    unmasked, _ = tonemap(rgb, np.ones(rgb.shape[:2], dtype=bool))
    valid = expected[ref.id].valid
    assert not np.array_equal(unmasked, expected[ref.id].image)
    assert unmasked[valid].max() < 100  # 204 with the mask


# -- selection --------------------------------------------------------------------------------------------------


def test_release_split_and_frame_pairing(tmp_path):
    m = CAMERAS["ai_001_001"]
    for fid in (0, 1, 2, 4, 5, 7):
        write_frame(tmp_path, "ai_001_001", "cam_00", fid, m, entity=fid != 1)
    nested = tmp_path / "downloads"
    write_frame(nested, "ai_036_008", "cam_01", 3, CAMERAS["ai_036_008"])
    colour_only = tmp_path / "ai_001_001/images/scene_cam_00_final_hdf5/frame.0003.color.hdf5"
    write_hdf5(colour_only, np.zeros((H, W, 3), np.float16))  # ml-hypersim#7: preview but no geometry
    write_camera_csv(
        tmp_path / "metadata_camera_parameters.csv",
        [camera_row("ai_001_001", m), camera_row("ai_036_008", CAMERAS["ai_036_008"])],
    )
    write_split_csv(
        tmp_path / "metadata_images_split_scene_v1.csv",
        [
            ("ai_001_001", "cam_00", 0, True, "", "train"),
            ("ai_001_001", "cam_00", 1, True, "", "train"),
            ("ai_001_001", "cam_00", 2, False, "CONTENT FLAGGED FOR REMOVAL", ""),
            ("ai_001_001", "cam_00", 3, True, "", "train"),
            ("ai_001_001", "cam_00", 4, True, "", "val"),
            ("ai_001_001", "cam_00", 5, False, "OUTSIDE VIEWING AREA (BAD TRAJECTORY)", ""),
            ("ai_036_008", "cam_01", 3, True, "", "test"),
        ],
    )
    d = _source(tmp_path).discover()
    assert [r.id for r in d.refs] == ["ai_001_001/cam_00/0000", "ai_001_001/cam_00/0001", "ai_001_001/cam_00/0004",
                                      "ai_036_008/cam_01/0003"]  # fmt: skip
    reasons = {e.path.rsplit("/", 1)[1]: e.reason for e in d.excluded}
    assert set(reasons) == {"frame.0002.depth_meters.hdf5", "frame.0003.color.hdf5", "frame.0005.depth_meters.hdf5",
                            "frame.0007.depth_meters.hdf5"}  # fmt: skip
    assert "CONTENT FLAGGED" in reasons["frame.0002.depth_meters.hdf5"]
    assert "no geometry" in reasons["frame.0003.color.hdf5"]
    assert "OUTSIDE VIEWING AREA" in reasons["frame.0005.depth_meters.hdf5"]
    assert "not listed" in reasons["frame.0007.depth_meters.hdf5"]
    nested_ref = d.refs[-1]
    assert nested_ref.file("depth").startswith("downloads/ai_036_008/") and nested_ref.hw == (H, W)
    s = _source(tmp_path).load(d.refs[1])  # frame 1 has no render_entity_id (optional)
    assert s.meta["tonemap_mask"] == "finite_depth" and s.meta["frame_id"] == 1
    # options: partitions, unlisted frames, releasing everything, no split table at all
    assert [r.frame for r in _source(tmp_path, partitions=("val",)).discover().refs] == ["0004"]
    assert "0007" in [r.frame for r in _source(tmp_path, include_unlisted=True).discover().refs]
    assert {"0002", "0005"} <= {r.frame for r in _source(tmp_path, public_only=False).discover().refs}
    (tmp_path / "metadata_images_split_scene_v1.csv").unlink()
    d = _source(tmp_path).discover()
    assert len(d.refs) == 7 and [e.reason for e in d.excluded] == [reasons["frame.0003.color.hdf5"]]


def test_corrupt_and_missing_files_land_in_failures(tree, tmp_path_factory):
    root, expected = tree
    bad_depth = root / "ai_036_008/images/scene_cam_00_geometry_hdf5/frame.0001.depth_meters.hdf5"
    bad_depth.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 40)  # HDF5 signature, then nothing
    (
        root / "ai_026_006/images/scene_cam_00_final_hdf5/frame.0000.color.hdf5"
    ).unlink()  # depth without colour
    write_frame(root, "ai_999_001", "cam_00", 0, CAMERAS["ai_001_001"])  # scene missing from the camera table
    with (root / "metadata_images_split_scene_v1.csv").open("a") as fh:
        fh.write("ai_999_001,cam_00,0,True,,train\n")
    out = tmp_path_factory.mktemp("out")
    report = convert(ConvertConfig(source="hypersim", src=root, out=out, use_ray=False, progress=False))
    assert report.discovered == 11 and report.failed == 3 and report.converted == 8
    failures = {f["id"]: f["reason"] for f in read_failures(out)}
    assert "frame.0001.depth_meters.hdf5" in failures["hypersim/ai_036_008/cam_00/0001"]
    assert "frame.0000.color.hdf5" in failures["hypersim/ai_026_006/cam_00/0000"]
    assert "metadata_camera_parameters.csv" in failures["hypersim/ai_999_001/cam_00/0000"]
    assert report.counters["tilted_camera_frames"] == 5  # ai_037_002, ai_047_001 x 2, ai_026_006 frame 1


# -- the real frame ---------------------------------------------------------------------------------------------


def _fit_plane(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = x.mean(0)
    n = np.linalg.svd(x - c, full_matrices=False)[2][2]
    return n, (x - c) @ n


def _ransac_planes(x: np.ndarray, count: int, thr: float, seed: int = 0) -> list[np.ndarray]:
    """Greedy RANSAC: the ``count`` largest planes (inlier masks, refined by least squares)."""
    rng = np.random.default_rng(seed)
    free = np.ones(len(x), dtype=bool)
    planes = []
    for _ in range(count):
        idx = np.flatnonzero(free)
        tri = x[rng.choice(idx, (300, 3))]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        keep = np.linalg.norm(n, axis=1) > 1e-9
        n = n[keep] / np.linalg.norm(n[keep], axis=1, keepdims=True)
        scores = [(np.abs((x[idx] - a) @ nn) < thr).sum() for a, nn in zip(tri[keep, 0], n)]
        best = int(np.argmax(scores))
        inl = free & (np.abs((x - tri[keep][best, 0]) @ n[best]) < thr)
        for _ in range(3):
            nn, _r = _fit_plane(x[inl])
            inl = free & (np.abs((x - x[inl].mean(0)) @ nn) < thr)
        planes.append(inl)
        free &= ~inl
    return planes


@needs_real
def test_real_frame_room_is_planar(tmp_path):
    """ai_037_002 (lens-shifted and slightly tilted): floor, sloped ceiling and back wall come out planar to
    millimetres and at right angles; the naive centred conversion of the same depth bends them by far more."""
    raw = tmp_path / "raw"
    shutil.copytree(REAL / "ai_037_002", raw / "ai_037_002")
    for name in ("metadata_camera_parameters.csv", "metadata_images_split_scene_v1.csv"):
        shutil.copy(REAL / name, raw / name)
    color = raw / "ai_037_002/images/scene_cam_00_final_hdf5/frame.0000.color.hdf5"
    # the real frame ships no colour: a placeholder, in the tmp copy
    write_hdf5(color, np.full((768, 1024, 3), 0.5, np.float16))
    src = _source(raw)
    refs = src.discover().refs
    assert [r.id for r in refs] == ["ai_037_002/cam_00/0000"]
    s = src.load(refs[0]).validate()
    assert s.intrinsics is None and s.meta["camera_model"] == "tilt-shift" and s.valid.all()
    depth = read_hdf5(raw / refs[0].file("depth"))
    stride = 4
    good = s.points[::stride, ::stride].reshape(-1, 3).astype(np.float64)
    naive = _naive_points(depth)[::stride, ::stride].reshape(-1, 3).astype(np.float64)
    planes = _ransac_planes(good, 3, thr=0.01)
    fractions = [p.mean() for p in planes]
    assert min(fractions) > 0.08, fractions  # three big planes: floor, sloped ceiling, back wall
    rms_good, rms_naive, p99_good, p99_naive, normals_good, normals_naive = [], [], [], [], [], []
    for p in planes:
        n, r = _fit_plane(good[p])
        n2, r2 = _fit_plane(naive[p])  # the same pixels, their own best plane
        rms_good.append(np.sqrt(np.mean(r**2)))
        rms_naive.append(np.sqrt(np.mean(r2**2)))
        p99_good.append(np.percentile(np.abs(r), 99))
        p99_naive.append(np.percentile(np.abs(r2), 99))
        normals_good.append(n)
        normals_naive.append(n2)
    # float16 depth at 3-13 m is quantised to 2-8 mm: residuals of a few millimetres are the data's own floor.
    # Measured: RMS 2.8 / 1.1 / 1.4 mm (p99 8.3 / 5.2 / 3.6 mm); naive 3.7 / 7.0 / 2.1 mm (p99 10.9 / 15.6 / 7.9 mm).
    assert max(rms_good) < 0.003 and max(p99_good) < 0.01, (rms_good, p99_good)
    assert all(b > g for b, g in zip(rms_naive, rms_good)), (rms_naive, rms_good)
    assert max(b / g for b, g in zip(rms_naive, rms_good)) > 4 and max(p99_naive) > 0.014, (
        rms_naive,
        p99_naive,
    )

    def angles(ns):
        return [np.degrees(np.arccos(abs(ns[i] @ ns[j]))) for i, j in ((0, 1), (0, 2), (1, 2))]

    right_good = [a for a in angles(normals_good) if abs(a - 90) < 5]
    right_naive = [a for a in angles(normals_naive) if abs(a - 90) < 5]
    assert len(right_good) == 2 and max(abs(a - 90) for a in right_good) < 0.2, angles(normals_good)
    assert max(abs(a - 90) for a in right_naive) > 0.8, angles(normals_naive)
    # the rectified frame is the same geometry rotated: equally planar
    rect = _source(raw, axes="rectified").load(refs[0])
    g2 = rect.points[::stride, ::stride].reshape(-1, 3).astype(np.float64)
    assert max(np.sqrt(np.mean(_fit_plane(g2[p])[1] ** 2)) for p in planes) < 0.003
    assert rect.intrinsics is not None and rect.intrinsics[0, 2] > 560  # shifted principal point (573.4)


def test_missing_camera_table_is_a_clear_error(tmp_path):
    write_frame(tmp_path, "ai_001_001", "cam_00", 0, CAMERAS["ai_001_001"])
    with pytest.raises(FileNotFoundError, match="metadata_camera_parameters.csv.*camera_csv option"):
        _source(tmp_path).discover()
    elsewhere = tmp_path / "meta" / "cams.csv"
    write_camera_csv(elsewhere, [camera_row("ai_001_001", CAMERAS["ai_001_001"])])
    assert len(_source(tmp_path, camera_csv=str(elsewhere)).discover().refs) == 1
    assert len(_source(tmp_path, camera_csv="meta/cams.csv").discover().refs) == 1


def test_depth_contract_catches_bytes_hdf5_cannot(tree):
    """Uncompressed HDF5 data has no checksum: overwritten depth bytes read back fine, and the depth contract
    (datakit.raw.arrayspec) refuses the implausible values naming the file."""
    from datakit.raw.codecs import CodecError

    root, _ = tree
    src = _source(root)
    ref = next(r for r in src.discover().refs if r.id == "ai_001_001/cam_00/0000")
    depth_path = root / ref.file("depth")
    depth = read_hdf5(depth_path).astype(np.float16)
    depth[3, 2:10] = np.frombuffer(b"\xde\xad\xbe\xef" * 4, dtype=np.float16)  # 16 garbage bytes
    write_hdf5(depth_path, depth, compression=None)
    with pytest.raises(
        CodecError, match="Hypersim depth_meters: 8 of 1320 values lie outside the plausible"
    ) as e:
        src.load(ref)
    assert str(depth_path) in str(e.value)
