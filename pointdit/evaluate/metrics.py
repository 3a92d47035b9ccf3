"""Per-image metrics: MoGe's Rel / delta1 for points and depth, Depth Pro's scale-invariant boundary F1.

The protocol is written down in docs/metrics.md (sections 1.6 and 2); this module is its code form, MoGe-style:
the formulas are short pure functions of the valid pixels' values (float64 tensors, already checked), and the
entry points (``point_metrics``, ``depth_metrics``, ``boundary_f1``, ``evaluate_sample``) check their inputs once
and call them. The alignment (MoGe's 64 x 64 sample set and exact anchor search) lives in ``pointdit.evaluate.alignment``;
its public names are re-exported here.

* Boundary F1 follows Depth Pro's ``SI_boundary_F1`` (inverse-depth ratios of 4-neighbours, direction-averaged
  precision/recall, thresholds 1.05..1.25 weighted by t) on the affine-aligned depth. Depth Pro has no mask; where
  the ground truth has holes we count only neighbour pairs whose two pixels are valid (``restrict_to_valid``),
  a documented deviation, because holes fed as 0 become inverse depth 1e6 and spurious edges.

Entry points accept numpy arrays or torch tensors ((H, W, 3) points, (H, W) depth, (H, W) bool masks) and return
python floats. Computation runs in float64 on the ground truth's device (CPU for numpy), alignment included.
"""

from __future__ import annotations

import numpy as np
import torch

from pointdit.evaluate.alignment import (
    LOWRES_SIZE,
    RATIO_EPS,
    align_depth,
    align_depth_affine,
    align_points,
    align_points_affine,
    lowres_samples,
    masked_nearest_resize_index,
    weighted_l1_scale,
    weighted_median,
)
from pointdit.evaluate.metric_inputs import (
    ArrayLike,
    as_float64,
    as_mask,
    as_tensor,
    check_depth,
    check_finite,
    check_points,
    check_positive_depth,
    checked_depth_pair,
    checked_point_pair,
    valid_values,
    where,
)

__all__ = [
    "BF1_THRESHOLDS",
    "BF1_WEIGHTS",
    "DELTA1_DEPTH",
    "DELTA1_POINT",
    "LOWRES_SIZE",
    "RATIO_EPS",
    "REL_EPS",
    "align_depth_affine",
    "align_points_affine",
    "boundary_f1",
    "delta1_depth",
    "delta1_points",
    "depth_metrics",
    "evaluate_sample",
    "masked_nearest_resize_index",
    "point_metrics",
    "rel_depth",
    "rel_points",
    "si_boundary_f1",
    "weighted_l1_scale",
    "weighted_median",
]

DELTA1_DEPTH = 1.25
DELTA1_POINT = 0.25
REL_EPS = 1e-6
BF1_THRESHOLDS = np.linspace(1.05, 1.25, 10)
BF1_WEIGHTS = BF1_THRESHOLDS / BF1_THRESHOLDS.sum()


# ---------------------------------------------------------------------------------------------------------------
# The formulas (valid pixels only: p, q (n, 3); d, g (n,); fractions, tables multiply by 100)
# ---------------------------------------------------------------------------------------------------------------


