"""The paper's augmentations (appendix A.3): geometric ops joint on image, points and masks; photometric on the image.

Geometry is decided once per sample as a square *source window* (top, left, side L) plus a flip, and then
applied in one resampling of that window to S x S. Resizing the image so that its height (the shorter side
of a landscape image) is S and then taking an S x S crop is the same as taking an L x L window of the source
with L = the shorter side and resizing only that window, so no pixel that the crop would throw away is ever
resampled. At native resolution (stage 2, larger images, probability 1 - ``downscale_p``) L = S and the
window is copied. A portrait image cannot have height S and still give an S x S crop, so its width is
brought to S instead: the rule is "shorter side to S", which is the paper's "height to S" for every
landscape image.

Points and the mask byte (valid bit, sky bit) are resampled with centre-aligned nearest neighbour
(``cv2.INTER_NEAREST_EXACT``), so an output point is always one of the input points: never a blend across a
depth edge, never a depth between two surfaces, and a valid pixel never borrows geometry from an invalid or
sky one. The image is resampled with ``INTER_AREA`` when downscaling (antialiasing) and linear or cubic when
upscaling, on the same centre-aligned pixel grid, so a pixel's point stays attached to its pixel (to within
the half-pixel that nearest neighbour allows). A horizontal flip mirrors all three and negates X, keeping
the camera-space geometry consistent with the mirrored image (OpenCV axes: x right).

Photometric ops act on the uint8 S x S image only (after geometry, so on the fewest pixels) with cv2/numpy:
colour jitter (brightness, contrast, saturation 0.1, hue 0.05, in a random order as torchvision does) on
every sample, then each with its own probability (0.2 in the paper): Gaussian blur, autocontrast, histogram
equalisation, channel permutation, JPEG re-encoding with quality in [40, 100], grayscale.

Randomness comes from the generator the caller passes; ``sample_rng(seed, position, sample_id)`` is the one
the loader uses, so a sample's augmentation depends on (seed, its position in the stream, its id) only and
never on the number of workers or ranks.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from datakit.load.area_resize import area_resize
from datakit.load.photometric import (
    PHOTO_COLUMNS,
    PhotoDraw,
    adjust_brightness,
    adjust_contrast,
    adjust_hue,
    adjust_saturation,
    apply_photometric,
    autocontrast,
    equalize,
    gaussian_blur,
    grayscale,
    jpeg,
    permute_channels,
)
from datakit.seeding import seeded_rng

# cv2 threads would fight the loader's worker processes for the same cores.
cv2.setNumThreads(1)

_UPSCALE = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}
_DOWNSCALE = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}
NEAREST = cv2.INTER_NEAREST_EXACT


@dataclass(frozen=True)
class AugmentConfig:
    """Every augmentation option of appendix A.3 as a field; ``stage1()``, ``stage2()``, ``none()`` are the presets.

    Probabilities are per sample. Ranges are (low, high), inclusive.
    """

    # geometric (image, points, masks jointly)
    allow_native: bool = False  # stage 2: an image larger than S may be cropped at native resolution ...
    downscale_p: float = 0.5  # ... and is downscaled (shorter side to S) with this probability instead
    crop: str = "random"  # "random" square crop, or "center" (evaluation)
    flip_p: float = 0.5  # horizontal flip; negates X
    upscale_interpolation: str = "linear"  # image only, when the window is smaller than S: "linear" | "cubic"
    downscale_interpolation: str = "area"  # image only, when larger: "area" (antialiased) | "linear"
    # photometric (image only): colour jitter, applied with jitter_p (1.0: every sample)
    jitter_p: float = 1.0
    brightness: float = 0.1  # factor uniform in [1 - b, 1 + b]
    contrast: float = 0.1  # factor uniform in [1 - c, 1 + c], blend with the mean grey level
    saturation: float = 0.1  # factor uniform in [1 - s, 1 + s], blend with the per-pixel grey
    hue: float = 0.05  # shift uniform in [-h, h] of a full turn
    # photometric appearance ops, each applied independently with its probability, in this order
    blur_p: float = 0.2
    blur_sigma: tuple[float, float] = (0.1, 2.0)  # torchvision GaussianBlur's default; kernel 2 ceil(3 s) + 1
    autocontrast_p: float = 0.2
    equalize_p: float = 0.2
    channel_permute_p: float = 0.2
    jpeg_p: float = 0.2
    jpeg_quality: tuple[int, int] = (40, 100)
    grayscale_p: float = 0.2

    def __post_init__(self) -> None:
        if self.crop not in ("random", "center"):
            raise ValueError(f"AugmentConfig.crop must be 'random' or 'center', got {self.crop!r}")
        if self.upscale_interpolation not in _UPSCALE:
            raise ValueError(f"AugmentConfig.upscale_interpolation must be one of {sorted(_UPSCALE)}")
        if self.downscale_interpolation not in _DOWNSCALE:
            raise ValueError(f"AugmentConfig.downscale_interpolation must be one of {sorted(_DOWNSCALE)}")
        for name in (
            "downscale_p",
            "flip_p",
            "jitter_p",
            "blur_p",
            "autocontrast_p",
            "equalize_p",
            "channel_permute_p",
            "jpeg_p",
            "grayscale_p",
        ):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be a probability in [0, 1], got {v}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"AugmentConfig.hue must be in [0, 0.5], got {self.hue}")
        lo, hi = self.jpeg_quality
        if not 1 <= lo <= hi <= 100:
            raise ValueError(
                f"AugmentConfig.jpeg_quality must be 1 <= low <= high <= 100, got {self.jpeg_quality}"
            )
        if not 0 < self.blur_sigma[0] <= self.blur_sigma[1]:
            raise ValueError(f"AugmentConfig.blur_sigma must be 0 < low <= high, got {self.blur_sigma}")

    @classmethod
    def stage1(cls) -> AugmentConfig:
        """Stage 1 (256): shorter side (the height) to S always, random square crop, flip, full photometric."""
        return cls()

    @classmethod
    def stage2(cls) -> AugmentConfig:
        """Stage 2 (512): smaller images upscaled; larger ones downscaled with p = ``downscale_p`` (0.5), else
        cropped at native size."""
        return cls(allow_native=True)

    @classmethod
    def none(cls) -> AugmentConfig:
        """Evaluation: shorter side to S, centre crop, nothing random."""
        return cls(crop="center", flip_p=0.0).geometric_only()

    @classmethod
    def preset(cls, name: str) -> AugmentConfig:
        """The preset called ``name`` (``PRESETS``: the one list every config, CLI and stream goes through)."""
        if name not in PRESETS:
            raise ValueError(f"unknown augmentation preset {name!r}; known: {sorted(PRESETS)}")
        return getattr(cls, name)()

    def geometric_only(self) -> AugmentConfig:
        """The same geometry with every photometric op off (tests, debugging)."""
        return replace(
            self,
            jitter_p=0.0,
            blur_p=0.0,
            autocontrast_p=0.0,
            equalize_p=0.0,
            channel_permute_p=0.0,
            jpeg_p=0.0,
            grayscale_p=0.0,
        )

    @property
    def is_random(self) -> bool:
        photometric = (
            self.jitter_p,
            self.blur_p,
            self.autocontrast_p,
            self.equalize_p,
            self.channel_permute_p,
            self.jpeg_p,
            self.grayscale_p,
        )
        return (
            self.crop == "random" or self.flip_p > 0 or self.allow_native or any(p > 0 for p in photometric)
        )


# The named presets (YAML ``data.augment``, ``PointMapStream(augment=NAME)``); each is the classmethod of that name.
PRESETS = ("stage1", "stage2", "none")
DEFAULT_TRAIN_PRESET = (
    "stage2"  # at S = 256 on SceneNet's 320x240 this is exactly stage 1 (nothing is larger)
)


def sample_rng(seed: int, position: int, sample_id: str) -> np.random.Generator:
    """The generator of one draw: a function of (seed, stream position, sample id) only (``datakit.seeding``)."""
    return seeded_rng(seed, "augment", int(position), sample_id)


# --- geometry ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Window:
    """The geometric decision for one sample: the square source window [top, top+side) x [left, left+side),
    resampled to S x S, then mirrored if ``flip``."""

    top: int
    left: int
    side: int
    flip: bool

    def source_of(self, i: np.ndarray, j: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Source pixel centres (row, col), in continuous pixel units, of output pixels (i, j)."""
        s = self.side / size
        jj = (size - 1 - j) if self.flip else j
        return self.top + (i + 0.5) * s - 0.5, self.left + (jj + 0.5) * s - 0.5


