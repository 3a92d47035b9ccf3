"""Pictures a person can read: training panels large and labelled, best/worst labels never cut, the predicted
depth's colour bar naming its unit, the loss curve's ticks agreeing with its axis label."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from datakit import label_band, text_size
from pointdit.visualize import (
    COLOUR_LEGEND,
    PANEL,
    _header,
    band_scale,
    column_names,
    curve_ticks,
    curve_title,
    fit_lines,
    text_bands,
)

LONG_ID = (
    "hypersim/ai_001_010/cam_00/frame.0042_" + "with_a_long_suffix_that_no_picture_is_wide_enough_for_" * 2
)


def _ink_at_right_edge(band: np.ndarray) -> bool:
    """Dark pixels in the last 3 columns of a white band: its text ran into the edge (was cut)."""
    return bool((band[:, -3:] < 200).any())


def _points(n: int, s: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, s), torch.linspace(-1, 1, s), indexing="ij")
    z = 2.0 + (yy + 1) + 0.05 * torch.randn(n, s, s, generator=g)
    return torch.stack([xx * z, yy * z, z], 1)


def test_a_label_wider_than_the_picture_is_wrapped_not_cut() -> None:
    width = 4 * PANEL
    label = f"worst 3: Rel^p 41.27  {LONG_ID}"
    assert _ink_at_right_edge(label_band(label, width))  # in one band it would be cut (the old picture)
    lines = fit_lines(label, width - 6, band_scale(width))
    assert len(lines) > 1 and "".join(lines).replace(" ", "") == label.replace(" ", "")  # nothing lost
    for line in lines:
        assert text_size(line, band_scale(width), 1)[0] < width
        assert not _ink_at_right_edge(label_band(line, width))
    assert not _ink_at_right_edge(text_bands(label, width))


def test_best_worst_picture_carries_whole_labels_and_metres() -> None:
    from pointdit.evaluate.pictures import best_worst_grid

    n, s = 2, 24
    gt = _points(n, s).permute(0, 2, 3, 1).numpy().astype(np.float32)
    pred = (gt * 0.5 + 0.1).astype(np.float32)
    valid = np.ones((n, s, s), bool)
    chosen = [("best", 1, 0.0312, 0, LONG_ID), ("worst", 1, 0.2531, 1, "procedural_eval/scene_00044")]
    grid = best_worst_grid(chosen, torch.rand(n, 3, s, s), gt, pred, valid)
    width = grid.shape[1]
    assert width >= 4 * PANEL  # tiles enlarged from 24 px
    header = _header(column_names("m"), width // 4 + 1)[:, :width]
    legend = text_bands(COLOUR_LEGEND, width)
    assert np.array_equal(grid[: header.shape[0]], header) and "(m)" in column_names("m")[1]
    first = text_bands(f"best 1: Rel^p 3.12 {LONG_ID}", width)  # the first row's label, wrapped
    top = header.shape[0] + legend.shape[0]
    assert np.array_equal(grid[top : top + first.shape[0]], first)
    assert first.shape[0] > label_band("x", width).shape[0]  # on more than one line
    assert not _ink_at_right_edge(first)


def test_training_panel_is_large_and_names_its_columns(tmp_path: Path) -> None:
    from pointdit.model.normalize import normalize_points
    from pointdit.train.config import load_config
    from pointdit.train.log import RunLog

    cfg = load_config(None, ["log.tensorboard=false"])
    log = RunLog(tmp_path, cfg)
    pts = _points(3, 32)
    norm = normalize_points(
        pts, torch.ones(3, 32, 32, dtype=torch.bool), torch.zeros(3, 32, 32, dtype=torch.bool)
    )
    path = log.picture(7, torch.rand(3, 3, 32, 32), norm, norm.points + 0.05)
    log.close()
    import cv2

    pic = cv2.imread(str(path))[..., ::-1]
    assert pic.shape[1] >= 4 * PANEL and pic.shape[0] >= 3 * PANEL  # not 4 x 32 px tiles
    names = column_names("normalised")
    assert names[0] == "input" and all("(normalised)" in name for name in names[1:])
    header = _header(names, pic.shape[1] // 4 + 1)[:, : pic.shape[1]]
    assert np.array_equal(pic[: header.shape[0]], header)  # the header is what the picture starts with
    for col in range(4):  # each column's name stays inside its column (wrapped, never cut)
        assert not _ink_at_right_edge(
            header[:, col * (pic.shape[1] // 4 + 1) : (col + 1) * (pic.shape[1] // 4 + 1) - 2]
        )


def test_depth_colour_bar_names_its_unit() -> None:
    from pointdit.predict import RELATIVE_DEPTH, colorbar_caption, depth_with_colorbar

    h, w = 120, 200
    depth = np.tile(np.linspace(1.0, 4.0, w), (h, 1))
    mask = np.ones((h, w), bool)
    pic = depth_with_colorbar(depth, mask)
    caption = text_bands(colorbar_caption(RELATIVE_DEPTH), pic.shape[1])
    assert "relative depth" in colorbar_caption(RELATIVE_DEPTH) and "depth in m:" in colorbar_caption("m")
    assert pic.shape[0] == h + caption.shape[0]
    assert np.array_equal(pic[: caption.shape[0]], caption) and (caption < 128).any()  # the caption is drawn
    assert not _ink_at_right_edge(caption)
    metric = depth_with_colorbar(depth, mask, unit="m")
    assert not np.array_equal(metric[:20], pic[:20])  # the unit is in the picture


def test_loss_axis_ticks_are_loss_values_placed_on_a_log_axis() -> None:
    lo, hi = math.log10(1.81), math.log10(5.12)
    ticks = curve_ticks(lo, hi, log_y=True)
    assert [v for v, _ in ticks] == [2.0, 3.0, 4.0, 5.0]  # loss values, not their log10
    for value, frac in ticks:
        assert 0 <= frac <= 1 and math.isclose(frac, (math.log10(value) - lo) / (hi - lo))
    wide = curve_ticks(math.log10(0.01), math.log10(50), log_y=True)
    assert [v for v, _ in wide] == [0.01, 0.1, 1.0, 10.0]
    assert curve_title("training loss", True) == "training loss (log scale)"
    assert [v for v, _ in curve_ticks(0.0, 2.0, log_y=False)] == [0.0, 1.0, 2.0]
    assert curve_title("x", False) == "x"


def test_report_loss_curve_is_not_labelled_log10(tmp_path: Path, monkeypatch) -> None:
    """The label says what the ticks are: the report no longer calls a loss axis 'log10'."""
    import pointdit.visualize as vis
    from pipelines.report import _loss_curve

    run = tmp_path / "run"
    run.mkdir()
    rows = [{"step": 10 * i, "loss": 4.0 - 0.1 * i, "samples_per_s": 1.0} for i in range(1, 21)]
    (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    titles: list[str] = []
    real = vis.plot_curve
    monkeypatch.setattr(
        vis, "plot_curve", lambda xs, ys, title, **k: titles.append(title) or real(xs, ys, title, **k)
    )
    _loss_curve(run, tmp_path / "curve.png")
    assert titles and "log10" not in curve_title(titles[0], True) and (tmp_path / "curve.png").exists()
