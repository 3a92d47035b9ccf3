"""pointdit.model.normalize against an analytic pinhole scene: statistics, invariances, the sky sphere, weights."""

from __future__ import annotations

import math

import pytest
import torch

from pointdit.model.normalize import denormalize, filter_prediction, normalize_points, sky_directions

H, W = 24, 40
FX, FY, CX, CY = 30.0, 28.0, 19.3, 11.7  # pixel-centre convention: u = column + 0.5


def rays() -> torch.Tensor:
    """(3, H, W) z = 1 rays of the camera above."""
    u = torch.arange(W, dtype=torch.float64) + 0.5
    v = torch.arange(H, dtype=torch.float64) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([(uu - CX) / FX, (vv - CY) / FY, torch.ones_like(uu)])


def scene(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One (1, 3, H, W) metric point map with sky in the top rows and some invalid pixels holding garbage."""
    g = torch.Generator().manual_seed(seed)
    r = rays()
    rows = torch.arange(H, dtype=torch.float64)[:, None]
    cols = torch.arange(W, dtype=torch.float64)[None]
    depth = (
        2.0
        + 0.05 * cols
        + 0.3 * torch.sin(rows / 3.0)
        + 0.1 * torch.rand(H, W, generator=g, dtype=torch.float64)
    )
    pts = (r * depth).float()[None]
    sky = torch.zeros(1, H, W, dtype=torch.bool)
    sky[:, :5] = True
    invalid = torch.rand(1, H, W, generator=g) < 0.15
    valid = ~sky & ~invalid
    pts[:, :, 0, :] = float("inf")  # sky stored as inf, 0 and garbage: none of it is meaningful
    pts[:, :, 1, :] = 0.0
    pts[:, :, 2:5, :] = 1e4 * torch.randn(1, 3, 3, W, generator=g)
    pts = torch.where(invalid[:, None], torch.full_like(pts, float("nan")), pts)
    return pts, valid, sky


def reference_stats(pts: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = pts[0].double().permute(1, 2, 0)[valid[0]]  # (n, 3)
    mu = x.mean(0)
    return mu, (x - mu).norm(dim=1).mean()


def test_statistics_follow_the_definition():
    pts, valid, sky = scene()
    out = normalize_points(pts, valid, sky)
    mu, s = reference_stats(pts, valid)
    torch.testing.assert_close(out.centroid[0].double(), mu, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.scale[0].double(), s, rtol=1e-5, atol=1e-6)
    x = out.points[0].permute(1, 2, 0)[valid[0]].double()
    torch.testing.assert_close(x.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-5, rtol=0)
    assert abs(x.norm(dim=1).mean().item() - 1.0) < 1e-5  # mean distance from the centroid is 1
    assert torch.equal(out.valid, valid)


def test_scaled_and_shifted_input_gives_the_same_normalised_map():
    pts, valid, sky = scene()
    base = normalize_points(pts, valid, sky)
    a, b = 7.5, torch.tensor([3.0, -40.0, 12.0]).view(1, 3, 1, 1)
    moved = normalize_points(a * pts + b, valid, sky)
    m = valid[:, None].expand_as(pts)
    torch.testing.assert_close(moved.points[m], base.points[m], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(moved.centroid, a * base.centroid + b.view(1, 3), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(moved.scale, a * base.scale, rtol=1e-5, atol=1e-6)
    # A pure scale keeps the camera at the origin, so the sky (a viewing direction) is unchanged as well.
    scaled = normalize_points(0.01 * pts, valid, sky)
    torch.testing.assert_close(scaled.points, base.points, atol=1e-5, rtol=1e-5)


def test_sky_lies_on_the_radius_3_sphere_along_the_viewing_ray():
    pts, valid, sky = scene()
    out = normalize_points(pts, valid, sky)
    s = out.points[0].permute(1, 2, 0)[sky[0]].double()
    torch.testing.assert_close(
        s.norm(dim=1), torch.full((s.shape[0],), 3.0, dtype=torch.float64), atol=1e-6, rtol=0
    )
    r = rays().permute(1, 2, 0)[sky[0]]
    torch.testing.assert_close(s / 3.0, r / r.norm(dim=1, keepdim=True), atol=2e-4, rtol=0)
    assert torch.isfinite(out.points).all()


def test_sky_radius_is_configurable():
    pts, valid, sky = scene()
    out = normalize_points(pts, valid, sky, sky_radius=5.0)
    norms = out.points.norm(dim=1)[sky]
    torch.testing.assert_close(norms, torch.full_like(norms, 5.0), atol=1e-5, rtol=0)


def test_invalid_pixels_never_influence_anything():
    pts, valid, sky = scene()
    base = normalize_points(pts, valid, sky)
    keep = (valid | sky)[:, None]
    for junk in (float("nan"), float("inf"), -1e30, 0.0):
        other = torch.where(keep, pts, torch.full_like(pts, junk))
        out = normalize_points(other, valid, sky)
        assert torch.isfinite(out.points).all()
        assert torch.equal(out.centroid, base.centroid) and torch.equal(out.scale, base.scale)
        assert torch.equal(out.points, base.points) and torch.equal(out.weights, base.weights)
    assert (base.points[:, :, ~(valid | sky)[0]] == 0).all()


def test_loss_weights():
    pts, valid, sky = scene()
    w = normalize_points(pts, valid, sky, sky_weight=0.01).weights
    assert (w[valid] == 1).all() and (w[sky] == 0.01).all() and (w[~valid & ~sky] == 0).all()


def test_maps_without_valid_pixels_give_zero_weights_and_no_nan():
    pts, valid, sky = scene()
    none = torch.zeros_like(valid)
    for mask_sky in (sky, torch.zeros_like(sky), torch.ones_like(sky)):
        out = normalize_points(pts, none, mask_sky)
        assert torch.isfinite(out.points).all() and torch.isfinite(out.centroid).all()
        assert (out.weights == 0).all() and (out.scale == 1).all() and not out.valid.any()
    # a single valid point has no spread: unusable as well
    one = torch.zeros_like(valid)
    one[0, 10, 10] = True
    out = normalize_points(pts, one, sky)
    assert (out.weights == 0).all() and torch.isfinite(out.points).all()


def test_batch_equals_one_map_at_a_time():
    maps = [scene(seed) for seed in range(3)]
    pts = torch.cat([m[0] for m in maps])
    pts[1] = pts[1] * 40.0  # an outdoor-sized map next to indoor ones
    valid = torch.cat([m[1] for m in maps])
    valid[2] = False  # and one with nothing valid
    sky = torch.cat([m[2] for m in maps])
    out = normalize_points(pts, valid, sky)
    for i in range(3):
        one = normalize_points(pts[i : i + 1], valid[i : i + 1], sky[i : i + 1])
        torch.testing.assert_close(out.points[i : i + 1], one.points, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(out.weights[i : i + 1], one.weights)
        torch.testing.assert_close(out.scale[i : i + 1], one.scale)


def test_denormalize_round_trip():
    pts, valid, sky = scene()
    out = normalize_points(pts, valid, sky)
    back = denormalize(out.points, out.centroid, out.scale)
    m = valid[:, None].expand_as(pts)
    torch.testing.assert_close(back[m], pts[m], atol=1e-4, rtol=1e-5)


def test_filter_prediction_drops_sky_and_non_finite_points():
    x = torch.zeros(1, 3, 1, 5)
    x[0, :, 0, 0] = torch.tensor([2.89, 0.0, 0.0])
    x[0, :, 0, 1] = torch.tensor([2.0, 2.05, 0.0])  # norm 2.864
    x[0, :, 0, 2] = torch.tensor([0.0, 0.0, 2.91])
    x[0, :, 0, 3] = torch.tensor([3.0 / math.sqrt(3)] * 3)  # on the sky sphere
    x[0, :, 0, 4] = float("nan")
    assert filter_prediction(x).tolist() == [[[True, True, False, False, False]]]
    pts, valid, sky = scene()
    keep = filter_prediction(normalize_points(pts, valid, sky).points)
    assert not keep[sky].any()


def test_degenerate_camera_fit_falls_back_to_the_stored_direction():
    pts, valid, sky = scene()
    one_column = torch.zeros_like(valid)
    one_column[0, 8:, 20] = True  # no spread in X/Z: the pinhole cannot be fitted
    stored = torch.tensor([1.0, -2.0, 2.0])
    pts = pts.clone()
    pts[0, :, 3, 7] = stored
    pts[0, :, 3, 8] = 1e30 * stored  # a far-clip value whose squared norm overflows float32
    d = sky_directions(pts, one_column)
    torch.testing.assert_close(d[0, :, 3, 7], stored / 3.0)
    torch.testing.assert_close(d[0, :, 3, 8], stored / 3.0)
    torch.testing.assert_close(d[0, :, 0, 0], torch.tensor([0.0, 0.0, 1.0]))  # inf stored: optical axis


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_output_is_float32_on_the_input_device(dtype):
    pts, valid, sky = scene()
    out = normalize_points(pts.to(dtype), valid, sky)
    assert out.points.dtype == torch.float32 and out.points.device == pts.device
    assert out.points.shape == pts.shape and out.weights.shape == valid.shape
