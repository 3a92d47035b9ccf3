"""The photometric ops of appendix A.3 on one uint8 RGB image, and one sample's draws applied in order.

Split from ``datakit.load.augment`` (which draws the parameters from the sample's generator and owns the
configuration): each op here is a pure function of the image and its parameter, computed with cv2's
integer/SIMD kernels; ``PhotoDraw`` is one sample's draws, applied by ``apply_photometric`` or shipped to the
device as a row of ``PHOTO_COLUMNS`` (``pointdit.train.device_augment`` applies the same ops there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# --- the ops --------------------------------------------------------------------------------------------------

_RAMP = np.arange(256, dtype=np.float32)


def _table(values: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(values), 0, 255).astype(np.uint8)


def _lut(img: np.ndarray, table: np.ndarray) -> np.ndarray:
    return cv2.LUT(img, _table(table))


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def adjust_brightness(img: np.ndarray, factor: float) -> np.ndarray:
    """``clip(rint(x * factor))`` per value; cv2's SIMD scaling computes exactly that (float32 product, round
    half to even, saturate), twice as fast as the equivalent LUT (a test compares them on every value)."""
    return cv2.convertScaleAbs(img, alpha=factor)  # the factor is positive: the abs never acts


def adjust_contrast(img: np.ndarray, factor: float) -> np.ndarray:
    """Blend with the mean grey level: ``clip(rint(x * factor + (1 - factor) * mean))`` per value (a LUT: cv2's
    addWeighted rounds the sum differently in about 1 value in 300)."""
    mean = cv2.sumElems(_gray(img))[0] / (
        img.shape[0] * img.shape[1]
    )  # exact integer sum / n, as numpy's mean
    return _lut(img, _RAMP * factor + (1.0 - factor) * mean)


def adjust_saturation(img: np.ndarray, factor: float) -> np.ndarray:
    gray3 = cv2.cvtColor(_gray(img), cv2.COLOR_GRAY2RGB)
    return cv2.addWeighted(img, factor, gray3, 1.0 - factor, 0.0)


def adjust_hue(img: np.ndarray, shift: float) -> np.ndarray:
    """Rotate the hue by ``shift`` of a full turn (HSV with the full 0..255 hue range).

    The rotation is uint8 addition in place on the H plane, whose wrap-around is the mod 256 of a turn."""
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)
    h = hsv[..., 0]
    np.add(h, np.uint8(int(round(shift * 256)) % 256), out=h)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


def autocontrast(img: np.ndarray) -> np.ndarray:
    """Stretch each channel's [min, max] to [0, 255] (a flat channel is left alone); one 3-channel LUT."""
    table = np.empty((256, 1, 3), np.float32)
    for ch, plane in enumerate(cv2.split(img)):
        lo, hi = cv2.minMaxLoc(plane)[:2]
        table[:, 0, ch] = (_RAMP - lo) * (255.0 / (hi - lo)) if hi > lo else _RAMP
    return cv2.LUT(img, _table(table))


def equalize(img: np.ndarray) -> np.ndarray:
    return cv2.merge([cv2.equalizeHist(plane) for plane in cv2.split(img)])


def permute_channels(img: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``img[..., order]`` through cv2 (split + merge: 6x faster than numpy's fancy indexing)."""
    planes = cv2.split(img)
    return cv2.merge([planes[int(k)] for k in order])


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    k = 2 * math.ceil(3 * sigma) + 1
    return cv2.GaussianBlur(img, (k, k), sigma)


def jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """Encode (the codec takes BGR) and decode straight to RGB: the same bytes as swapping by hand."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise RuntimeError("cv2 could not JPEG-encode an image")
    # our encoder writes no EXIF, so skipping the orientation lookup changes nothing and saves a third
    return cv2.imdecode(buf, cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION)


def grayscale(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(_gray(img), cv2.COLOR_GRAY2RGB)


@dataclass(frozen=True)
class PhotoDraw:
    """One sample's photometric draws, made before any op runs (the image never steers a draw), so the loader
    can ship them to the device instead of applying them (``pointdit.train.device_augment``)."""

    jitter: tuple[float, float, float, float] | None  # brightness, contrast, saturation factors; hue shift
    order: tuple[int, ...]  # the jitter's op order (0..3 as in ``jitter``)
    blur_sigma: float | None
    autocontrast: bool
    equalize: bool
    permute: tuple[int, ...] | None
    jpeg_quality: int | None  # the one op that stays on the CPU
    grayscale: bool

    def to_row(self, row: np.ndarray) -> None:
        """Write the draws into one float64 row of ``PHOTO_COLUMNS`` (no JPEG column: a JPEG sample is done
        whole on the CPU and ships ``device`` = 0)."""
        row[:] = 0.0
        row[0] = 1.0
        if self.jitter is not None:
            row[1], row[2:6], row[6:10] = 1.0, self.jitter, self.order
        if self.blur_sigma is not None:
            row[10], row[11] = 1.0, self.blur_sigma
        row[12], row[13], row[18] = self.autocontrast, self.equalize, self.grayscale
        if self.permute is not None:
            row[14], row[15:18] = 1.0, self.permute


# the columns of a shipped row (batch key ``photometric``, float64 (B, 19)); ``device`` = 0: nothing left to do
PHOTO_COLUMNS = (
    "device",
    "jitter",
    "brightness",
    "contrast",
    "saturation",
    "hue",
    "order0",
    "order1",
    "order2",
    "order3",
    "blur",
    "blur_sigma",
    "autocontrast",
    "equalize",
    "permute",
    "perm0",
    "perm1",
    "perm2",
    "grayscale",
)


def apply_photometric(img: np.ndarray, d: PhotoDraw) -> np.ndarray:
    """Apply one sample's draws to a uint8 RGB image; returns a new image (or ``img`` when nothing ran)."""
    if d.jitter is not None:
        ops = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
        for k in d.order:
            if d.jitter[k] != (0.0 if k == 3 else 1.0):
                img = ops[k](img, d.jitter[k])
    if d.blur_sigma is not None:
        img = gaussian_blur(img, d.blur_sigma)
    if d.autocontrast:
        img = autocontrast(img)
    if d.equalize:
        img = equalize(img)
    if d.permute is not None:
        img = permute_channels(img, np.asarray(d.permute))
    if d.jpeg_quality is not None:
        img = jpeg(img, d.jpeg_quality)
    if d.grayscale:
        img = grayscale(img)
    return img
