"""Per-point-map normalisation, the sky sphere and the loss weights (paper Sec. 3.1, "Point Map Normalization"
and "Sky Processing"), batched and on the batch's device.

    mu = mean of the valid, non-sky points,  s = mean |x - mu| over them,  x_tilde = (x - mu) / s

Sky pixels are left out of mu and s and then placed on the sphere of radius 3 (3 sigma of the N(0, I) noise
prior) in the normalised frame, along the pixel's viewing direction: 3 * d / |d|. That is the radial projection
of a point at infinity onto the sphere, since (x - mu) / |x - mu| -> d / |d| as x runs off to infinity along
the ray, so it needs no stored sky depth (sources encode sky as 0, inf, NaN or a far clip).

The viewing ray d of pixel (u, v) (pixel centres, u = column + 0.5) comes from a pinhole camera fitted to the
valid points of the same map: u = fx X/Z + cx and v = fy Y/Z + cy by least squares (the batch carries no
intrinsics; a fitted pinhole also absorbs resizes, crops and flips). When the fit is degenerate (fewer than two
valid points in front of the camera, or no spread in X/Z or Y/Z), the stored sky point is used as the
direction if it is finite and non-zero, else the optical axis.

Loss weights: 1 for valid pixels, ``sky_weight`` (0.01) for sky, 0 for invalid ones. A map with no valid
pixels (or all of them at one point) gets mu = 0, s = 1 and all-zero weights, without NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class NormalizedPoints:
    points: torch.Tensor  # (B, 3, H, W) normalised points; sky on the radius-3 sphere; 0 where invalid
    weights: torch.Tensor  # (B, H, W) per-pixel loss weights: 1 valid, sky_weight sky, 0 invalid
    centroid: torch.Tensor  # (B, 3) mu, metres
    scale: torch.Tensor  # (B,) s, metres
    valid: torch.Tensor  # (B, H, W) bool: the pixels mu and s were computed from


def _fit_axis(coord: torch.Tensor, ratio: torch.Tensor, mask: torch.Tensor, n: torch.Tensor):
    """Least-squares coord = f * ratio + c per image over ``mask``; returns f, c (B,) and a spread flag."""
    m = mask.to(coord.dtype)  # (B, H, W)
    mean_r = (ratio * m).sum((1, 2)) / n  # (B,)
    mean_c = (coord * m).sum((1, 2)) / n  # (B,)
    dr = (ratio - mean_r[:, None, None]) * m  # (B, H, W), 0 outside the mask
    var = (dr * dr).sum((1, 2)) / n  # (B,)
    cov = (dr * (coord - mean_c[:, None, None])).sum((1, 2)) / n  # (B,)
    ok = var > 1e-10  # (B,) bool
    f = cov / torch.where(ok, var, torch.ones_like(var))  # (B,)
    ok = ok & (f.abs() > 1e-6)
    return f, mean_c - f * mean_r, ok  # (B,), (B,), (B,) bool


def sky_directions(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Unit viewing direction of every pixel (B, 3, H, W) from a pinhole fitted to the ``valid`` points."""
    b, _, h, w = points.shape
    finite = torch.nan_to_num(points, nan=0.0, posinf=0.0, neginf=0.0)  # (B, 3, H, W)
    x, y, z = finite.unbind(1)  # each (B, H, W)
    front = valid & (z > 1e-6)  # (B, H, W) bool: the points the pinhole is fitted to
    n = front.sum((1, 2)).clamp_min(1).to(points.dtype)  # (B,)
    z_safe = torch.where(front, z, torch.ones_like(z))  # (B, H, W)
    # pixel centres: u = column + 0.5, v = row + 0.5
    u = (torch.arange(w, device=points.device, dtype=points.dtype) + 0.5).expand(b, h, w)  # (B, H, W)
    v = (torch.arange(h, device=points.device, dtype=points.dtype) + 0.5)[:, None].expand(b, h, w)  # (B,H,W)
    fx, cx, ok_x = _fit_axis(u, x / z_safe, front, n)  # (B,) each
    fy, cy, ok_y = _fit_axis(v, y / z_safe, front, n)  # (B,) each
    ok = ok_x & ok_y & (front.sum((1, 2)) >= 2)  # (B,) bool: the fit is usable
    one = torch.ones_like(fx)
    fx, fy = torch.where(ok, fx, one), torch.where(ok, fy, one)  # (B,)
    ray = torch.stack(  # (B, 3, H, W): (x/z, y/z, 1) of each pixel centre
        [
            (u - cx[:, None, None]) / fx[:, None, None],
            (v - cy[:, None, None]) / fy[:, None, None],
            torch.ones_like(u),
        ],
        dim=1,
    )
    # Fallback for a degenerate fit: the stored point if usable, else the optical axis.
    peak = finite.abs().amax(1, keepdim=True)  # (B, 1, H, W)
    stored_ok = torch.isfinite(points).all(1, keepdim=True) & (peak > 0)  # (B, 1, H, W) bool
    axis = torch.zeros_like(finite)  # (B, 3, H, W): the optical axis (0, 0, 1)
    axis[:, 2] = 1.0
    # (B, 3, H, W); the stored point rescaled by its peak, so its norm cannot overflow
    fallback = torch.where(stored_ok, finite / peak.clamp_min(1e-30), axis)
    d = torch.where(ok[:, None, None, None], ray, fallback)  # (B, 3, H, W)
    return d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)  # (B, 3, H, W), unit length


