"""Pictures for people: the one colour map and the one way text is drawn, for every picture the toolkit writes.

Data previews (``datakit preview``), the trainer's prediction grids, the evaluation's best/worst rows, the
predicted depth with its colour bar and the demo's loss curve all colour values with ``colorize`` (OpenCV's
turbo: low = blue, high = red, masked-out pixels black) and write text with ``put_text`` (anti-aliased Hershey
simplex, a stroke that thickens with the font, an optional halo that keeps it legible on any colour). So a
reader learns one colour scale, and a change of font or map is made in one place.

Arrays are RGB uint8 (H, W, 3); OpenCV's BGR appears only inside ``colorize`` and ``save_png``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "colorize",
    "depth_colormap",
    "label_band",
    "label_tile",
    "put_text",
    "save_png",
    "text_size",
]

_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX (a literal, so that importing this module does not import cv2)


def colorize(values: np.ndarray, lo: float, hi: float, mask: np.ndarray | None = None) -> np.ndarray:
    """Turbo colours of ``values`` linearly over [lo, hi] (lo blue, hi red; clipped), black where ``mask`` is
    False."""
    import cv2

    norm = np.clip((values - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    if mask is not None:
        rgb[~mask] = 0
    return rgb


def depth_colormap(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Depth in turbo colours over the 1-99 percentiles of inverse depth (near red, far blue; the near range,
    where a scene's detail is, gets most of the colours), black where masked out."""
    if not mask.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    inv = np.zeros_like(depth, dtype=np.float64)
    inv[mask] = 1.0 / np.maximum(depth[mask], 1e-6)
    lo, hi = np.percentile(inv[mask], [1, 99])
    return colorize(inv, float(lo), float(hi), mask)


def depth_range_m(depth: np.ndarray, mask: np.ndarray) -> tuple[float, float] | None:
    """(near, far) in metres that ``depth_colormap`` paints red and blue (its 99th and 1st percentiles of
    inverse depth), for a legend; None when nothing is valid."""
    if not mask.any():
        return None
    lo, hi = np.percentile(1.0 / np.maximum(depth[mask].astype(np.float64), 1e-6), [1, 99])
    return float(1.0 / hi), float(1.0 / max(lo, 1e-12))


def _thickness(scale: float, thickness: int | None) -> int:
    return max(1, round(scale)) if thickness is None else thickness


def text_size(text: str, scale: float, thickness: int | None = None) -> tuple[int, int]:
    """(width, height) in pixels of ``text`` as ``put_text`` draws it (height above the baseline)."""
    import cv2

    (w, h), _ = cv2.getTextSize(text, _FONT, scale, _thickness(scale, thickness))
    return int(w), int(h)


def put_text(
    img: np.ndarray,
    text: str,
    org: tuple[int, int],
    scale: float,
    color: tuple[int, int, int] = (0, 0, 0),
    thickness: int | None = None,
    halo: tuple[int, int, int] | None = None,
) -> np.ndarray:
    """Draw ``text`` into ``img`` (in place; returned) with its baseline starting at ``org`` = (x, y).

    ``thickness`` defaults to the font scale rounded (at least 1), so large pictures get a readable stroke;
    ``halo`` draws the text one pixel bolder in that colour underneath first (legible on any background)."""
    import cv2

    t = _thickness(scale, thickness)
    if halo is not None:
        cv2.putText(img, text, org, _FONT, scale, halo, t + 1, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, scale, color, t, cv2.LINE_AA)
    return img


def label_band(text: str, width: int) -> np.ndarray:
    """A white strip ``width`` wide holding ``text``, its font growing with the picture (readable at 4 x 512
    wide too); stacked above a row of tiles it names them."""
    scale = max(0.35, width / 2500)
    height = int(text_size(text, scale, 1)[1] * 1.8) + 2
    band = np.full((height, width, 3), 255, np.uint8)
    return put_text(band, text, (2, height - height // 4), scale)


def label_tile(tile: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``tile`` with ``text`` in its top-left corner, black on a white halo, sized to the tile."""
    scale = max(0.3, tile.shape[0] / 400)
    return put_text(tile.copy(), text, (3, int(14 * scale) + 2), scale, thickness=1, halo=(255, 255, 255))


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 picture as PNG (parent folders made); raise naming the path if OpenCV cannot."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")
    return path
