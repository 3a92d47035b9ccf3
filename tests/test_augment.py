"""Augmentations: geometry stays attached across image, points and masks; nearest never blends; photometry is image-only."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from datakit.format.shards import MASK_SKY, MASK_VALID, encode_mask
from datakit.load.augment import (
    PRESETS,
    AugmentConfig,
    Window,
    adjust_brightness,
    adjust_contrast,
    adjust_hue,
    apply_window,
    augment,
    augment_into,
    autocontrast,
    equalize,
    grayscale,
    jpeg,
    permute_channels,
    photometric,
    plan_window,
    sample_rng,
)
from tests.fixtures.shards import coord_sample


def _arrays(h: int, w: int, sky_rows: int = 0, invalid_cols: int = 0):
    s = coord_sample("t", 3, h, w, sky_rows=sky_rows, invalid_cols=invalid_cols)
    return s.image, s.points.astype(np.float16), encode_mask(s.valid, s.sky), s


def _source_col(points: np.ndarray, width: int, flipped: bool) -> np.ndarray:
    """Invert the fixture's encoding X = c + 0.5 - W/2 (X negated by a flip)."""
    x = points[..., 0].astype(np.float64)
    return (-x if flipped else x) + width / 2 - 0.5


def _source_row(points: np.ndarray, height: int) -> np.ndarray:
    return points[..., 1].astype(np.float64) + height / 2 - 0.5


@pytest.mark.parametrize("flip", [False, True])
def test_native_crop_is_an_exact_shift_and_flip_negates_x(flip: bool) -> None:
    image, points, mask, _ = _arrays(60, 90, sky_rows=5, invalid_cols=7)
    size = 32
    win = Window(top=11, left=40, side=size, flip=flip)
    img, pts, msk = apply_window(image, points, mask, win, size, AugmentConfig.stage2())
    exp_img = image[11:43, 40:72]
    exp_pts = points[11:43, 40:72].copy()
    exp_msk = mask[11:43, 40:72]
    if flip:
        exp_img, exp_pts, exp_msk = exp_img[:, ::-1], exp_pts[:, ::-1].copy(), exp_msk[:, ::-1]
        exp_pts[..., 0] *= -1
    np.testing.assert_array_equal(img, exp_img)
    np.testing.assert_array_equal(pts, exp_pts)
    np.testing.assert_array_equal(msk, exp_msk)
    # camera x points right: X must increase from left to right in the output, flipped or not
    valid = (msk & MASK_VALID) != 0
    row = pts[20][valid[20]][:, 0].astype(np.float64)
    assert row.size > 10 and np.all(np.diff(row) > 0)


@pytest.mark.parametrize("size", [17, 48, 96])  # downscale (24 -> 17), upscale x2, x4
@pytest.mark.parametrize("flip", [False, True])
def test_resampled_point_stays_attached_to_its_pixel(size: int, flip: bool) -> None:
    h, w = 24, 40
    image, points, mask, _ = _arrays(h, w)
    win = Window(top=0, left=9, side=24, flip=flip)
    img, pts, msk = apply_window(image, points, mask, win, size, AugmentConfig.stage1())
    i, j = np.mgrid[0:size, 0:size]
    row_c, col_c = win.source_of(i, j, size)  # continuous source coordinates of each output pixel centre
    # nearest neighbour: the point comes from the source pixel under the output pixel's centre (+- half a pixel)
    assert np.abs(_source_col(pts, w, flip) - col_c).max() <= 0.5 + 1e-6
    assert np.abs(_source_row(pts, h) - row_c).max() <= 0.5 + 1e-6
    # the image (R = column, G = row: linear ramps) resampled on the same grid carries the same coordinates
    interior = (col_c > 1) & (col_c < w - 2) & (row_c > 1) & (row_c < h - 2)
    assert np.abs(img[..., 0][interior] - col_c[interior]).max() <= 1.0
    assert np.abs(img[..., 1][interior] - row_c[interior]).max() <= 1.0
    # and image and points agree with each other pixel by pixel
    assert np.abs(img[..., 0][interior] - _source_col(pts, w, flip)[interior]).max() <= 1.5
    # a flip that forgot the points (or the sign) is caught by the same check
    wrong = _source_col(pts[:, ::-1], w, flip)
    assert np.abs(img[..., 0][interior] - wrong[interior]).max() > 5


