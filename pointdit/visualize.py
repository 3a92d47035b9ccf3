"""Pictures of predictions beside ground truth: rows of RGB | GT depth | predicted depth | error.

Colours and text come from ``datakit.pictures`` (one colour map and one text style for every picture; re-
exported here as ``colorize`` / ``save_png`` for the model side's callers).

Point maps live in the normalised frame (centroid 0, mean distance 1); the z channel is shown with the
ground truth's 1-99 percentile range (near red, far blue, as in every depth picture of the toolkit), shared
by the prediction of the same row, so that a person can compare the two at a glance; the error tile is the
per-pixel Euclidean error (large = red).
"""

from __future__ import annotations

import numpy as np
import torch

from datakit import colorize, put_text, save_png

__all__ = ["colorize", "plot_curve", "prediction_grid", "render_point_cloud", "save_png"]


def _np(x) -> np.ndarray:
    return x.detach().float().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def prediction_grid(image, gt_points, pred_points, mask) -> np.ndarray:
    """image (B,3,H,W) in [0,1]; points (B,3,H,W) normalised; mask (B,H,W) -> uint8 (B*H, 4*W, 3)."""
    image, gt, pred, mask = _np(image), _np(gt_points), _np(pred_points), _np(mask).astype(bool)
    rows = []
    for i in range(image.shape[0]):
        rgb = (np.clip(image[i].transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
        m = mask[i]
        gz, pz = gt[i, 2], pred[i, 2]
        if m.any():
            lo, hi = np.percentile(gz[m], [1, 99])
        else:
            lo, hi = float(gz.min()), float(gz.max())
        err = np.linalg.norm(pred[i] - gt[i], axis=0)
        err_hi = float(np.percentile(err[m], 99)) if m.any() else 1.0
        near_red = [colorize(-z, -hi, -lo, mk) for z, mk in ((gz, m), (pz, None))]  # as every depth picture
        tiles = [rgb, *near_red, colorize(err, 0.0, err_hi, m)]
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def plot_curve(
    xs: list[float], ys: list[float], title: str, size: tuple[int, int] = (360, 640), log_y: bool = True
) -> np.ndarray:
    """A line plot (raw values light, a moving average dark) drawn with OpenCV, so no plotting library is needed."""
    import cv2

    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    if len(xs) < 2:
        return img
    x = np.asarray(xs, np.float64)
    y = np.asarray(ys, np.float64)
    y = np.log10(np.maximum(y, 1e-12)) if log_y else y
    left, right, top, bottom = 70, 20, 30, 40
    x0, x1 = x.min(), x.max()
    y0, y1 = np.percentile(y, 0.5), np.percentile(y, 99.5)
    y1 = y1 if y1 > y0 else y0 + 1.0

    def to_px(xv: np.ndarray, yv: np.ndarray) -> np.ndarray:
        px = left + (xv - x0) / max(x1 - x0, 1e-12) * (w - left - right)
        py = top + (1 - (np.clip(yv, y0, y1) - y0) / (y1 - y0)) * (h - top - bottom)
        return np.stack([px, py], -1).astype(np.int32)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (200, 200, 200), 1)
    k = max(1, len(y) // 25)
    smooth = np.convolve(y, np.ones(k) / k, mode="valid")
    cv2.polylines(img, [to_px(x, y)], False, (170, 200, 240), 1, cv2.LINE_AA)
    cv2.polylines(img, [to_px(x[k - 1 :], smooth)], False, (200, 80, 20), 2, cv2.LINE_AA)
    put_text(img, title, (left, 20), 0.5)
    for frac in (0.0, 0.5, 1.0):
        yv = y0 + frac * (y1 - y0)
        label = f"{10**yv:.3g}" if log_y else f"{yv:.3g}"
        py = int(top + (1 - frac) * (h - top - bottom))
        put_text(img, label, (5, py + 4), 0.4, (60, 60, 60))
        xv = x0 + frac * (x1 - x0)
        px = int(left + frac * (w - left - right))
        put_text(img, f"{xv:.0f}", (px - 10, h - bottom + 18), 0.4, (60, 60, 60))
    put_text(img, "step", (w // 2, h - 6), 0.45)
    return img


def render_point_cloud(
    points: np.ndarray, colors: np.ndarray, size: int = 400, yaw_deg: float = 25.0, pitch_deg: float = -15.0
) -> np.ndarray:
    """Splat a coloured cloud (OpenCV camera axes) from a viewpoint rotated about its centre, with a z-buffer.

    A person judges a point map's 3-D shape at a glance from a view the camera did not have."""
    img = np.full((size, size, 3), 245, np.uint8)
    if points.shape[0] == 0:
        return img
    p = points.astype(np.float64)
    centre = np.median(p, axis=0)
    q = p - centre
    yaw, pitch = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    q = q @ (rx @ ry).T
    radius = np.percentile(np.linalg.norm(q, axis=1), 95) + 1e-9
    q[:, 2] += 2.5 * radius  # virtual camera 2.5 radii behind the centre
    front = q[:, 2] > 1e-6
    q, c = q[front], colors[front]
    f = size / 2.2 / (radius / (2.5 * radius))  # fit the cloud's 95% radius into the frame
    u = (f * q[:, 0] / q[:, 2] + size / 2).astype(np.int64)
    v = (f * q[:, 1] / q[:, 2] + size / 2).astype(np.int64)
    inside = (u >= 0) & (u < size - 1) & (v >= 0) & (v < size - 1)
    u, v, z, c = u[inside], v[inside], q[inside, 2], c[inside]
    order = np.argsort(-z)  # far first, near overwrite
    splat = int(np.clip(np.ceil(1.3 * size / np.sqrt(max(len(z), 1))), 1, 8))  # sparse clouds get bigger dots
    for du in range(splat):
        for dv in range(splat):
            img[np.minimum(v[order] + dv, size - 1), np.minimum(u[order] + du, size - 1)] = c[order]
    return img
