"""Pinhole geometry: back-projection of planar z and of ray distance, and intrinsics under resize/crop/flip.

Pixel-centre conventions (the one thing most loaders get silently wrong):

* ``"corner"``: the image plane's origin is the top-left *corner* of the top-left pixel, so pixel (row r,
  col c) has its centre at (c + 0.5, r + 0.5). COLMAP and most renderers that derive K from a field of view
  use this (cx = W / 2 for a centred camera).
* ``"int-centre"``: the origin is the *centre* of the top-left pixel, so pixel (r, c) sits at (c, r)
  (cx = (W - 1) / 2 for a centred camera). OpenCV's calibration and remapping functions use this, as do
  several game-engine exports. (Some benchmark converters add a third, one-based convention of MATLAB
  toolboxes; they convert it to one of these two.)

Every K this toolkit stores (``Sample.intrinsics``) is in the corner convention; ``to_corner_intrinsics``
converts an int-centre K. Camera axes are OpenCV's: x right, y down, z forward.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

PixelConvention = Literal["corner", "int-centre"]
DepthKind = Literal["z", "ray"]
PIXEL_CONVENTIONS: tuple[str, ...] = ("corner", "int-centre")
#: what a converter's ``pixel_convention`` option may name (``corner_k`` maps each to the corner convention)
SOURCE_PIXEL_CONVENTIONS: tuple[str, ...] = ("corner", "int-centre", "one-based")


def _offset(convention: str) -> float:
    if convention == "corner":
        return 0.5
    if convention == "int-centre":
        return 0.0
    raise ValueError(f"unknown pixel convention {convention!r}; expected one of {PIXEL_CONVENTIONS}")


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """A float64 3x3 pinhole K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def intrinsics_from_fov(
    width: int, height: int, fov_x_deg: float, fov_y_deg: float | None = None
) -> np.ndarray:
    """Centred corner-convention K from horizontal (and optionally vertical) field of view in degrees."""
    fx = (width / 2.0) / np.tan(np.deg2rad(fov_x_deg) / 2.0)
    fy = fx if fov_y_deg is None else (height / 2.0) / np.tan(np.deg2rad(fov_y_deg) / 2.0)
    return intrinsics_matrix(fx, fy, width / 2.0, height / 2.0)


def to_corner_intrinsics(k: np.ndarray, convention: PixelConvention) -> np.ndarray:
    """Express K in the corner convention (shift the principal point by half a pixel if needed)."""
    out = np.array(k, dtype=np.float64, copy=True)
    shift = 0.5 - _offset(convention)
    out[0, 2] += shift
    out[1, 2] += shift
    return out


def corner_k(k: np.ndarray, convention: str) -> np.ndarray:
    """``k`` (3x3, as a calibration file gives it in ``convention``) as the float64 corner-convention K every
    sample stores. ``convention`` is one of ``SOURCE_PIXEL_CONVENTIONS``: the two above, or ``"one-based"``
    (MATLAB toolboxes: pixel (r, c) at (c + 1, r + 1), i.e. int-centre shifted by one pixel)."""
    out = np.array(k, dtype=np.float64, copy=True)
    if convention == "one-based":
        out[0, 2] -= 1.0
        out[1, 2] -= 1.0
        convention = "int-centre"
    if convention not in PIXEL_CONVENTIONS:
        raise ValueError(f"unknown pixel convention {convention!r}; expected corner, int-centre or one-based")
    return to_corner_intrinsics(out, convention)  # type: ignore[arg-type]