def normalize_points(
    points: torch.Tensor,
    valid: torch.Tensor,
    sky: torch.Tensor,
    sky_radius: float = 3.0,
    sky_weight: float = 0.01,
    min_scale: float = 1e-6,
) -> NormalizedPoints:
    """Normalise a batch of metric point maps (B, 3, H, W) with masks (B, H, W); see the module docstring.

    Invalid pixels can hold anything (NaN, inf, garbage): they are masked before any arithmetic, so they never
    touch the statistics or the output. A pixel marked both valid and sky counts as sky.
    """
    if points.ndim != 4 or points.shape[1] != 3:
        raise ValueError(f"points must be (B, 3, H, W), got {tuple(points.shape)}")
    if valid.shape != points[:, 0].shape or sky.shape != points[:, 0].shape:
        raise ValueError(
            f"valid {tuple(valid.shape)} and sky {tuple(sky.shape)} must be (B, H, W) = {tuple(points[:, 0].shape)}"
        )
    points = points.float()  # (B, 3, H, W)
    sky = sky.bool()  # (B, H, W)
    stats = valid.bool() & ~sky & torch.isfinite(points).all(1)  # (B, H, W): the pixels mu and s come from
    m = stats[:, None].float()  # (B, 1, H, W)
    clean = torch.where(stats[:, None], points, torch.zeros_like(points))  # (B, 3, H, W), 0 off stats
    count = stats.sum((1, 2))  # (B,)
    n = count.clamp_min(1).float()  # (B,)
    centroid = (clean * m).sum((2, 3)) / n[:, None]  # (B, 3) mu
    dist = ((clean - centroid[:, :, None, None]).norm(dim=1) * stats).sum((1, 2)) / n  # (B,) s
    usable = (count > 0) & (dist > min_scale)  # (B,) bool
    centroid = torch.where(usable[:, None], centroid, torch.zeros_like(centroid))  # (B, 3)
    scale = torch.where(usable, dist, torch.ones_like(dist))  # (B,)

    normed = (clean - centroid[:, :, None, None]) / scale[:, None, None, None] * m  # (B, 3, H, W) x_tilde
    sky_pts = sky_radius * sky_directions(points, stats)  # (B, 3, H, W) on the radius-3 sphere
    normed = torch.where(sky[:, None], sky_pts, normed)  # (B, 3, H, W)

    weights = torch.where(sky, sky_weight, stats.float())  # (B, H, W)
    weights = weights * usable[:, None, None]  # (B, H, W), 0 for a map without statistics
    return NormalizedPoints(
        points=normed, weights=weights, centroid=centroid, scale=scale, valid=stats & usable[:, None, None]
    )


def denormalize(points_norm: torch.Tensor, centroid: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """x = x_tilde * s + mu, for (B, 3, H, W) maps with (B, 3) centroids and (B,) scales."""
    return points_norm * scale[:, None, None, None] + centroid[:, :, None, None]  # (B, 3, H, W), metres


def filter_prediction(points_norm: torch.Tensor, max_norm: float = 2.9) -> torch.Tensor:
    """Keep-mask (B, H, W) of predicted normalised points: finite with norm <= ``max_norm`` (2.9, just inside
    the radius-3 sky sphere; the rest is sky or beyond and is dropped at inference)."""
    norm = points_norm.float().norm(dim=1)  # (B, H, W)
    return torch.isfinite(norm) & (norm <= max_norm)  # (B, H, W) bool
