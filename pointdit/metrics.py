"""Evaluation metrics: MoGe's affine-invariant alignment and metrics, Depth Pro's scale-invariant boundary F1.

The protocol is written down in ``docs/metrics.md`` (sections 1 and 2); this module is its code form.

* Alignment is solved on MoGe's 64x64 masked-nearest subsample of the valid pixels (``masked_nearest_resize_index``)
  with MoGe's exhaustive "anchor" search: for every sample k the shift is forced to map prediction k onto ground
  truth k, the remaining 1-D weighted-L1 problem in the scale is solved exactly by a weighted median, and the
  anchor with the lowest objective wins. Points: one scale + xyz shift, weights 1/|q|. Depth: scale + shift,
  weights 1/g. Metrics are then computed on *all* valid full-resolution pixels.
* Doing that literally is an N x 3N sort (N <= 4096), ~2.5 s on 2 CPU cores. We get the same argmin in ~0.05 s by
  pruning: every anchor's objective is convex and piecewise linear in the scale, so its value and a subgradient at
  a grid of scales (computed for *all* anchors at once with one sort + prefix sums per grid scale) give a lower
  bound on its minimum; only anchors whose bound is not above the best objective found so far are solved exactly.
  A pruned anchor provably cannot beat the winner, so the result is MoGe's (up to float64-vs-float32 round-off in
  near ties between anchors).
* Boundary F1 follows Depth Pro's ``SI_boundary_F1`` (inverse-depth ratios of 4-neighbours, direction-averaged
  precision/recall, thresholds 1.05..1.25 weighted by t) on the affine-aligned depth. Depth Pro has no mask; where
  the ground truth has holes we count only neighbour pairs whose two pixels are valid (``restrict_to_valid``),
  a documented deviation, because holes fed as 0 become inverse depth 1e6 and spurious edges.

All functions accept numpy arrays or torch tensors ((H, W, 3) points, (H, W) depth, (H, W) bool masks) and return
python floats / numpy arrays. Computation runs in float64 on the input tensor's device (CPU for numpy).
"""

from __future__ import annotations

import math

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor

LOWRES_SIZE = (64, 64)  # MoGe solves every alignment on at most 64 x 64 samples
RATIO_EPS = 1e-7  # MoGe's clamp of x in the ratio y / x of the weighted-median primitive
DELTA1_DEPTH = 1.25
DELTA1_POINT = 0.25
REL_EPS = 1e-6
# utils3d's receptive-field tolerance unit (it works in float32)
_F32_EPS = float(np.finfo(np.float32).eps)
# elements per chunk of the exact anchor stage (bounds memory: ~8 MB per float64 temporary)
_CHUNK_ELEMENTS = 2**20
# below this many samples every anchor is solved exactly (N * N * D is tiny)
_EXACT_ALL_BELOW = 256
# incumbent objective / sum(w |q|_1) below this: optimal up to round-off (exact or float64-rounded prediction)
_NEGLIGIBLE_OBJECTIVE = 1e-10


def _where(sample_id: str | None) -> str:
    return f" (sample {sample_id})" if sample_id else ""


def _tensor(
    x: ArrayLike, name: str, sample_id: str | None, device: torch.device | None = None
) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    elif isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        raise TypeError(
            f"{name} must be a numpy array or torch tensor, got {type(x).__name__}{_where(sample_id)}"
        )
    if device is not None:
        t = t.to(device)
    return t


def _float(
    x: ArrayLike, name: str, sample_id: str | None, device: torch.device | None = None
) -> torch.Tensor:
    t = _tensor(x, name, sample_id, device)
    if not (t.is_floating_point() or t.dtype in (torch.int16, torch.int32, torch.int64, torch.uint8)):
        raise TypeError(f"{name} must be numeric, got dtype {t.dtype}{_where(sample_id)}")
    return t.to(torch.float64)


