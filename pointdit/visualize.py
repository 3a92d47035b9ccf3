"""Pictures of predictions beside ground truth: rows of input | GT depth | predicted depth | error.

Colours and text come from ``datakit.pictures`` (one colour map and one text style for every picture; re-
exported here as ``colorize`` / ``save_png`` for the model side's callers).

The z channel is shown with the ground truth's 1-99 percentile range (near red, far blue, as in every depth
picture of the toolkit), shared by the prediction of the same row, so that a person can compare the two at a
glance; the error tile is the per-pixel Euclidean error (large = red). ``prediction_grid`` is the bare tiles;
``prediction_panel`` is the picture a person reads: tiles enlarged to at least ``PANEL`` pixels (nearest
neighbour: every pixel stays visible), a header naming the columns with their unit (``normalised``: the
training frame, mean distance 1; ``m`` for metric ground truth), a colour legend, and over each row the
values its colours span. Every label is wrapped to the width it has (``fit_lines``): none is cut off.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from datakit import colorize, label_band, put_text, save_png, text_size

__all__ = [
    "PANEL",
    "colorize",
    "curve_ticks",
    "curve_title",
    "fit_lines",
    "plot_curve",
    "prediction_grid",
    "prediction_panel",
    "render_point_cloud",
    "save_png",
]

PANEL = 192  # px: the smallest tile side a person reads without zooming


def _np(x) -> np.ndarray:
    return x.detach().float().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _row(rgb_chw, gt, pred, m) -> tuple[list[np.ndarray], tuple[float, float, float]]:
    """The four tiles of one sample and its colour ranges (z low, z high, error high)."""
    rgb = (np.clip(rgb_chw.transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
    gz, pz = gt[2], pred[2]
    if m.any():
        lo, hi = (float(v) for v in np.percentile(gz[m], [1, 99]))
    else:
        lo, hi = float(gz.min()), float(gz.max())
    err = np.linalg.norm(pred - gt, axis=0)
    err_hi = float(np.percentile(err[m], 99)) if m.any() else 1.0
    near_red = [colorize(-z, -hi, -lo, mk) for z, mk in ((gz, m), (pz, None))]  # as every depth picture
    return [rgb, *near_red, colorize(err, 0.0, err_hi, m)], (lo, hi, err_hi)


def prediction_grid(image, gt_points, pred_points, mask) -> np.ndarray:
    """image (B,3,H,W) in [0,1]; points (B,3,H,W); mask (B,H,W) -> uint8 (B*H, 4*W, 3), no labels."""
    image, gt, pred, mask = _np(image), _np(gt_points), _np(pred_points), _np(mask).astype(bool)
    rows = [np.concatenate(_row(image[i], gt[i], pred[i], mask[i])[0], 1) for i in range(image.shape[0])]
    return np.concatenate(rows, axis=0)


def fit_lines(text: str, width: int, scale: float) -> list[str]:
    """``text`` broken at spaces into lines that each fit ``width`` pixels at font ``scale`` (a word longer
    than the width is cut into pieces that fit), so no label is ever cut off at the picture's edge."""
    lines: list[str] = []
    for word in text.split():
        while text_size(word, scale, 1)[0] > width and len(word) > 1:  # a word wider than the picture
            n = max(1, max(k for k in range(1, len(word) + 1) if text_size(word[:k], scale, 1)[0] <= width))
            lines.append(word[:n])
            word = word[n:]
        if lines and text_size(f"{lines[-1]} {word}", scale, 1)[0] <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]


def band_scale(width: int) -> float:
    """The font scale ``datakit.label_band`` uses for a band ``width`` wide (text must fit within it)."""
    return max(0.35, width / 2500)


def text_bands(text: str, width: int) -> np.ndarray:
    """``text`` as white label bands ``width`` wide, wrapped onto as many as it needs (``fit_lines``)."""
    lines = fit_lines(text, width - 6, band_scale(width))
    return np.concatenate([label_band(line, width) for line in lines], 0)


def _header(names: list[str], tile_w: int) -> np.ndarray:
    """One band naming each column (wrapped within its own tile's width), columns side by side."""
    cols = [text_bands(name, tile_w) for name in names]
    h = max(c.shape[0] for c in cols)
    cols = [np.pad(c, ((0, h - c.shape[0]), (0, 0), (0, 0)), constant_values=255) for c in cols]
    return np.concatenate(cols, 1)


def column_names(unit: str) -> list[str]:
    """The header of a prediction panel: what each column shows, in which unit."""
    return ["input", f"GT depth z ({unit})", f"predicted z ({unit})", f"error |pred - GT| ({unit})"]