def rel_points(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Rel^p = mean ||p - q|| / (||q|| + 1e-6): the Euclidean error relative to the true distance to the camera."""
    return ((p - q).norm(dim=-1) / (q.norm(dim=-1) + REL_EPS)).mean()


def delta1_points(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """delta1^p = fraction with ||p - q|| < 0.25 min(||q||, ||p||) (a distance test, not a ratio test)."""
    return (
        ((p - q).norm(dim=-1) < DELTA1_POINT * torch.minimum(q.norm(dim=-1), p.norm(dim=-1))).double().mean()
    )


def rel_depth(d: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Rel^d = mean |d - g| / (g + 1e-6)."""
    return ((d - g).abs() / (g + REL_EPS)).mean()


def delta1_depth(d: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """delta1^d = fraction with max(g/d, d/g) < 1.25; MoGe's quirk kept: a negative d passes, d = 0 fails."""
    return (torch.maximum(g / d, d / g) < DELTA1_DEPTH).double().mean()


def _inverse_depth(depth: torch.Tensor) -> torch.Tensor:
    """1 / max(depth, 1e-6) in the map's own float dtype (Depth Pro's invert_depth; ints become float64)."""
    x = depth if depth.is_floating_point() else depth.to(torch.float64)
    return 1.0 / x.clamp_min(1e-6)


def _edge_levels(v: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per 4-neighbour pair and direction, how many thresholds t_k the pair exceeds (edge at t_k iff level > k).

    Depth Pro's four foreground maps on inverse depth v ("this pixel nearer than its neighbour by more than t"):
    left v[:, j] / v[:, j+1], top v[i] / v[i+1], right v[:, j+1] / v[:, j], bottom v[i+1] / v[i]. Ratios are taken
    in the map's dtype and compared in float64, like numpy does against float64 thresholds. NaN is never an edge.
    """
    ratios = (v[:, :-1] / v[:, 1:], v[:-1, :] / v[1:, :], v[:, 1:] / v[:, :-1], v[1:, :] / v[:-1, :])
    out = []
    for r in ratios:
        r = r.to(torch.float64)
        level = torch.searchsorted(t, r.contiguous(), side="left")  # number of t_k < r
        out.append(torch.where(torch.isnan(r), 0, level))
    return tuple(out)


def _counts_above(level: torch.Tensor, n: int) -> torch.Tensor:
    """(n,) number of entries with level > k for k = 0..n-1."""
    hist = torch.bincount(level.reshape(-1), minlength=n + 1)
    return hist.flip(0).cumsum(0).flip(0)[1:].to(torch.float64)


def si_boundary_f1(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None) -> float:
    """Depth Pro's SI boundary F1 of two (H, W) depth maps; ``valid``: count only pairs of two valid pixels."""
    t = torch.as_tensor(BF1_THRESHOLDS, dtype=torch.float64, device=gt.device)
    lp, lg = _edge_levels(_inverse_depth(pred), t), _edge_levels(_inverse_depth(gt), t)
    if valid is not None:
        h_ok, v_ok = valid[:, 1:] & valid[:, :-1], valid[1:, :] & valid[:-1, :]
        pair_ok = (h_ok, v_ok, h_ok, v_ok)
        lp = tuple(torch.where(ok, x, 0) for x, ok in zip(lp, pair_ok))
        lg = tuple(torch.where(ok, x, 0) for x, ok in zip(lg, pair_ok))
    n = len(t)
    recall = torch.zeros(n, dtype=torch.float64, device=gt.device)
    precision = torch.zeros_like(recall)
    for p_dir, g_dir in zip(lp, lg):
        tp = _counts_above(torch.minimum(p_dir, g_dir), n)  # an edge in both maps at t_k
        recall += tp / _counts_above(g_dir, n).clamp_min(1)
        precision += tp / _counts_above(p_dir, n).clamp_min(1)
    recall, precision = recall / 4, precision / 4
    denom = recall + precision
    f1 = torch.where(denom > 0, 2 * recall * precision / torch.where(denom > 0, denom, 1.0), 0.0)
    return float((f1.cpu().numpy() * BF1_WEIGHTS).sum())


# ---------------------------------------------------------------------------------------------------------------
# Entry points (check once, then the formulas)
# ---------------------------------------------------------------------------------------------------------------


def point_metrics(
    aligned_pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> dict[str, float]:
    """Rel^p and delta1^p of an aligned point map on every valid pixel."""
    p, q = checked_point_pair(aligned_pred, gt, mask, sample_id, valid_values)
    return {"rel": float(rel_points(p, q)), "delta1": float(delta1_points(p, q))}


def depth_metrics(
    aligned_pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> dict[str, float]:
    """Rel^d and delta1^d of an aligned depth map on every valid pixel (MoGe's delta1 quirk kept on purpose)."""
    d, g = checked_depth_pair(aligned_pred, gt, mask, sample_id, valid_values)
    return {"rel": float(rel_depth(d, g)), "delta1": float(delta1_depth(d, g))}


def boundary_f1(
    pred_depth: ArrayLike,
    gt_depth: ArrayLike,
    valid: ArrayLike | None = None,
    restrict_to_valid: bool = True,
    sample_id: str | None = None,
) -> float:
    """Depth Pro's SI boundary F1 of (affine-aligned) predicted depth against dense ground-truth depth.

    Per threshold t in linspace(1.05, 1.25, 10): four directional edge maps over 4-neighbour pairs of inverse depth
    1/max(depth, 1e-6); per direction recall = |P&G| / max(|G|, 1), precision = |P&G| / max(|P|, 1); recall and
    precision are the means over the 4 directions; F1_t = 2pr/(p+r), 0 when p + r = 0. Result: sum_t t F1_t / sum t.

    Degenerate cases follow Depth Pro, not intuition: a ground truth without edges gives 0 for any prediction
    (identical flat maps included), and identical maps score 1 only if every direction has edges at every
    threshold (a direction without GT edges contributes recall = precision = 0 to the averages).

    ``valid`` + ``restrict_to_valid=True`` (our documented deviation for GT with holes): only pairs whose two pixels
    are valid count, in both maps. ``restrict_to_valid=False`` or ``valid=None``: Depth Pro's reference on the full
    arrays (no mask; only meaningful for dense GT).
    """
    gt = as_tensor(gt_depth, "gt depth", sample_id)
    pr = as_tensor(pred_depth, "pred depth", sample_id, gt.device)
    check_depth(pr, gt, sample_id)
    m = None
    if valid is not None and restrict_to_valid:
        m = as_tensor(valid, "valid", sample_id, gt.device)
        if m.dtype != torch.bool or tuple(m.shape) != tuple(gt.shape):
            raise ValueError(f"valid must be a bool map of shape {tuple(gt.shape)}{where(sample_id)}")
    return si_boundary_f1(pr, gt, m)


def evaluate_sample(
    pred_points: ArrayLike,
    gt_points: ArrayLike,
    mask: ArrayLike,
    compute_bf1: bool = False,
    *,
    bf1_restrict_to_valid: bool = True,
    sample_id: str | None = None,
) -> dict[str, float]:
    """All per-image metrics of an affine-invariant point-map prediction, as MoGe evaluates such a model.

    Points are aligned with scale + xyz shift; depth (z of the predicted points) is aligned separately with its
    own scale + shift against GT depth = z of the GT points. BF1 (optional) is computed on the aligned depth.
    Returns rel_p, delta1_p, rel_d, delta1_d (fractions) and bf1 when ``compute_bf1``. Inputs are checked here once;
    everything after runs on the ground truth's device.
    """
    q = as_float64(gt_points, "gt points", sample_id)
    p = as_float64(pred_points, "pred points", sample_id, q.device)
    check_points(p, q, sample_id)
    m = as_mask(mask, q.shape[:2], sample_id, q.device)
    pv, qv = valid_values(m, p, q)
    check_finite(pv, "pred points", sample_id)
    check_finite(qv, "gt points", sample_id)
    check_positive_depth(qv[:, 2], sample_id)  # also keeps every |q| > 0 for the weights 1 / |q|
    p_lr, q_lr = lowres_samples(m, p, q)
    s, t = align_points(p_lr, q_lr)
    a, b = align_depth(p_lr[:, 2], q_lr[:, 2])
    pa, da = s * pv + t, a * pv[:, 2] + b
    scores = (rel_points(pa, qv), delta1_points(pa, qv), rel_depth(da, qv[:, 2]), delta1_depth(da, qv[:, 2]))
    out = dict(zip(("rel_p", "delta1_p", "rel_d", "delta1_d"), torch.stack(scores).tolist()))  # one read
    if compute_bf1:
        depth = a * p[..., 2] + b
        out["bf1"] = si_boundary_f1(depth, q[..., 2], m if bf1_restrict_to_valid else None)
    return out
