"""datakit.pictures: the one colour map and text style every picture uses."""

from __future__ import annotations

import cv2
import numpy as np

from datakit import pictures as P


def test_colorize_runs_blue_to_red_and_blacks_out_the_mask() -> None:
    values = np.array([[0.0, 5.0, 10.0, 20.0]])
    mask = np.array([[True, True, True, False]])
    rgb = P.colorize(values, 0.0, 10.0, mask)
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 4, 3)
    lo, hi = rgb[0, 0].astype(int), rgb[0, 2].astype(int)
    assert lo[2] > lo[0] and hi[0] > hi[2]  # low end blue, high end red (RGB order, not OpenCV's BGR)
    assert not rgb[0, 3].any()
    assert np.array_equal(P.colorize(np.array([[-3.0, 99.0]]), 0.0, 10.0), rgb[:, [0, 2]])  # clipped


def test_depth_colormap_puts_near_in_red() -> None:
    depth = np.tile(np.linspace(1.0, 10.0, 32), (4, 1))
    mask = np.ones_like(depth, dtype=bool)
    mask[:, -1] = False
    rgb = P.depth_colormap(depth, mask).astype(int)
    assert rgb[0, 0, 0] > rgb[0, 0, 2] and rgb[0, -2, 2] > rgb[0, -2, 0]
    assert not rgb[:, -1].any()
    assert not P.depth_colormap(depth, np.zeros_like(mask)).any()


def test_text_is_drawn_where_and_as_large_as_text_size_says() -> None:
    assert P._FONT == cv2.FONT_HERSHEY_SIMPLEX
    band = P.label_band("best 1: Rel^p 3.21", 600)
    assert band.shape[1] == 600 and (band < 128).any() and band[:, 300:].min() == 255  # text on the left only
    w, h = P.text_size("best 1: Rel^p 3.21", max(0.35, 600 / 2500), 1)
    dark = np.argwhere((band < 128).any(-1))
    assert dark[:, 1].max() <= 2 + w + 1 and dark[:, 0].max() - dark[:, 0].min() <= h + 4
    tile = np.full((160, 200, 3), 90, np.uint8)
    labelled = P.label_tile(tile, "depth")
    assert (labelled > 180).all(-1).any() and (labelled < 40).all(
        -1
    ).any()  # white halo, black text (on grey 90)
    assert not (tile != 90).any()  # the input tile is left alone


def test_save_png_round_trips_rgb(tmp_path) -> None:
    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[..., 0] = 200  # red
    path = P.save_png(tmp_path / "sub" / "a.png", rgb)
    assert np.array_equal(cv2.imread(str(path))[..., ::-1], rgb)


def test_prediction_grid_shows_near_in_red_like_every_depth_picture() -> None:
    import torch

    from pointdit.visualize import prediction_grid

    z = torch.linspace(0.5, 3.0, 16).repeat(8, 1)  # near on the left
    pts = torch.stack([torch.zeros_like(z), torch.zeros_like(z), z])[None]
    grid = prediction_grid(torch.rand(1, 3, 8, 16), pts, pts, torch.ones(1, 8, 16, dtype=torch.bool))
    assert grid.shape == (8, 64, 3)
    for tile in (grid[:, 16:32], grid[:, 32:48]):  # GT z and predicted z
        near, far = tile[4, 1].astype(int), tile[4, 14].astype(int)
        assert near[0] > near[2] and far[2] > far[0]


def test_the_preview_legend_names_the_depths_its_colour_ends_paint() -> None:
    """``depth_range_m`` (the metres a preview row's title states) is where ``depth_colormap`` puts its red and
    blue ends: a pixel at the near depth gets the turbo map's top colour, one at the far depth its bottom."""
    depth = np.linspace(0.5, 20.0, 10_000).reshape(100, 100)
    valid = np.ones_like(depth, bool)
    near, far = P.depth_range_m(depth, valid)
    assert 0.5 < near < 1.0 and 10.0 < far < 20.0
    probe = np.array([[near, far]])
    both = np.ones_like(probe, bool)
    painted = P.depth_colormap(
        np.concatenate([depth.ravel(), probe.ravel()])[None], np.ones((1, 10_002), bool)
    )
    top, bottom = P.colorize(np.array([[1.0, 0.0]]), 0.0, 1.0)[0]
    assert (
        np.abs(painted[0, -2].astype(int) - top).max() <= 8
        and np.abs(painted[0, -1].astype(int) - bottom).max() <= 8
    )
    assert P.depth_range_m(probe, ~both) is None