COLOUR_LEGEND = (
    "colours: depth red near .. blue far over each row's GT range, the prediction in the same colours; "
    "error blue 0 .. red at the row's top"
)
GAP = 2  # px of white between tiles and rows


def prediction_panel(
    image,
    gt_points,
    pred_points,
    mask,
    unit: str = "normalised",
    row_labels: list[str] | None = None,
    min_tile: int = PANEL,
) -> np.ndarray:
    """The readable picture: a header with the column names and ``unit`` and the colour legend, then per sample
    an optional label (``row_labels``, wrapped to fit) and the row's colour ranges over its four tiles
    (enlarged to >= ``min_tile`` px)."""
    image, gt, pred, mask = _np(image), _np(gt_points), _np(pred_points), _np(mask).astype(bool)
    h, w = image.shape[2:]
    k = max(1, math.ceil(min_tile / min(h, w)))
    tile_w = w * k + GAP
    width = 4 * tile_w - GAP
    parts = [_header(column_names(unit), tile_w)[:, :width], text_bands(COLOUR_LEGEND, width)]
    for i in range(image.shape[0]):
        tiles, (lo, hi, err_hi) = _row(image[i], gt[i], pred[i], mask[i])
        tiles = [t.repeat(k, 0).repeat(k, 1) for t in tiles]
        gap = np.full((h * k, GAP, 3), 255, np.uint8)
        row = np.concatenate([tiles[0], gap, tiles[1], gap, tiles[2], gap, tiles[3]], 1)
        if row_labels is not None:
            parts.append(text_bands(row_labels[i], width))
        ranges = ["", f"red {lo:.3g} .. blue {hi:.3g} {unit}", "", f"blue 0 .. red {err_hi:.3g} {unit}"]
        parts += [_header(ranges, tile_w)[:, :width], row]  # the row's colour ranges over its tiles
    return np.concatenate(parts, 0)


def curve_ticks(lo: float, hi: float, log_y: bool) -> list[tuple[float, float]]:
    """Tick marks of a plot's y axis spanning [lo, hi] of the plotted values (log10 of the data when
    ``log_y``): (data value, fraction of the axis from the bottom). Labels are always data values: on a log
    axis the 1-2-5 steps of each decade inside the range (every digit within less than a decade, three
    log-spaced values if that is still fewer than two), placed at their log10, so a tick labelled 2 sits where
    the data is 2."""
    span = hi - lo
    if not log_y:
        return [(lo + f * span, f) for f in (0.0, 0.5, 1.0)]
    decades = range(math.floor(lo) - 1, math.ceil(hi) + 1)
    nice = [m * 10.0**e for e in decades for m in (1, 2, 5) if lo <= math.log10(m * 10.0**e) <= hi]
    if len(nice) < 3:  # less than a decade: every digit
        nice = [m * 10.0**e for e in decades for m in range(1, 10) if lo <= math.log10(m * 10.0**e) <= hi]
    if len(nice) > 6:  # many decades: their powers of ten only
        nice = [v for v in nice if f"{v:.0e}".startswith("1")] or nice
    if len(nice) < 2:
        nice = [10.0 ** (lo + f * span) for f in (0.0, 0.5, 1.0)]
    return [(v, (math.log10(v) - lo) / span) for v in nice]


def plot_curve(
    xs: list[float], ys: list[float], title: str, size: tuple[int, int] = (360, 640), log_y: bool = True
) -> np.ndarray:
    """A line plot (raw values light, a moving average dark) drawn with OpenCV, so no plotting library is needed.

    With ``log_y`` the axis is logarithmic, the title says so ("(log scale)") and the ticks are data values
    (``curve_ticks``)."""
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
    put_text(img, curve_title(title, log_y), (left, 20), 0.5)
    for value, frac in curve_ticks(float(y0), float(y1), log_y):
        py = int(top + (1 - frac) * (h - top - bottom))
        cv2.line(img, (left - 4, py), (left, py), (120, 120, 120), 1)
        put_text(img, f"{value:.3g}", (5, py + 4), 0.4, (60, 60, 60))
    for frac in (0.0, 0.5, 1.0):
        xv = x0 + frac * (x1 - x0)
        px = int(left + frac * (w - left - right))
        label = f"{xv:.0f}"
        tw = text_size(label, 0.4)[0]
        put_text(img, label, (min(px - tw // 2, w - tw - 2), h - bottom + 18), 0.4, (60, 60, 60))
    put_text(img, "step", (w // 2, h - 6), 0.45)
    return img


def curve_title(title: str, log_y: bool) -> str:
    """The title ``plot_curve`` draws: a log axis says so (its ticks are data values, not their log10)."""
    return f"{title} (log scale)" if log_y else title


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