def _mask(x: ArrayLike, shape: tuple[int, int], sample_id: str | None, device: torch.device) -> torch.Tensor:
    m = _tensor(x, "mask", sample_id, device)
    if m.dtype != torch.bool:
        raise TypeError(f"mask must be bool, got dtype {m.dtype}{_where(sample_id)}")
    if tuple(m.shape) != shape:
        raise ValueError(f"mask has shape {tuple(m.shape)}, expected {shape}{_where(sample_id)}")
    if not bool(m.any()):
        raise ValueError(f"mask has no valid pixel{_where(sample_id)}")
    return m


def _check_points(pred: torch.Tensor, gt: torch.Tensor, sample_id: str | None) -> None:
    if gt.ndim != 3 or gt.shape[-1] != 3:
        raise ValueError(f"gt points must have shape (H, W, 3), got {tuple(gt.shape)}{_where(sample_id)}")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred points shape {tuple(pred.shape)} != gt points shape {tuple(gt.shape)}{_where(sample_id)}"
        )


def _check_depth(pred: torch.Tensor, gt: torch.Tensor, sample_id: str | None) -> None:
    if gt.ndim != 2:
        raise ValueError(f"gt depth must have shape (H, W), got {tuple(gt.shape)}{_where(sample_id)}")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred depth shape {tuple(pred.shape)} != gt depth shape {tuple(gt.shape)}{_where(sample_id)}"
        )


def _check_finite(x: torch.Tensor, name: str, sample_id: str | None) -> None:
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} has non-finite values inside the mask{_where(sample_id)}")


# ---------------------------------------------------------------------------------------------------------------
# 64 x 64 masked-nearest subsample (utils3d.torch.masked_nearest_resize, return_index=True)
# ---------------------------------------------------------------------------------------------------------------


