"""Tests for pointdit.evaluate.metrics: metrics match hand-computed values, BF1 follows Depth Pro's conventions, the entry
points check their inputs, and evaluate_sample composes alignment and formulas as MoGe does. Brute-force references
are independent numpy code."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pointdit.evaluate import metrics as M
from tests.fixtures.wall_scene import wall_scene


def test_depth_and_points_are_aligned_independently():
    """Depth metrics use their own alignment of the predicted z, not the z of the point-aligned map."""
    rng = np.random.default_rng(11)
    gt, mask = wall_scene(24, 40, rng, hole_frac=0.0)
    pred = gt.copy()
    pred[..., 2] = (gt[..., 2] - 0.5) / 2.0  # z is an exact affine map of the GT depth ...
    pred[..., :2] = rng.normal(size=pred[..., :2].shape)  # ... but x, y are garbage
    out = M.evaluate_sample(pred, gt, mask, compute_bf1=False)
    assert out["rel_d"] < 1e-12 and out["delta1_d"] == 1.0
    assert out["rel_p"] > 0.1 and "bf1" not in out


# ------------------------------------------------------------------------------------------ metrics


def test_perfect_and_affine_predictions_score_perfectly():
    rng = np.random.default_rng(12)
    gt, mask = wall_scene(64, 64, rng)
    for pred in (gt, (gt - np.array([0.2, 0.1, -0.4])) / 0.37):
        out = M.evaluate_sample(pred, gt, mask, compute_bf1=True)
        assert out["rel_p"] < 1e-9 and out["rel_d"] < 1e-9
        assert out["delta1_p"] == 1.0 and out["delta1_d"] == 1.0
        assert out["bf1"] == pytest.approx(1.0)


def test_point_metrics_hand_case():
    gt = np.array([[[0, 0, 1.0], [0, 0, 2.0]], [[0, 0, 4.0], [3.0, 4.0, 0]]])
    pred = np.array([[[0, 0, 1.0], [0, 0, 2.5]], [[0.3, 0.4, 4.0], [100.0, 0, 0]]])
    mask = np.array([[True, True], [True, False]])
    out = M.point_metrics(pred, gt, mask)
    # errors 0, 0.5, 0.5 relative to |q| = 1, 2, 4
    assert out["rel"] == pytest.approx((0 + 0.5 / (2 + 1e-6) + 0.5 / (4 + 1e-6)) / 3, rel=1e-12)
    # pixel 2 sits exactly on the boundary: err 0.5 = 0.25 * min(2, 2.5) -> fails (strict <)
    assert out["delta1"] == pytest.approx(2 / 3)
    # moving it slightly inside the threshold makes it pass
    pred[0, 1, 2] = 2.49
    assert M.point_metrics(pred, gt, mask)["delta1"] == 1.0
    # delta1 is a distance test against min(|q|, |p|): a shrunk prediction fails where the ratio test would not
    pred2 = np.array([[[0, 0, 0.78]]])
    assert M.point_metrics(pred2, np.array([[[0, 0, 1.0]]]), np.ones((1, 1), bool))["delta1"] == 0.0


def test_depth_metrics_hand_case_and_moge_quirks():
    gt = np.array([[1.0, 2.0], [4.0, 8.0]])
    pred = np.array([[1.0, 2.5], [4.99, -1.0]])
    mask = np.ones((2, 2), bool)
    out = M.depth_metrics(pred, gt, mask)
    assert out["rel"] == pytest.approx(
        (0 + 0.5 / (2 + 1e-6) + 0.99 / (4 + 1e-6) + 9.0 / (8 + 1e-6)) / 4, rel=1e-12
    )
    # 2.5 / 2 = 1.25 exactly fails (strict <), 4.99 / 4 passes, the negative depth passes (MoGe quirk)
    assert out["delta1"] == pytest.approx(3 / 4)
    pred[1, 1] = 0.0  # zero depth: g / d = inf fails
    assert M.depth_metrics(pred, gt, mask)["delta1"] == pytest.approx(2 / 4)
    pred[0, 1] = 1.6  # 2 / 1.6 = 1.25 exactly: the reciprocal side of the boundary also fails
    assert M.depth_metrics(pred, gt, mask)["delta1"] == pytest.approx(2 / 4)
    assert M.depth_metrics(pred, gt, np.array([[True, True], [True, False]]))["delta1"] == pytest.approx(
        2 / 3
    )


def test_torch_and_numpy_inputs_agree():
    rng = np.random.default_rng(13)
    gt, mask = wall_scene(32, 48, rng)
    pred = ((gt - 0.3) / 2.0 * (1 + 0.05 * rng.normal(size=gt.shape))).astype(np.float32)
    a = M.evaluate_sample(pred, gt.astype(np.float32), mask, compute_bf1=True)
    b = M.evaluate_sample(
        torch.from_numpy(pred), torch.from_numpy(gt.astype(np.float32)), torch.from_numpy(mask), True
    )
    assert a == b


def test_bad_inputs_raise_errors_naming_the_sample():
    gt = np.ones((8, 8, 3))
    mask = np.ones((8, 8), bool)
    with pytest.raises(ValueError, match="nyu/0007"):
        M.evaluate_sample(np.ones((8, 9, 3)), gt, mask, sample_id="nyu/0007")
    with pytest.raises(ValueError, match="no valid pixel.*nyu/0007"):
        M.evaluate_sample(gt, gt, np.zeros((8, 8), bool), sample_id="nyu/0007")
    with pytest.raises(TypeError, match="bool"):
        M.evaluate_sample(gt, gt, np.ones((8, 8)), sample_id="x")
    bad = gt.copy()
    bad[2, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite.*kitti/1"):
        M.evaluate_sample(bad, gt, mask, sample_id="kitti/1")
    with pytest.raises(ValueError, match="depth <= 0"):
        M.align_depth_affine(np.ones((8, 8)), -np.ones((8, 8)), mask)


def test_inputs_are_checked_once_and_exactly():
    """The finiteness check sums first (cheap) but never lets a non-finite value through, nor rejects finite values
    whose sum overflows; valid_values is x[mask]."""
    from pointdit.evaluate.metric_inputs import check_finite, valid_values

    huge = torch.full((4, 3), 1e308, dtype=torch.float64)  # finite, but the sum overflows to inf
    check_finite(huge, "pred points", "s")
    for bad in (math.inf, -math.inf, math.nan):
        x = torch.ones(5, 3, dtype=torch.float64)
        x[3, 1] = bad
        with pytest.raises(ValueError, match="non-finite.*sample s"):
            check_finite(x, "pred points", "s")
    rng = np.random.default_rng(17)
    x, mask = torch.tensor(rng.normal(size=(7, 9, 3))), torch.tensor(rng.random((7, 9)) > 0.4)
    (got,) = valid_values(mask, x)
    assert torch.equal(got, x[mask])


# ------------------------------------------------------------------------------------------ boundary F1


def _naive_bf1(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None) -> float:
    """Pixel-loop transcription of docs/metrics.md section 2 (Depth Pro SI-BF1) with the optional pair restriction."""
    h, w = gt.shape
    vp, vg = 1.0 / np.maximum(pred, 1e-6), 1.0 / np.maximum(gt, 1e-6)
    ts = np.linspace(1.05, 1.25, 10)
    # (pixel, neighbour) offsets: left = "this pixel nearer than its right neighbour", etc.
    dirs = [((0, 0), (0, 1)), ((0, 0), (1, 0)), ((0, 1), (0, 0)), ((1, 0), (0, 0))]
    total = 0.0
    for t in ts:
        rs, ps = [], []
        for (ai, aj), (bi, bj) in dirs:
            tp = n_p = n_g = 0
            for i in range(h - max(ai, bi)):
                for j in range(w - max(aj, bj)):
                    a, b = (i + ai, j + aj), (i + bi, j + bj)
                    if valid is not None and not (valid[a] and valid[b]):
                        continue
                    is_p, is_g = vp[a] / vp[b] > t, vg[a] / vg[b] > t
                    tp += is_p and is_g
                    n_p += is_p
                    n_g += is_g
            rs.append(tp / max(n_g, 1))
            ps.append(tp / max(n_p, 1))
        r, p = np.mean(rs), np.mean(ps)
        total += t * (0.0 if r + p == 0 else 2 * r * p / (r + p))
    return total / ts.sum()


def test_bf1_identical_maps_with_edges_in_all_directions_is_one():
    depth = np.full((12, 14), 4.0)
    depth[4:8, 5:10] = 1.0  # near box: edges facing all four directions, ratio 4 > every threshold
    assert M.boundary_f1(depth, depth) == pytest.approx(1.0)
    assert M.boundary_f1(depth * 3.7, depth) == pytest.approx(1.0)  # scale invariant


def test_bf1_no_edges_conventions():
    gt = np.full((12, 14), 4.0)
    gt[4:8, 5:10] = 1.0
    flat = np.full((12, 14), 2.0)
    assert M.boundary_f1(flat, gt) == 0.0  # prediction without edges
    assert M.boundary_f1(gt, flat) == 0.0  # ground truth without edges: 0 for any prediction ...
    assert M.boundary_f1(flat, flat) == 0.0  # ... even an identical one (Depth Pro: recall = precision = 0)
    # A single step has edges in one direction only; the other three directions score 0 in the averages.
    step = np.full((6, 8), 4.0)
    step[:, :4] = 1.0
    assert M.boundary_f1(step, step) == pytest.approx(0.25)


def test_bf1_matches_naive_loop_reference():
    rng = np.random.default_rng(14)
    for trial in range(6):
        gt = np.exp(rng.normal(size=(7, 9)) * 0.2) * 2.0
        pred = gt * np.exp(rng.normal(size=gt.shape) * 0.1 * trial)
        valid = rng.random(gt.shape) > 0.2
        assert M.boundary_f1(pred, gt) == pytest.approx(_naive_bf1(pred, gt, None), abs=1e-12)
        assert M.boundary_f1(pred, gt, valid) == pytest.approx(_naive_bf1(pred, gt, valid), abs=1e-12)
        assert M.boundary_f1(pred, gt, valid, restrict_to_valid=False) == pytest.approx(
            _naive_bf1(pred, gt, None), abs=1e-12
        )


def test_bf1_restrict_to_valid_ignores_holes():
    gt = np.full((12, 14), 4.0)
    gt[4:8, 5:10] = 1.0
    pred = gt.copy()
    valid = np.ones(gt.shape, bool)
    valid[0:2, :] = False
    gt_holes = gt.copy()
    gt_holes[~valid] = 0.0  # holes stored as 0 -> inverse depth 1e6 -> spurious GT edges in the reference
    assert M.boundary_f1(pred, gt_holes, valid) == pytest.approx(1.0)
    assert M.boundary_f1(pred, gt_holes, valid, restrict_to_valid=False) < 0.9


def test_evaluate_sample_bf1_is_on_the_affine_aligned_depth():
    rng = np.random.default_rng(15)
    gt, mask = wall_scene(40, 48, rng, hole_frac=0.0)
    pred = (gt - np.array([0.0, 0.0, 2.0])) / 0.5  # affine (not scale-only) transform of the GT
    out = M.evaluate_sample(pred, gt, mask, compute_bf1=True)
    assert out["bf1"] == pytest.approx(M.boundary_f1(gt[..., 2], gt[..., 2], mask))
    assert M.boundary_f1(pred[..., 2], gt[..., 2], mask) != pytest.approx(
        out["bf1"]
    )  # raw is not shift-invariant
