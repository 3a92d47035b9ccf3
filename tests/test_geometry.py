"""Back-projection against analytic planes, for both pixel conventions and for ray distance."""

from __future__ import annotations

import numpy as np
import pytest

from datakit import geometry as g
from tests.analytic_scene import render

H, W = 24, 40
K = g.intrinsics_matrix(31.0, 29.0, 21.3, 11.7)


def _plane_z(u: np.ndarray, v: np.ndarray, k: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
    """Planar depth of the plane n.X = d seen through pixel coordinates (u, v) of K (independent formula)."""
    x = (u - k[0, 2]) / k[0, 0]
    y = (v - k[1, 2]) / k[1, 1]
    return d / (n[0] * x + n[1] * y + n[2])


@pytest.mark.parametrize("convention", ["corner", "int-centre"])
def test_backproject_planar_z_lies_on_plane(convention: str) -> None:
    n, d = np.array([0.2, -0.1, 1.0]), 3.0
    off = 0.5 if convention == "corner" else 0.0
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    z = _plane_z(uu + off, vv + off, K, n, d)
    pts = g.backproject(z, K, "z", convention)
    np.testing.assert_allclose(pts @ n, d, rtol=1e-6)
    np.testing.assert_allclose(pts[..., 2], z, rtol=1e-6)
    # the other convention moves every point off the plane
    other = "int-centre" if convention == "corner" else "corner"
    wrong = g.backproject(z, K, "z", other)
    assert np.abs(wrong @ n - d).max() > 1e-3


def test_backproject_ray_distance_vs_z() -> None:
    scene = render(K, H, W, "indoor")
    from_dist = g.backproject(scene.distance, K, "ray")
    from_z = g.backproject(scene.z, K, "z")
    np.testing.assert_allclose(from_dist, scene.points, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(from_z, scene.points, rtol=1e-6, atol=1e-6)
    # reading a ray distance as z bends the plane: error well above float precision
    assert np.abs(g.backproject(scene.distance, K, "z") - scene.points).max() > 1e-2
    np.testing.assert_allclose(g.ray_distance_to_z(scene.distance, K), scene.z, rtol=1e-6)


@pytest.mark.parametrize("convention", ["corner", "int-centre"])
def test_project_round_trip_returns_pixel(convention: str) -> None:
    rng = np.random.default_rng(0)
    z = rng.uniform(0.5, 20.0, (H, W))
    pts = g.backproject(z, K, "z", convention)
    rc = g.pixel_of(pts, K, convention)
    rows, cols = np.mgrid[0:H, 0:W]
    np.testing.assert_array_equal(rc[..., 0], rows)
    np.testing.assert_array_equal(rc[..., 1], cols)
    u, v = g.pixel_grid(H, W, convention)
    np.testing.assert_allclose(g.project(pts, K, convention), np.stack([u, v], -1), atol=1e-5)


def test_int_centre_to_corner_is_half_pixel() -> None:
    k_int = g.intrinsics_matrix(30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
    k_c = g.to_corner_intrinsics(k_int, "int-centre")
    assert k_c[0, 2] == W / 2 and k_c[1, 2] == H / 2
    z = np.full((H, W), 2.0)
    np.testing.assert_allclose(
        g.backproject(z, k_int, "z", "int-centre"), g.backproject(z, k_c, "z", "corner"), atol=1e-6
    )


def test_fov_intrinsics_match_scenenet_numbers() -> None:
    k = g.intrinsics_from_fov(320, 240, 60.0, 45.0)
    assert k[0, 0] == pytest.approx(277.1281, abs=1e-4)
    assert k[1, 1] == pytest.approx(289.7056, abs=1e-4)
    assert (k[0, 2], k[1, 2]) == (160.0, 120.0)


def test_general_matrix_equals_pinhole_and_handles_tilt() -> None:
    k_inv = np.linalg.inv(K)
    rays = g.rays_from_matrix(k_inv, H, W)
    np.testing.assert_allclose(rays, g.camera_rays(K, H, W), atol=1e-12)
    # a tilted / lens-shifted sensor: M = R @ K^-1; points from the ray distance keep their distance
    angle = np.deg2rad(7.0)
    r = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    tilted = g.rays_from_matrix(r @ k_inv, H, W)
    dist = np.full((H, W), 5.0)
    pts = g.points_from_rays(tilted, dist, "ray")
    np.testing.assert_allclose(np.linalg.norm(pts, axis=-1), 5.0, rtol=1e-6)
    assert np.abs(pts - g.backproject(dist, K, "ray")).max() > 0.1


def test_intrinsics_under_resize_crop_flip() -> None:
    scene = render(K, H, W, "indoor")
    # resize by 2 (corner convention): pixel (r, c) of the big image sees the ray of (r + 0.5) / 2, ...
    k2 = g.resize_intrinsics(K, (H, W), (2 * H, 2 * W))
    rays2 = g.camera_rays(k2, 2 * H, 2 * W)
    u, v = g.pixel_grid(2 * H, 2 * W)
    expect = np.stack([(u / 2 - K[0, 2]) / K[0, 0], (v / 2 - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    np.testing.assert_allclose(rays2, expect, atol=1e-12)
    # crop keeps each kept pixel's ray
    kc = g.crop_intrinsics(K, 3, 5)
    np.testing.assert_allclose(g.camera_rays(kc, H - 3, W - 5), scene.rays[3:, 5:], atol=1e-12)
    # flip: pixel c' = W-1-c sees the mirrored ray (x negated)
    kf = g.flip_intrinsics(K, W)
    rf = g.camera_rays(kf, H, W)
    mirrored = scene.rays[:, ::-1] * np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(rf, mirrored, atol=1e-12)


def test_unknown_convention_is_an_error() -> None:
    with pytest.raises(ValueError, match="pixel convention"):
        g.pixel_grid(2, 2, "center")  # type: ignore[arg-type]


def test_points_from_depth_back_projects_only_valid_pixels() -> None:
    """Invalid pixels (NaN, inf, sentinels) come out as zero points; valid ones project back to their pixel centre."""
    from datakit.geometry import corner_k, intrinsics_matrix, pixel_grid, points_from_depth, project

    k = corner_k(intrinsics_matrix(50.0, 40.0, 15.5, 11.5), "int-centre")
    depth = np.full((24, 32), 2.5)
    valid = np.ones_like(depth, dtype=bool)
    depth[3, 4], depth[5, 6], depth[7, 8] = np.nan, np.inf, -1.0
    valid[3, 4] = valid[5, 6] = valid[7, 8] = False
    with np.errstate(invalid="raise", over="raise"):
        pts = points_from_depth(depth, valid, k, "z")
    assert pts.dtype == np.float32
    assert not pts[~valid].any() and np.isfinite(pts).all()
    np.testing.assert_allclose(pts[valid][:, 2], 2.5, rtol=1e-6)
    u, v = pixel_grid(24, 32, "corner")
    np.testing.assert_allclose(project(pts, k)[valid], np.stack([u, v], -1)[valid], atol=1e-4)


def test_corner_k_names_an_unknown_convention() -> None:
    from datakit.geometry import corner_k

    with pytest.raises(ValueError, match="'centre'.*one-based"):
        corner_k(np.eye(3), "centre")