def test_nearest_never_invents_a_depth_between_two_surfaces() -> None:
    h, w = 31, 45
    depth = np.where(np.arange(w)[None, :] < 17, 1.0, 5.0) * np.ones((h, 1))
    s = coord_sample("t", 0, h, w, depth=depth, sky_rows=4, invalid_cols=3)
    points, mask = s.points.astype(np.float16), encode_mask(s.valid, s.sky)
    src_points = {tuple(p) for p in points.reshape(-1, 3).tolist()}
    cfg = AugmentConfig.stage2()
    for k, size in enumerate((13, 22, 31, 50, 77)):
        for trial in range(6):
            rng = sample_rng(7, k * 10 + trial, "edge")
            img, pts, msk, win = augment(s.image, points, mask, size, cfg, rng)
            z = pts[..., 2].astype(np.float64)
            valid = (msk & MASK_VALID) != 0
            assert set(np.unique(z[valid]).tolist()) <= {1.0, 5.0}
            # every output point is one of the input points (X negated back if flipped)
            p = pts.reshape(-1, 3).astype(np.float64).copy()
            if win.flip:
                p[:, 0] *= -1
            assert {tuple(q) for q in p.tolist()} <= src_points
            # sky and invalid pixels keep their zero points: masks travel with their points
            assert np.all(pts[~valid] == 0)
            assert np.all(pts[valid][:, 2] > 0)
            assert not np.any(valid & ((msk & MASK_SKY) != 0))
    # the check discriminates: linear interpolation of the same window does invent depths
    blended = cv2.resize(points[:, 5:36].astype(np.float32), (50, 50), interpolation=cv2.INTER_LINEAR)[..., 2]
    assert np.any((blended > 1.01) & (blended < 4.99))


def test_resize_policies_follow_the_paper() -> None:
    s1, s2, ev = AugmentConfig.stage1(), AugmentConfig.stage2(), AugmentConfig.none()
    rng = np.random.default_rng(0)
    # SceneNet 240x320 at 256: upscaled (window = the full height), random horizontal offset
    wins = [plan_window(240, 320, 256, s1, rng) for _ in range(200)]
    assert {w.side for w in wins} == {240} and {w.top for w in wins} == {0}
    assert min(w.left for w in wins) == 0 and max(w.left for w in wins) == 80
    # stage 2, a larger image: downscaled with p = 0.5, else cropped at native resolution
    sides = np.array([plan_window(600, 900, 512, s2, rng).side for _ in range(2000)])
    assert set(sides.tolist()) == {600, 512}
    assert abs((sides == 600).mean() - 0.5) < 0.05
    # stage 2, a smaller image: always upscaled
    assert {plan_window(375, 1242, 512, s2, rng).side for _ in range(50)} == {375}
    # stage 1 never crops at native resolution
    assert {plan_window(600, 900, 512, s1, rng).side for _ in range(50)} == {600}
    # evaluation: shorter side to S, centre crop, no flip; portrait images use their width
    assert plan_window(480, 640, 256, ev, None) == Window(0, 80, 480, False)
    assert plan_window(640, 480, 256, ev, rng) == Window(80, 0, 480, False)
    # a flip happens about half the time
    flips = np.mean([plan_window(100, 100, 64, s1, rng).flip for _ in range(2000)])
    assert abs(flips - 0.5) < 0.05