def plan_window(
    height: int, width: int, size: int, cfg: AugmentConfig, rng: np.random.Generator | None
) -> Window:
    """Choose the source window and flip for an image of ``height`` x ``width`` at working resolution ``size``."""
    short = min(height, width)
    side = short
    if cfg.allow_native and short > size:
        # stage 2: larger images are downscaled with probability downscale_p, else cropped at native resolution
        if rng is None or rng.random() >= cfg.downscale_p:
            side = size
    if cfg.crop == "center" or rng is None:
        top, left = (height - side) // 2, (width - side) // 2
    else:
        top = int(rng.integers(0, height - side + 1))
        left = int(rng.integers(0, width - side + 1))
    flip = bool(rng is not None and cfg.flip_p > 0 and rng.random() < cfg.flip_p)
    return Window(top, left, side, flip)


def _bits(a: np.ndarray) -> np.ndarray:
    """An integer view of a float array (same bytes): nearest resampling, flips and the sign flip of X are
    then bit copies in cv2's integer kernels, exact for any value (numpy's float16 arithmetic is slow)."""
    return a.view(_BITS[a.dtype.itemsize]) if a.dtype.kind == "f" and a.dtype.itemsize in _BITS else a


_BITS = {2: np.int16, 4: np.int32}


def _negate_x(pts: np.ndarray) -> None:
    """X = -X in place on an HxWx3 point array (or its ``_bits`` view): the sign bit, as ``*= -1`` would."""
    x = pts[..., 0]
    if pts.dtype.kind == "i":
        np.bitwise_xor(x, np.iinfo(pts.dtype).min, out=x)
    else:
        np.negative(x, out=x)