def _lowres_index(
    mask: torch.Tensor, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(rows, cols, valid), each (h, w): the full-res pixel chosen for every low-res cell and whether it exists.

    Cell (i, j) has center ((j + 0.5) W / w, (i + 0.5) H / h). Its window is ceil(H / h) x ceil(W / w) pixels
    starting at round(center - (H / h, W / w) / 2) (round half to even, as torch.round). A pixel is a candidate
    if it is valid and its center (c + 0.5, r + 0.5) lies in the cell's receptive field
    (-f/2 + eps, f/2 + eps] around the cell center on both axes (eps = float32 eps * max(H, W); this restriction
    is in utils3d and only matters for non-integer ratios). The nearest candidate wins, ties go to the first in
    the window's raster order (torch.argmin). Out-of-image window pixels are invalid (utils3d pads with False).
    """
    height, width = mask.shape
    th, tw = size
    dev = mask.device
    fh, fw = height / th, width / tw
    kh, kw = math.ceil(fh), math.ceil(fw)
    eps = _F32_EPS * max(height, width)

    def axis(n_target: int, f: float, k: int, n_full: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        center = (torch.arange(n_target, dtype=torch.float64, device=dev) + 0.5) * f
        start = torch.round(center - f / 2).to(torch.long)
        idx = start[:, None] + torch.arange(k, device=dev)[None, :]  # (n_target, k)
        delta = idx.to(torch.float64) + 0.5 - center[:, None]
        ok = (idx >= 0) & (idx < n_full) & (delta > -f / 2 + eps) & (delta <= f / 2 + eps)
        return idx.clamp(0, n_full - 1), delta, ok

    rows, dy, ok_y = axis(th, fh, kh, height)  # (th, kh)
    cols, dx, ok_x = axis(tw, fw, kw, width)  # (tw, kw)
    # Window layout (th, tw, kh, kw) so that flattening the last two axes is the window's raster order.
    r = rows[:, None, :, None].expand(th, tw, kh, kw)
    c = cols[None, :, None, :].expand(th, tw, kh, kw)
    ok = ok_y[:, None, :, None] & ok_x[None, :, None, :] & mask[r, c]
    dist = dy[:, None, :, None].square() + dx[None, :, None, :].square()
    dist = torch.where(ok, dist, torch.inf).reshape(th, tw, kh * kw)
    best = dist.argmin(dim=-1)  # first minimum in raster order
    out_r = r.reshape(th, tw, kh * kw).gather(-1, best[..., None])[..., 0]
    out_c = c.reshape(th, tw, kh * kw).gather(-1, best[..., None])[..., 0]
    valid = ok.reshape(th, tw, kh * kw).any(dim=-1)
    return out_r, out_c, valid


def masked_nearest_resize_index(
    mask: ArrayLike, size: tuple[int, int] = LOWRES_SIZE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MoGe's low-res sample set: (rows, cols, valid) of shape ``size``; samples are ``x[rows, cols][valid]``."""
    m = _tensor(mask, "mask", None)
    if m.dtype != torch.bool or m.ndim != 2:
        raise ValueError(f"mask must be a 2-D bool array, got {tuple(m.shape)} {m.dtype}")
    r, c, v = _lowres_index(m, size)
    return r.cpu().numpy(), c.cpu().numpy(), v.cpu().numpy()


def _lowres_samples(
    mask: torch.Tensor, *maps: torch.Tensor, size: tuple[int, int] = LOWRES_SIZE
) -> tuple[torch.Tensor, ...]:
    r, c, v = _lowres_index(mask, size)
    rv, cv = r[v], c[v]  # low-res raster order, as x[lr_index][lr_mask]
    return tuple(m[rv, cv] for m in maps)


# ---------------------------------------------------------------------------------------------------------------
# 1-D weighted L1 (MoGe alignment.align with trunc=None) and the anchor search
# ---------------------------------------------------------------------------------------------------------------


def weighted_l1_scale(
    x: torch.Tensor, y: torch.Tensor, w: torch.Tensor, eps: float = RATIO_EPS
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Solve min_a sum_i w_i |a x_i - y_i| over the last axis, batched over the leading ones.

    After flipping signs so x_i >= 0 each term is w_i x_i |a - y_i / x_i|, so the optimum is the weighted median of
    the ratios with weights w_i x_i: the first sorted ratio where 2 * cumulative weight - total >= 0.
    Returns (a, loss at a, index of the term whose ratio is a).

    The loss includes terms with x_i = 0 (they add w_i |y_i| whatever a is). MoGe's ``align`` evaluates its loss
    after the sign flip, which zeroes those terms; that only changes which anchor wins when some predicted
    coordinate coincides exactly with the anchor's, and we compare anchors by the true objective instead.
    """
    x, y, w = torch.broadcast_tensors(x, y, w)
    sign = torch.sign(x)
    xs, ys = x * sign, y * sign
    ratio, order = (ys / xs.clamp_min(eps)).sort(dim=-1)
    wx = torch.gather(xs * w, -1, order)
    derivative = 2 * wx.cumsum(dim=-1) - wx.sum(dim=-1, keepdim=True)
    pos = torch.searchsorted(derivative, torch.zeros_like(derivative[..., :1]), side="left")
    pos = pos.clamp_max(derivative.shape[-1] - 1)
    a = ratio.gather(-1, pos)[..., 0]
    index = order.gather(-1, pos)[..., 0]
    loss = (w * (a[..., None] * x - y).abs()).sum(dim=-1)
    return a, loss, index


def weighted_median(values: ArrayLike, weights: ArrayLike) -> float:
    """Lower weighted median: the first sorted value whose cumulative weight reaches half the total."""
    v = _float(values, "values", None).reshape(-1)
    wt = _float(weights, "weights", None).reshape(-1)
    a, _, _ = weighted_l1_scale(torch.ones_like(v), v, wt)
    return float(a)


def _exact_anchors(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, anchors: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact per-anchor solve for the given anchor indices: (loss (K,), index into the flattened N*D terms (K,))."""
    n, d = p.shape
    wf = w[:, None].expand(n, d).reshape(-1)
    chunk = max(1, _CHUNK_ELEMENTS // (n * d))
    losses, indices = [], []
    for ak in anchors.split(chunk):
        x = (p[None] - p[ak, None]).reshape(len(ak), n * d)
        y = (q[None] - q[ak, None]).reshape(len(ak), n * d)
        _, loss, idx = weighted_l1_scale(x, y, wf)
        losses.append(loss)
        indices.append(idx)
    return torch.cat(losses), torch.cat(indices)


def _objective_at_scales(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, scales: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """E_k(s) = sum_{i,c} w_i |u_ic - u_kc| with u = s p - q, and a subgradient dE_k/ds, for all anchors k.

    One sort of u per (scale, coordinate) plus prefix sums of w, w u, w p gives all N anchors in O(N log N).
    Tied terms are split arbitrarily between "below" and "above": they add 0 to E and +-w|x| to the derivative,
    both ends of that term's subdifferential, so the result is always a valid subgradient.
    Returns E (G, N) and g (G, N).
    """
    n, d = p.shape
    u = scales[:, None, None] * p[None] - q[None]  # (G, N, D)
    u = u.permute(0, 2, 1)  # (G, D, N)
    u_s, order = u.sort(dim=-1)
    w_s = w[order]
    p_s = torch.gather(p.T[None].expand_as(u), -1, order)
    wu, wp = w_s * u_s, w_s * p_s
    cw, cwu, cwp = w_s.cumsum(-1), wu.cumsum(-1), wp.cumsum(-1)
    tw, twu, twp = cw[..., -1:], cwu[..., -1:], cwp[..., -1:]
    cw_b, cwu_b, cwp_b = cw - w_s, cwu - wu, cwp - wp  # strictly below the anchor in sorted order
    e_s = (u_s * cw_b - cwu_b) + ((twu - cwu) - u_s * (tw - cw))
    g_s = ((twp - cwp) - p_s * (tw - cw)) - (cwp_b - p_s * cw_b)
    e = torch.empty_like(e_s).scatter_(-1, order, e_s).sum(dim=1)
    g = torch.empty_like(g_s).scatter_(-1, order, g_s).sum(dim=1)
    return e, g


def _lower_bounds(scales: torch.Tensor, e: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Lower bound of min_s E_k(s) per anchor from values and subgradients at sorted scales (convexity)."""
    a, b = scales[:-1, None], scales[1:, None]
    fa, fb, ga, gb = e[:-1], e[1:], g[:-1], g[1:]
    denom = torch.where(ga - gb < 0, ga - gb, -1.0)
    sx = ((fb - fa + ga * a - gb * b) / denom).clamp(min=a, max=b)
    cross = torch.maximum(fa + ga * (sx - a), fb + gb * (sx - b))
    inside = torch.where(ga >= 0, fa, torch.where(gb <= 0, fb, cross))
    left = torch.where(g[0] <= 0, e[0], 0.0)  # s below the grid
    right = torch.where(g[-1] >= 0, e[-1], 0.0)  # s above the grid
    lb = torch.minimum(inside.min(dim=0).values, torch.minimum(left, right))
    return lb.clamp_min(0.0)


def _coarse_grid(s0: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """First-round scales: every sign and magnitude coarsely, finer toward the incumbent scale s0."""
    near = np.geomspace(1e-4, 0.5, 10)
    far = np.concatenate(
        [np.geomspace(1.5, 100.0, 5), 1.0 / np.geomspace(2.0, 100.0, 4), -np.geomspace(0.01, 100.0, 5)]
    )
    f = np.unique(np.concatenate([[0.0, 1.0], 1 - near, 1 + near, far]))
    return torch.sort(torch.as_tensor(f * s0, dtype=dtype, device=device)).values


def _zoom_grid(s0: float, lo: float, hi: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Scales inside [lo, hi] (which holds every surviving anchor's minimiser): uniform plus geometric around s0."""
    r = max(hi - s0, s0 - lo)
    offsets = np.geomspace(max(r, 1e-300) * 1e-5, r, 10) if r > 0 else np.zeros(1)
    pts = np.concatenate([np.linspace(lo, hi, 17), s0 + offsets, s0 - offsets, [s0]])
    pts = np.unique(np.clip(pts, lo, hi))
    return torch.as_tensor(pts, dtype=dtype, device=device)


def _brackets(scales: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per anchor, an interval [lo, hi] of the grid that contains its minimiser (-inf / inf when off the grid).

    For a convex function the minimiser lies between the last grid scale with subgradient <= 0 and the first one
    with subgradient >= 0.
    """
    n_grid = len(scales)
    idx = torch.arange(n_grid, device=g.device)[:, None]
    last_nonpos = torch.where(g <= 0, idx, -1).max(dim=0).values  # (N,)
    first_nonneg = torch.where(g >= 0, idx, n_grid).min(dim=0).values
    inf = torch.tensor(torch.inf, dtype=scales.dtype, device=scales.device)
    lo = torch.where(last_nonpos >= 0, scales[last_nonpos.clamp_min(0)], -inf)
    hi = torch.where(first_nonneg < n_grid, scales[first_nonneg.clamp_max(n_grid - 1)], inf)
    # Round-off can make g non-monotone by an ulp; never return an empty interval.
    return torch.minimum(lo, hi), torch.maximum(lo, hi)


def _anchor_search(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, zero_denominator: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """MoGe's anchor search: argmin over anchors k of min_s sum_i w_i ||s (p_i - p_k) - (q_i - q_k)||_1.

    p, q: (N, D) low-res samples, w: (N,) positive weights. Returns (scale, shift (D,)) with the scale recomputed
    from the winning pair of terms and shift = q_k - scale p_k, as MoGe does.
    """
    n = p.shape[0]
    dev = p.device
    if n < _EXACT_ALL_BELOW:
        loss, idx = _exact_anchors(p, q, w, torch.arange(n, device=dev))
        best = int(loss.argmin())
        anchor, term = best, int(idx[best])
    else:
        anchor, term = _pruned_anchor_search(p, q, w, zero_denominator)
    scale = _pair_scale(p, q, anchor, term, zero_denominator)
    shift = q[anchor] - scale * p[anchor]
    return torch.tensor(scale, dtype=p.dtype), shift


def _pruned_anchor_search(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, zero_denominator: float
) -> tuple[int, int]:
    """Exact argmin of the anchor search without solving every anchor: (anchor, winning term index)."""
    n, _ = p.shape
    dev = p.device
    # 1) A strong incumbent: a few exactly solved anchors, then the best anchors at the incumbent's scale.
    cand = torch.unique(torch.linspace(0, n - 1, 16, device=dev).round().long())
    loss, idx = _exact_anchors(p, q, w, cand)
    j = int(loss.argmin())
    anchor, term, best = int(cand[j]), int(idx[j]), float(loss[j])
    s0 = _pair_scale(p, q, anchor, term, zero_denominator)
    e, _ = _objective_at_scales(p, q, w, torch.tensor([s0], dtype=p.dtype, device=dev))
    cand = e[0].topk(min(16, n), largest=False).indices
    loss, idx = _exact_anchors(p, q, w, cand)
    j = int(loss.argmin())
    if float(loss[j]) < best:
        anchor, term, best = int(cand[j]), int(idx[j]), float(loss[j])
    if best <= _NEGLIGIBLE_OBJECTIVE * float((w[:, None] * q.abs()).sum()):
        # The incumbent's mean relative residual is below 1e-10: every anchor is optimal up to round-off (an exact
        # or float64-rounded prediction), where separating anchors would mean solving all of them for nothing.
        return anchor, term
    s0 = _pair_scale(p, q, anchor, term, zero_denominator)
    if s0 == 0.0 or not math.isfinite(s0):
        survivors = torch.arange(n, device=dev)
    else:
        # 2) Prune with convexity lower bounds, zooming the grid onto the survivors' minimisers.
        tol = 1e-9 * best + 1e-13 * float(w.sum()) * float(q.abs().max())
        survivors = torch.arange(n, device=dev)
        grid = _coarse_grid(s0, p.dtype, dev)
        width = math.inf
        for _ in range(8):
            e, g = _objective_at_scales(p, q, w, grid)
            e, g = e[:, survivors], g[:, survivors]
            upper = min(best, float(e.min()))
            keep = _lower_bounds(grid, e, g) <= upper + tol
            survivors, e, g = survivors[keep], e[:, keep], g[:, keep]
            if len(survivors) <= 32:
                break
            lo, hi = _brackets(grid, g)
            lo, hi = float(lo.min()), float(hi.max())
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo > 0.5 * width:
                break
            if hi - lo <= 1e-12 * abs(s0):
                # Every survivor's minimiser is pinned to 1e-12 relative, so E at the grid is its minimum to within
                # (sum_i w_i |x_i|) * 1e-12 |s0|, about 1e-12 of the sum of weights: the survivors are ties (e.g. a
                # float32-rounded exact prediction). Take the first of the best instead of solving them all.
                survivors = survivors[e.min(dim=0).values.argmin()].reshape(1)
                break
            width = hi - lo
            grid = _zoom_grid(s0, lo, hi, p.dtype, dev)
    # 3) Solve the survivors exactly; a pruned anchor's minimum exceeds the incumbent objective.
    loss, idx = _exact_anchors(p, q, w, survivors)
    j = int(loss.argmin())
    if float(loss[j]) <= best:
        anchor, term = int(survivors[j]), int(idx[j])
    return anchor, term


def _pair_scale(p: torch.Tensor, q: torch.Tensor, anchor: int, term: int, zero_denominator: float) -> float:
    """MoGe recomputes the scale from the anchor and the median term of the same coordinate."""
    d = p.shape[1]
    i, c = divmod(term, d)
    src = float(p[i, c] - p[anchor, c])
    tgt = float(q[i, c] - q[anchor, c])
    return tgt / (src if float(p[i, c]) != float(p[anchor, c]) else zero_denominator)


# ---------------------------------------------------------------------------------------------------------------
# Public alignment API
# ---------------------------------------------------------------------------------------------------------------


def align_points_affine(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> tuple[float, np.ndarray]:
    """One scale s and an xyz shift t minimising sum w_i ||s p_i + t - q_i||_1, w = 1/||q||, on the 64x64 set.

    The aligned prediction is ``s * pred + t``.
    """
    q_full = _float(gt, "gt points", sample_id)
    p_full = _float(pred, "pred points", sample_id, q_full.device)
    _check_points(p_full, q_full, sample_id)
    m = _mask(mask, tuple(q_full.shape[:2]), sample_id, q_full.device)
    p, q = _lowres_samples(m, p_full, q_full)
    _check_finite(q, "gt points", sample_id)
    _check_finite(p, "pred points", sample_id)
    norm = q.norm(dim=-1)
    if not bool((norm > 0).all()):
        raise ValueError(f"gt points at the camera centre (|q| = 0) inside the mask{_where(sample_id)}")
    scale, shift = _anchor_search(p, q, 1.0 / norm, zero_denominator=1.0)
    return float(scale), shift.cpu().numpy()


def align_depth_affine(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> tuple[float, float]:
    """Scale a and shift b minimising sum w_i |a d_i + b - g_i|, w = 1/g, on the 64x64 set (exact L1 optimum)."""
    g_full = _float(gt, "gt depth", sample_id)
    d_full = _float(pred, "pred depth", sample_id, g_full.device)
    _check_depth(d_full, g_full, sample_id)
    m = _mask(mask, tuple(g_full.shape), sample_id, g_full.device)
    d, g = _lowres_samples(m, d_full, g_full)
    _check_finite(g, "gt depth", sample_id)
    _check_finite(d, "pred depth", sample_id)
    if not bool((g > 0).all()):
        raise ValueError(f"gt depth <= 0 inside the mask{_where(sample_id)}")
    scale, shift = _anchor_search(d[:, None], g[:, None], 1.0 / g, zero_denominator=1e-7)
    return float(scale), float(shift[0])


# ---------------------------------------------------------------------------------------------------------------
# Metrics (per image, on all valid full-resolution pixels; fractions, tables multiply by 100)
# ---------------------------------------------------------------------------------------------------------------


def point_metrics(
    aligned_pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> dict[str, float]:
    """Rel^p = mean ||p - q|| / (||q|| + 1e-6); delta1^p = fraction with ||p - q|| < 0.25 min(||q||, ||p||)."""
    q = _float(gt, "gt points", sample_id)
    p = _float(aligned_pred, "pred points", sample_id, q.device)
    _check_points(p, q, sample_id)
    m = _mask(mask, tuple(q.shape[:2]), sample_id, q.device)
    p, q = p[m], q[m]
    _check_finite(q, "gt points", sample_id)
    _check_finite(p, "pred points", sample_id)
    dist_gt, dist_pred, err = q.norm(dim=-1), p.norm(dim=-1), (p - q).norm(dim=-1)
    rel = (err / (dist_gt + REL_EPS)).mean()
    delta1 = (err < DELTA1_POINT * torch.minimum(dist_gt, dist_pred)).double().mean()
    return {"rel": float(rel), "delta1": float(delta1)}


def depth_metrics(
    aligned_pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None = None
) -> dict[str, float]:
    """Rel^d = mean |d - g| / (g + 1e-6); delta1^d = fraction with max(g/d, d/g) < 1.25.

    MoGe quirk kept on purpose: a negative aligned depth passes delta1 (both ratios negative), d = 0 fails.
    """
    g = _float(gt, "gt depth", sample_id)
    d = _float(aligned_pred, "pred depth", sample_id, g.device)
    _check_depth(d, g, sample_id)
    m = _mask(mask, tuple(g.shape), sample_id, g.device)
    d, g = d[m], g[m]
    _check_finite(g, "gt depth", sample_id)
    _check_finite(d, "pred depth", sample_id)
    if not bool((g > 0).all()):
        raise ValueError(f"gt depth <= 0 inside the mask{_where(sample_id)}")
    rel = ((d - g).abs() / (g + REL_EPS)).mean()
    delta1 = (torch.maximum(g / d, d / g) < DELTA1_DEPTH).double().mean()
    return {"rel": float(rel), "delta1": float(delta1)}


# ---------------------------------------------------------------------------------------------------------------
# Depth Pro scale-invariant boundary F1
# ---------------------------------------------------------------------------------------------------------------

BF1_THRESHOLDS = np.linspace(1.05, 1.25, 10)
BF1_WEIGHTS = BF1_THRESHOLDS / BF1_THRESHOLDS.sum()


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
    gt = _tensor(gt_depth, "gt depth", sample_id)
    pr = _tensor(pred_depth, "pred depth", sample_id, gt.device)
    _check_depth(pr, gt, sample_id)
    t = torch.as_tensor(BF1_THRESHOLDS, dtype=torch.float64, device=gt.device)
    vp, vg = _inverse_depth(pr), _inverse_depth(gt)
    lp, lg = _edge_levels(vp, t), _edge_levels(vg, t)
    if valid is not None and restrict_to_valid:
        m = _tensor(valid, "valid", sample_id, gt.device)
        if m.dtype != torch.bool or tuple(m.shape) != tuple(gt.shape):
            raise ValueError(f"valid must be a bool map of shape {tuple(gt.shape)}{_where(sample_id)}")
        h_ok, v_ok = m[:, 1:] & m[:, :-1], m[1:, :] & m[:-1, :]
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
# Per-image convenience for the evaluator
# ---------------------------------------------------------------------------------------------------------------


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
    Returns rel_p, delta1_p, rel_d, delta1_d (fractions) and bf1 when ``compute_bf1``.
    """
    q = _float(gt_points, "gt points", sample_id)
    p = _float(pred_points, "pred points", sample_id, q.device)
    _check_points(p, q, sample_id)
    m = _mask(mask, tuple(q.shape[:2]), sample_id, q.device)
    _check_finite(p[m], "pred points", sample_id)
    s, t = align_points_affine(p, q, m, sample_id)
    pm = point_metrics(s * p + torch.as_tensor(t, dtype=p.dtype, device=p.device), q, m, sample_id)
    a, b = align_depth_affine(p[..., 2], q[..., 2], m, sample_id)
    depth = a * p[..., 2] + b
    dm = depth_metrics(depth, q[..., 2], m, sample_id)
    out = {"rel_p": pm["rel"], "delta1_p": pm["delta1"], "rel_d": dm["rel"], "delta1_d": dm["delta1"]}
    if compute_bf1:
        out["bf1"] = boundary_f1(
            depth, q[..., 2], m, restrict_to_valid=bf1_restrict_to_valid, sample_id=sample_id
        )
    return out