def pixel_grid(
    height: int, width: int, convention: PixelConvention = "corner"
) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) float64 arrays of shape (H, W): the image-plane coordinates of every pixel centre."""
    off = _offset(convention)
    u = np.arange(width, dtype=np.float64) + off
    v = np.arange(height, dtype=np.float64) + off
    return np.meshgrid(u, v, indexing="xy")


def camera_rays(k: np.ndarray, height: int, width: int, convention: PixelConvention = "corner") -> np.ndarray:
    """Per-pixel ray directions (H, W, 3) with z = 1, i.e. K^-1 (u, v, 1)."""
    u, v = pixel_grid(height, width, convention)
    fx, fy, cx, cy, skew = k[0, 0], k[1, 1], k[0, 2], k[1, 2], k[0, 1]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def rays_from_matrix(
    m_pixel_to_ray: np.ndarray, height: int, width: int, convention: PixelConvention = "corner"
) -> np.ndarray:
    """Ray directions (H, W, 3) = M (u, v, 1) for a general 3x3 pixel-to-ray matrix (tilted/shifted cameras).

    The caller builds M in the OpenCV camera frame and in pixel units of the chosen convention; nothing here
    assumes a centred principal point or an upright sensor.
    """
    u, v = pixel_grid(height, width, convention)
    uv1 = np.stack([u, v, np.ones_like(u)], axis=-1)
    return uv1 @ np.asarray(m_pixel_to_ray, dtype=np.float64).T


def points_from_rays(rays: np.ndarray, depth: np.ndarray, kind: DepthKind) -> np.ndarray:
    """Scale rays (H, W, 3) by depth (H, W): planar z (``"z"``) or Euclidean distance to the optical centre."""
    rays = np.asarray(rays, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    if kind == "z":
        scale = depth / rays[..., 2]
    elif kind == "ray":
        scale = depth / np.linalg.norm(rays, axis=-1)
    else:
        raise ValueError(f"unknown depth kind {kind!r}; expected 'z' or 'ray'")
    with np.errstate(invalid="ignore"):
        return (rays * scale[..., None]).astype(np.float32)


def backproject(
    depth: np.ndarray, k: np.ndarray, kind: DepthKind = "z", convention: PixelConvention = "corner"
) -> np.ndarray:
    """Camera-space points (H, W, 3) float32 from a depth map through pinhole K (in ``convention``)."""
    h, w = depth.shape
    return points_from_rays(camera_rays(k, h, w, convention), depth, kind)


def project(points: np.ndarray, k: np.ndarray, convention: PixelConvention = "corner") -> np.ndarray:
    """Image-plane coordinates (..., 2) of camera-space points; the inverse of ``backproject`` per pixel."""
    p = np.asarray(points, dtype=np.float64)
    x, y, z = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2], np.ones(p.shape[:-1])
    uvw = np.stack([x, y, z], axis=-1) @ np.asarray(k, dtype=np.float64).T
    return uvw[..., :2]


def pixel_of(points: np.ndarray, k: np.ndarray, convention: PixelConvention = "corner") -> np.ndarray:
    """Integer (row, col) of the pixel whose centre a point projects to (nearest)."""
    uv = project(points, k, convention) - _offset(convention)
    return np.stack([np.rint(uv[..., 1]), np.rint(uv[..., 0])], axis=-1).astype(np.int64)


def points_from_depth(
    depth: np.ndarray, valid: np.ndarray, k_corner: np.ndarray, kind: DepthKind = "z"
) -> np.ndarray:
    """``backproject`` of only the ``valid`` pixels through a corner-convention K (float32 points, zero
    elsewhere): the rest get depth 0 first, so sentinels, NaN and inf never enter the arithmetic. The points
    are exactly those of the K passed (widened to float64), so a converter that stores a float32 K passes
    that K and its points agree with the stored camera to the last bit."""
    d = np.where(valid, np.asarray(depth, dtype=np.float64), 0.0)
    return backproject(d, np.asarray(k_corner, dtype=np.float64), kind, "corner")


def ray_distance_to_z(
    distance: np.ndarray, k: np.ndarray, convention: PixelConvention = "corner"
) -> np.ndarray:
    """Planar z of each pixel from its Euclidean distance to the optical centre."""
    h, w = distance.shape
    rays = camera_rays(k, h, w, convention)
    return (np.asarray(distance, np.float64) / np.linalg.norm(rays, axis=-1)).astype(np.float32)


# --- intrinsics under image transforms (corner convention throughout) -----------------------------------


def resize_intrinsics(k: np.ndarray, old_hw: tuple[int, int], new_hw: tuple[int, int]) -> np.ndarray:
    """K after resizing the image from old (H, W) to new (H', W') (corner convention: scale everything)."""
    sy, sx = new_hw[0] / old_hw[0], new_hw[1] / old_hw[1]
    out = np.array(k, dtype=np.float64, copy=True)
    out[0, :] *= sx
    out[1, :] *= sy
    return out


def crop_intrinsics(k: np.ndarray, top: int, left: int) -> np.ndarray:
    """K after cropping the image at (top, left)."""
    out = np.array(k, dtype=np.float64, copy=True)
    out[0, 2] -= left
    out[1, 2] -= top
    return out


def flip_intrinsics(k: np.ndarray, width: int) -> np.ndarray:
    """K after a horizontal flip, for points whose X is negated (so fx stays positive): cx' = W - cx."""
    out = np.array(k, dtype=np.float64, copy=True)
    out[0, 2] = width - out[0, 2]
    out[0, 1] = -out[0, 1]
    return out