def apply_window(
    image: np.ndarray,
    points: np.ndarray,
    mask: np.ndarray,
    win: Window,
    size: int,
    cfg: AugmentConfig,
    copy: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample the window of image (uint8 HxWx3), points (float HxWx3) and mask byte (uint8 HxW) to S x S.

    Points keep their dtype and their bits (nearest neighbour copies values; float16 from a shard is fine).
    ``copy=False`` may return read-only views into the inputs when the window is a plain native crop (the
    caller copies them into its batch anyway).
    """
    t, x0, s = win.top, win.left, win.side
    img, pts, msk = (
        image[t : t + s, x0 : x0 + s],
        _bits(points)[t : t + s, x0 : x0 + s],
        mask[t : t + s, x0 : x0 + s],
    )
    if s != size:
        img = resample_image(img, win, size, cfg)
        pts = cv2.resize(pts, (size, size), interpolation=NEAREST)
        msk = cv2.resize(msk, (size, size), interpolation=NEAREST)
        if win.flip:  # in place: the resized arrays are already ours
            cv2.flip(pts, 1, dst=pts)
            cv2.flip(msk, 1, dst=msk)
    elif win.flip:
        img, pts, msk = cv2.flip(img, 1), cv2.flip(pts, 1), cv2.flip(msk, 1)
    elif copy:
        # a plain crop is a view into the (possibly read-only) source arrays: copy, so the result is the caller's
        img, pts, msk = img.copy(), pts.copy(), msk.copy()
    if win.flip:
        _negate_x(pts)
    return img, pts.view(points.dtype), msk


def resample_image(img: np.ndarray, win: Window, size: int, cfg: AugmentConfig) -> np.ndarray:
    """The image's window ``img`` (side x side) resampled to S x S and mirrored if ``win.flip``: a new array.

    Area when downscaling (OpenCV's ``INTER_AREA``, bit for bit, by ``datakit.load.area_resize``: 0.6x of
    OpenCV's time at 720 -> 512), linear or cubic when upscaling (``cfg``)."""
    if win.side == size:
        return cv2.flip(img, 1) if win.flip else img.copy()
    interp = (
        _DOWNSCALE[cfg.downscale_interpolation] if win.side > size else _UPSCALE[cfg.upscale_interpolation]
    )
    if interp == cv2.INTER_AREA:
        out = area_resize(img, size, size)
    else:
        out = cv2.resize(img, (size, size), interpolation=interp)
    if win.flip:
        cv2.flip(out, 1, dst=out)
    return out


# --- photometric --------------------------------------------------------------------------------------------------


def draw_photometric(cfg: AugmentConfig, rng: np.random.Generator) -> PhotoDraw:
    """The draws of ``photometric``, in its order: applying them is the same as drawing while applying."""
    jitter, order = None, ()
    if cfg.jitter_p > 0 and rng.random() < cfg.jitter_p:
        jitter = (
            float(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)),
            float(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)),
            float(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)),
            float(rng.uniform(-cfg.hue, cfg.hue)),
        )
        order = tuple(int(k) for k in rng.permutation(4))
    sigma = float(rng.uniform(*cfg.blur_sigma)) if cfg.blur_p > 0 and rng.random() < cfg.blur_p else None
    auto = bool(cfg.autocontrast_p > 0 and rng.random() < cfg.autocontrast_p)
    equal = bool(cfg.equalize_p > 0 and rng.random() < cfg.equalize_p)
    perm = None
    if cfg.channel_permute_p > 0 and rng.random() < cfg.channel_permute_p:
        perm = tuple(int(k) for k in rng.permutation(3))
    quality = None
    if cfg.jpeg_p > 0 and rng.random() < cfg.jpeg_p:
        quality = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
    gray = bool(cfg.grayscale_p > 0 and rng.random() < cfg.grayscale_p)
    return PhotoDraw(jitter, order, sigma, auto, equal, perm, quality, gray)