def test_photometric_touches_the_image_only_and_is_deterministic() -> None:
    image, points, mask, _ = _arrays(60, 80, sky_rows=6)
    image = (image.astype(np.int32) * 3 % 256).astype(np.uint8)
    full, geo = AugmentConfig.stage2(), AugmentConfig.stage2().geometric_only()
    changed = 0
    for pos in range(20):
        a = augment(image, points, mask, 48, full, sample_rng(1, pos, "x"))
        b = augment(image, points, mask, 48, geo, sample_rng(1, pos, "x"))
        c = augment(image, points, mask, 48, full, sample_rng(1, pos, "x"))
        assert a[3] == b[3]
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
        np.testing.assert_array_equal(a[0], c[0])  # same (seed, position, id): same augmentation
        changed += int(not np.array_equal(a[0], b[0]))
    assert changed >= 18  # colour jitter runs on every sample
    d = augment(image, points, mask, 48, full, sample_rng(1, 0, "y"))
    e = augment(image, points, mask, 48, full, sample_rng(1, 0, "x"))
    assert not np.array_equal(d[0], e[0])  # another id: another draw


def test_photometric_ops() -> None:
    rng = np.random.default_rng(3)
    img = rng.integers(60, 180, size=(40, 40, 3), dtype=np.uint8)
    g = grayscale(img)
    assert np.array_equal(g[..., 0], g[..., 1]) and np.array_equal(g[..., 1], g[..., 2])
    ac = autocontrast(img)
    assert ac.reshape(-1, 3).min(0).tolist() == [0, 0, 0] and ac.reshape(-1, 3).max(0).tolist() == [
        255,
        255,
        255,
    ]
    eq = equalize(img)
    assert eq.max() == 255 and abs(float(eq.mean()) - 127.5) < 10
    jp = jpeg(img, 40)
    assert (
        jp.shape == img.shape
        and not np.array_equal(jp, img)
        and abs(float(jp.mean()) - float(img.mean())) < 3
    )
    # channel permutation only: the multiset of channel images is preserved
    cfg = AugmentConfig.none()
    from dataclasses import replace

    perm = replace(cfg, channel_permute_p=1.0)
    out = photometric(img, perm, np.random.default_rng(5))
    assert sorted(out[..., k].tobytes() for k in range(3)) == sorted(img[..., k].tobytes() for k in range(3))
    # brightness alone stays within its +-10 % factor
    bright = replace(cfg, jitter_p=1.0, contrast=0.0, saturation=0.0, hue=0.0)
    for seed in range(10):
        ratio = photometric(img, bright, np.random.default_rng(seed)).mean() / img.mean()
        assert 0.89 < ratio < 1.11
    # every photometric op on at once still gives a valid image
    allon = AugmentConfig(
        blur_p=1, autocontrast_p=1, equalize_p=1, channel_permute_p=1, jpeg_p=1, grayscale_p=1
    )
    out = photometric(img, allon, np.random.default_rng(0))
    assert out.dtype == np.uint8 and out.shape == img.shape


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="crop"):
        AugmentConfig(crop="middle")
    with pytest.raises(ValueError, match="flip_p"):
        AugmentConfig(flip_p=1.5)
    with pytest.raises(ValueError, match="jpeg_quality"):
        AugmentConfig(jpeg_quality=(50, 120))
    with pytest.raises(ValueError, match="preset"):
        AugmentConfig.preset("stage3")
    assert not AugmentConfig.none().is_random and AugmentConfig.stage1().is_random


ALL_ON = AugmentConfig(
    allow_native=True, blur_p=1, autocontrast_p=1, equalize_p=1, channel_permute_p=1, jpeg_p=1, grayscale_p=0
)