def photometric(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Image-only ops of A.3 on a uint8 RGB image; returns a new uint8 image (or ``img`` when nothing ran)."""
    return apply_photometric(img, draw_photometric(cfg, rng))


# --- one sample ---------------------------------------------------------------------------------------------------


def _check(image: np.ndarray, points: np.ndarray, mask: np.ndarray) -> tuple[int, int]:
    h, w = image.shape[:2]
    if points.shape[:2] != (h, w) or mask.shape != (h, w):
        raise ValueError(
            f"augment: image {image.shape}, points {points.shape} and mask {mask.shape} disagree"
        )
    return h, w


def augment(
    image: np.ndarray,
    points: np.ndarray,
    mask: np.ndarray,
    size: int,
    cfg: AugmentConfig,
    rng: np.random.Generator | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Window]:
    """Geometry then photometry for one sample; ``rng=None`` means deterministic (centre crop, nothing random).

    Returns (image uint8 SxSx3, points SxSx3 in the input's float dtype, mask byte uint8 SxS, the window).
    """
    h, w = _check(image, points, mask)
    win = plan_window(h, w, size, cfg, rng)
    img, pts, msk = apply_window(image, points, mask, win, size, cfg)
    if rng is not None:
        img = photometric(img, cfg, rng)
    return img, pts, msk, win


def augment_into(
    image: np.ndarray,
    points: np.ndarray,
    mask: np.ndarray,
    cfg: AugmentConfig,
    rng: np.random.Generator | None,
    out_image: np.ndarray,
    out_points: np.ndarray,
    out_mask: np.ndarray,
    photo_row: np.ndarray | None = None,
) -> Window:
    """``augment`` written straight into one sample's slots of a batch, channels first: ``out_image`` (3,S,S)
    uint8, ``out_points`` (3,S,S) float16 or float32, ``out_mask`` (S,S) uint8 (the loader's batch layout).

    Same values as ``augment`` (a test holds them equal); the difference is the copies it saves: the planes
    are split once into the batch (no HWC temporaries, no float conversion of the image), and points keep
    their stored bits when ``out_points`` has the stored dtype (float16 -> float32 is exact when it has not).

    ``photo_row`` (float64, ``PHOTO_COLUMNS``): photometry on the device. The draws are made here, from the
    same generator in the same order, and written to the row instead of applied; a sample whose JPEG draw
    fires (JPEG cannot run on the device) is done whole here and ships ``device`` = 0, as does one without
    random augmentation.
    """
    h, w = _check(image, points, mask)
    size = out_mask.shape[0]
    if (
        out_image.shape != (3, size, size)
        or out_points.shape != (3, size, size)
        or out_mask.shape != (size, size)
    ):
        raise ValueError(
            f"augment_into: outputs {out_image.shape} {out_points.shape} {out_mask.shape} are not (3,S,S) (S,S)"
        )
    win = plan_window(h, w, size, cfg, rng)
    img, pts, msk = apply_window(image, points, mask, win, size, cfg, copy=False)
    image_into(img, cfg, rng, out_image, photo_row)
    if out_points.dtype == pts.dtype:
        cv2.split(_bits(pts), list(_bits(out_points)))
    else:
        np.copyto(out_points, pts.transpose(2, 0, 1))  # a widening cast (float16 -> float32): exact
    np.copyto(out_mask, msk)
    return win


def image_into(
    img: np.ndarray,
    cfg: AugmentConfig,
    rng: np.random.Generator | None,
    out_image: np.ndarray,
    photo_row: np.ndarray | None = None,
) -> None:
    """The photometry of one resampled S x S image (drawn after its window, from the same generator), split
    into its (3,S,S) batch slot; with ``photo_row`` the draws are written there instead (``augment_into``)."""
    if photo_row is not None:
        photo_row[:] = 0.0
    if rng is not None:
        draw = draw_photometric(cfg, rng)
        if photo_row is None or draw.jpeg_quality is not None:
            img = apply_photometric(img, draw)
        else:
            draw.to_row(photo_row)
    # a native crop is a strided view: cv2.split copies it slowly (0.22 ms at 512), a contiguous copy first is 5x faster
    cv2.split(img if img.flags.c_contiguous else np.ascontiguousarray(img), list(out_image))


__all__ = [
    "PHOTO_COLUMNS",
    "AugmentConfig",
    "PhotoDraw",
    "adjust_brightness",
    "adjust_contrast",
    "adjust_hue",
    "adjust_saturation",
    "apply_photometric",
    "autocontrast",
    "draw_photometric",
    "equalize",
    "gaussian_blur",
    "grayscale",
    "jpeg",
    "permute_channels",
    "PRESETS",
    "Window",
    "augment",
    "augment_into",
    "apply_window",
    "image_into",
    "resample_image",
    "plan_window",
    "photometric",
    "sample_rng",
]