@pytest.mark.parametrize("stored", [np.float16, np.float32])
def test_augment_into_writes_what_augment_returns(stored) -> None:
    """The loader's path (channel planes straight into the batch) equals the reference, bit for bit, for every
    preset and every op on; into float32 slots a float16 sample widens exactly; and it is deterministic."""
    rng = np.random.default_rng(4)
    cases = [((40, 56), 32), ((56, 40), 48), ((30, 30), 30), ((64, 96), 40)]  # down, up, native, crops
    for (h, w), size in cases:
        image = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (5, 5), 1.0)
        points = (rng.standard_normal((h, w, 3)) * 30).astype(stored)
        points[:3] = 0  # zeros negate to -0.0 under a flip, in both paths
        mask = rng.integers(0, 4, (h, w), dtype=np.uint8)
        for cfg in [AugmentConfig.preset(n) for n in PRESETS] + [ALL_ON]:
            for pos in range(6):

                def key(cfg=cfg, pos=pos, size=size) -> np.random.Generator | None:
                    return sample_rng(2, pos, f"s{size}") if cfg.is_random else None

                img, pts, msk, win = augment(image, points, mask, size, cfg, key())
                outs = []
                for dtype in (stored, np.float32):
                    oi, om = np.empty((3, size, size), np.uint8), np.empty((size, size), np.uint8)
                    op = np.full((3, size, size), np.nan, dtype)
                    assert augment_into(image, points, mask, cfg, key(), oi, op, om) == win
                    np.testing.assert_array_equal(oi, img.transpose(2, 0, 1))
                    np.testing.assert_array_equal(om, msk)
                    ref = np.ascontiguousarray(pts.transpose(2, 0, 1)).astype(dtype)
                    assert op.tobytes() == ref.tobytes()  # bits, so -0.0 and 0.0 are told apart
                    outs.append(oi)
                np.testing.assert_array_equal(outs[0], outs[1])  # same (seed, position, id): same output
    with pytest.raises(ValueError, match="augment_into: outputs"):
        augment_into(image, points, mask, ALL_ON, None, oi[:2], op, om)


def test_fast_photometric_paths_equal_their_definitions() -> None:
    """The cv2 fast paths compute exactly the per-value definitions (tables over all 256 values)."""
    rng = np.random.default_rng(0)
    every = np.repeat(np.arange(256, dtype=np.uint8), 3).reshape(1, 256, 3)
    img = np.concatenate([np.repeat(every, 8, axis=0), rng.integers(0, 256, (24, 256, 3), dtype=np.uint8)])
    ramp = np.arange(256, dtype=np.float32)
    gray_mean = float(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean())
    for _ in range(200):
        f = float(rng.uniform(0.9, 1.1))
        bright = np.clip(np.rint(ramp * f), 0, 255).astype(np.uint8)
        np.testing.assert_array_equal(adjust_brightness(img, f), cv2.LUT(img, bright))
        contrast = np.clip(np.rint(ramp * f + (1.0 - f) * gray_mean), 0, 255).astype(np.uint8)
        np.testing.assert_array_equal(adjust_contrast(img, f), cv2.LUT(img, contrast))
    for shift in (-0.05, -0.0411, -0.013, 0.0, 0.02, 0.0489, 0.05, 0.5):  # 0.0489 turns: 12.52 steps -> 13
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)
        hsv[..., 0] = (hsv[..., 0].astype(np.int64) + round(shift * 256)) % 256  # a turn is 256 hue steps
        np.testing.assert_array_equal(adjust_hue(img, shift), cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL))
    for order in ([2, 0, 1], [1, 2, 0], [0, 2, 1]):
        np.testing.assert_array_equal(permute_channels(img, np.array(order)), img[..., order])
    smooth = cv2.GaussianBlur(img, (5, 5), 2.0)
    for q in (40, 75, 100):
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(smooth[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, q])
        np.testing.assert_array_equal(jpeg(smooth, q), cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])


def test_presets_are_named_once() -> None:
    assert PRESETS == ("stage1", "stage2", "none")
    for name in PRESETS:
        assert AugmentConfig.preset(name) == getattr(AugmentConfig, name)()
    from pointdit.train.config import AUGMENT_PRESETS

    assert AUGMENT_PRESETS is PRESETS  # the trainer's config validates against the same tuple
