"""MoGe's anchor search, exact and at a small multiple of the metric formulas' cost.

Problem (docs/metrics.md 1.4-1.5): N samples p_i, q_i in R^D (D = 3 points, D = 1 depth), weights w_i > 0. Anchor k
forces the shift to map p_k onto q_k, leaving the convex, piecewise-linear objective in the scale

    f_k(s) = sum_i w_i |s (p_i - p_k) - (q_i - q_k)|_1 ,

minimised exactly by a weighted median (``weighted_l1_scale``); the anchor with the lowest minimum wins. Solving
every anchor is an N x DN argsort (N <= 4096). The same argmin comes from far less work:

1. Incumbent: 8 anchors spread over the samples, solved exactly.
2. Bounds for all anchors at once: at any scale s, one argsort of u = s p - q per coordinate plus prefix sums give
   f_k(s) and a subgradient for every k (``objective_at_scales``). Convexity turns values and subgradients at a
   sorted set of scales into a lower bound of each anchor's minimum (``lower_bounds``). An anchor whose bound
   exceeds the best objective seen (solved, or any f_k(s) evaluated) cannot win and is dropped.
3. The scales: a wide grid around the incumbent (in units of the spread of its ratios), then rounds of 1-D
   cutting planes: the next scales are quantiles of the points where the surviving anchors' bounds are lowest,
   which is where evaluating tightens them most (Kelley's method, shared by all anchors).
4. The survivors are solved exactly in increasing order of their bound, stopping when the next bound exceeds the
   best solution; the winner is the lowest-index anchor of minimal loss, as ``argmin`` over all anchors picks it.

Because dropped anchors are provably beaten (by more than a round-off tolerance) and the survivors' losses come
from the same routine as the exhaustive search, the winner, its weighted-median term and hence the scale and shift
are the exhaustive search's, bit for bit. One shortcut trades this for anchors tied to round-off: an incumbent
objective below 1e-10 of sum(w |q|) (an exact prediction, where every anchor is optimal) is returned as is.
Exact ties are otherwise broken as argmin does (lowest anchor index); ties inside a weighted median (equal ratios)
give the same scale whichever tied term is picked, except in the flat case of a constant prediction, where the
scale is arbitrary and the aligned map the same.

Everything runs in torch on the samples' device; only the sorts go through numpy on CPU (its SIMD argsort is
about 5x torch's on CPU), and on an accelerator ``torch.argsort`` sorts on the device.
"""

from __future__ import annotations

import math

import numpy as np
import torch

RATIO_EPS = 1e-7  # MoGe's clamp of x in the ratio y / x of the weighted-median primitive
# False forces torch.argsort on CPU too: the accelerator's code path, for tests
NUMPY_SORT_ON_CPU = True
# elements per chunk of the exact anchor stage (bounds memory: ~8 MB per float64 temporary)
_CHUNK_ELEMENTS = 2**20
# below this many samples every anchor is solved exactly (N * N * D is tiny)
EXACT_ALL_BELOW = 256
# incumbent objective / sum(w |q|_1) below this: optimal up to round-off (exact or float64-rounded prediction)
_NEGLIGIBLE_OBJECTIVE = 1e-10
# bound rounds stop once the survivors' exact solves would sort this many terms (about the cost of one more round)
_EXACT_ELEMENTS = 2**17
# anchors solved exactly for the incumbent (spread over the samples)
_INCUMBENTS = 8
# (scale, coordinate) rows per block of the all-anchor evaluation (keeps its temporaries in cache)
_ROWS_PER_BLOCK = 16
_MAX_ROUNDS = 12
_SCALES_PER_ROUND = 12
_EXACT_BLOCK = 16
# first grid: s0 + spread * these offsets (dense near the incumbent, out to 1e6 spreads for far minimisers)
_OFFSETS = np.concatenate([[0.0], 4.0 ** np.arange(-3, 6), [1e4, 1e6]])
_OFFSETS = np.concatenate([-_OFFSETS[1:], _OFFSETS])


def argsort(x: torch.Tensor) -> torch.Tensor:
    """Argsort along the last axis; numpy's SIMD sort on CPU (zero-copy), torch's on other devices."""
    if NUMPY_SORT_ON_CPU and x.device.type == "cpu":
        return torch.from_numpy(np.argsort(x.detach().numpy(), axis=-1))
    return torch.argsort(x, dim=-1)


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
    r = ys / xs.clamp_min(eps)
    order = argsort(r)
    ratio = r.gather(-1, order)
    wx = (xs * w).gather(-1, order)
    derivative = 2 * wx.cumsum(dim=-1) - wx.sum(dim=-1, keepdim=True)
    pos = torch.searchsorted(derivative, torch.zeros_like(derivative[..., :1]), side="left")
    pos = pos.clamp_max(derivative.shape[-1] - 1)
    a = ratio.gather(-1, pos)[..., 0]
    index = order.gather(-1, pos)[..., 0]
    loss = (w * (a[..., None] * x - y).abs()).sum(dim=-1)
    return a, loss, index


def exact_anchors(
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


def objective_at_scales(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, scales: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """E_k(s) = sum_{i,c} w_i |u_ic - u_kc| with u = s p - q, and a subgradient dE_k/ds, for all anchors k.

    One sort of u per (scale, coordinate) plus prefix sums of w, w u, w p gives all N anchors in O(N log N).
    p and q are centred first: differences are unchanged and the prefix sums stay at the size of the spread of u,
    not of its mean, so a well-aligned prediction (u nearly constant) loses no digits to cancellation.
    Tied terms are split arbitrarily between "below" and "above": they add 0 to E and +-w|x| to the derivative,
    both ends of that term's subdifferential, so the result is always a valid subgradient.
    Returns E (G, N) and g (G, N).
    """
    pc, qc = p - p.mean(dim=0), q - q.mean(dim=0)
    out = [_objective_block(pc, qc, w, s) for s in scales.split(max(1, _ROWS_PER_BLOCK // p.shape[1]))]
    return torch.cat([e for e, _ in out]), torch.cat([g for _, g in out])


def _objective_block(
    pc: torch.Tensor, qc: torch.Tensor, w: torch.Tensor, scales: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    n, d = pc.shape
    n_s = scales.shape[0]
    u = (scales[:, None, None] * pc[None] - qc[None]).transpose(1, 2).reshape(n_s * d, n)  # (G*D, N)
    order = argsort(u)
    u_s, w_s, p_s = u.gather(-1, order), w[order], pc.T.repeat(n_s, 1).gather(-1, order)
    # Sorted position j: E = sum_below w (u_j - u) + sum_above w (u - u_j) = u_j (2 W_j - W) - (2 S_j - S), with
    # W_j, S_j the running sums of w, w u up to and including j (the term j itself cancels); g alike with p.
    cw = w_s.cumsum(-1)
    c2 = 2 * cw - cw[..., -1:]
    cwu, cwp = (w_s * u_s).cumsum(-1), (w_s * p_s).cumsum(-1)
    e_s = u_s * c2 - (2 * cwu - cwu[..., -1:])
    g_s = p_s * c2 - (2 * cwp - cwp[..., -1:])
    e = torch.empty_like(e_s).scatter_(-1, order, e_s).reshape(n_s, d, n).sum(dim=1)
    g = torch.empty_like(g_s).scatter_(-1, order, g_s).reshape(n_s, d, n).sum(dim=1)
    return e, g


def lower_bounds(scales: torch.Tensor, e: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per anchor, a lower bound of min_s E_k(s) from values and subgradients at sorted scales, and where it is hit.

    A tangent of a convex function lies below it everywhere, so for scales a < b with slopes g(a) < 0 <= g(b) the
    max of the two tangents is a global lower bound of E_k, lowest where they cross. The pair taken is the one
    around the sign change of the slope (c = number of negative slopes: scales c - 1 and c), which brackets the
    minimiser; the bound stays valid even if round-off makes the slopes non-monotone. Without a negative slope
    (c = 0) the minimiser lies left of the grid and only E >= 0 is known (point -inf), unless the first slope is
    0 (E there is the minimum); without a non-negative one, likewise on the right (point inf).
    Returns (bound (N,), scale of the bound (N,)).
    """
    n_s = scales.shape[0]
    c = (g < 0).sum(dim=0)  # (N,)
    i, j = (c - 1).clamp(0, n_s - 1)[None], c.clamp(0, n_s - 1)[None]
    a, b = scales[i[0]], scales[j[0]]
    fa, fb, ga, gb = e.gather(0, i)[0], e.gather(0, j)[0], g.gather(0, i)[0], g.gather(0, j)[0]
    inside = (c > 0) & (c < n_s)
    denom = torch.where(inside, ga - gb, -1.0)  # ga < 0 <= gb inside
    sx = (fb - fa + ga * a - gb * b) / denom
    cross = torch.maximum(fa + ga * (sx - a), fb + gb * (sx - b))
    flat_first = (c == 0) & (g[0] == 0)
    bound = torch.where(inside, cross, torch.where(flat_first, e[0], 0.0)).clamp_min(0.0)
    inf = torch.full_like(sx, math.inf)
    point = torch.where(inside, torch.minimum(torch.maximum(sx, a), b), torch.where(c == 0, -inf, inf))
    point = torch.where(flat_first, scales[0], point)
    return bound, point


def pair_scale(
    p: torch.Tensor, q: torch.Tensor, anchor: int, term: int, zero_denominator: float
) -> torch.Tensor:
    """MoGe recomputes the scale from the anchor and the median term of the same coordinate (a 0-d tensor)."""
    i, c = divmod(term, p.shape[1])
    src, tgt = p[i, c] - p[anchor, c], q[i, c] - q[anchor, c]
    return tgt / torch.where(p[i, c] != p[anchor, c], src, zero_denominator)


def anchor_search(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, zero_denominator: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """MoGe's anchor search: argmin over anchors k of min_s sum_i w_i ||s (p_i - p_k) - (q_i - q_k)||_1.

    p, q: (N, D) float64 samples, w: (N,) positive weights, all on one device. Returns (scale 0-d, shift (D,)) on
    that device, with the scale recomputed from the winning pair of terms and shift = q_k - scale p_k, as MoGe does.
    """
    n = p.shape[0]
    if n < EXACT_ALL_BELOW:
        loss, idx = exact_anchors(p, q, w, torch.arange(n, device=p.device))
        anchor = int(loss.argmin())
        term = int(idx[anchor])
    else:
        anchor, term = _pruned_search(p, q, w, zero_denominator)
    scale = pair_scale(p, q, anchor, term, zero_denominator)
    return scale, q[anchor] - scale * p[anchor]


class _Solved:
    """Exact losses and median terms of the anchors solved so far (inf / -1 for the others)."""

    def __init__(self, p: torch.Tensor, q: torch.Tensor, w: torch.Tensor):
        self.p, self.q, self.w = p, q, w
        self.loss = torch.full((p.shape[0],), math.inf, dtype=p.dtype, device=p.device)
        self.term = torch.full((p.shape[0],), -1, dtype=torch.long, device=p.device)

    def solve(self, anchors: torch.Tensor) -> float:
        """Solve ``anchors`` exactly; returns the best loss solved so far."""
        loss, idx = exact_anchors(self.p, self.q, self.w, anchors)
        self.loss[anchors], self.term[anchors] = loss, idx
        return float(self.loss.min())

    def winner(self) -> tuple[int, int]:
        """Lowest-index anchor of minimal loss (what argmin over all anchors returns) and its term."""
        k = int(self.loss.argmin())
        return k, int(self.term[k])


def _pruned_search(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, zero_denominator: float
) -> tuple[int, int]:
    """Exact argmin of the anchor search without solving every anchor: (anchor, winning term index)."""
    n = p.shape[0]
    dev, dt = p.device, p.dtype
    solved = _Solved(p, q, w)
    # 1) Incumbent: a few anchors spread over the samples, solved exactly.
    solved.solve(torch.unique(torch.linspace(0, n - 1, _INCUMBENTS, device=dev).round().long()))
    anchor, term = solved.winner()
    best = float(solved.loss[anchor])
    typical = float((w[:, None] * q.abs()).sum())  # the objective of predicting 0: sets the round-off scale
    if best <= _NEGLIGIBLE_OBJECTIVE * typical:
        # The incumbent's mean relative residual is below 1e-10: every anchor is optimal up to round-off (an exact
        # or float64-rounded prediction), where separating anchors would mean solving all of them for nothing.
        return anchor, term
    s0 = pair_scale(p, q, anchor, term, zero_denominator)
    if not bool(torch.isfinite(s0)):
        solved.solve(torch.arange(n, device=dev))
        return solved.winner()
    # Round-off allowance of a bound (float64 prefix sums over <= 4096 terms are good to ~1e-12 of the objective).
    abs_tol = 1e-13 * float(w.sum()) * float(q.abs().max())
    # 2-3) Bounds on a wide grid, then cutting-plane rounds on the survivors.
    spread = _ratio_spread(p, q, w, anchor)
    grid = torch.unique(s0 + spread * torch.as_tensor(_OFFSETS, dtype=dt, device=dev))
    scales, es, gs = grid, *objective_at_scales(p, q, w, grid)
    upper = min(best, float(es.min()))
    survivors = torch.arange(n, device=dev)
    stalled, previous = 0, n
    for _ in range(_MAX_ROUNDS):
        lb, at = lower_bounds(scales, es, gs)
        keep = lb <= upper * (1 + 1e-9) + abs_tol
        survivors, es, gs, lb, at = survivors[keep], es[:, keep], gs[:, keep], lb[keep], at[keep]
        if len(survivors) * n * p.shape[1] <= _EXACT_ELEMENTS:
            break
        stalled = stalled + 1 if len(survivors) > 0.8 * previous else 0
        previous = len(survivors)
        new = _next_scales(at, scales)
        if stalled >= 2 or new.numel() == 0:
            break
        e, g = objective_at_scales(p, q, w, new)
        upper = min(upper, float(e.min()))
        scales, order = torch.cat([scales, new]).sort()
        es, gs = torch.cat([es, e[:, survivors]])[order], torch.cat([gs, g[:, survivors]])[order]
    # 4) Solve the survivors in increasing order of their bound; the rest provably lose.
    lb, order = lb.sort()
    survivors = survivors[order]
    for start in range(0, len(survivors), _EXACT_BLOCK):
        if float(lb[start]) > best * (1 + 1e-9) + abs_tol:
            break
        best = solved.solve(survivors[start : start + _EXACT_BLOCK])
    return solved.winner()


def _ratio_spread(p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, anchor: int) -> float:
    """Weighted interquartile range of the anchor's ratios (q_i - q_k) / (p_i - p_k): the grid's unit of scale."""
    x, y = (p - p[anchor]).reshape(-1), (q - q[anchor]).reshape(-1)
    wx = x.abs() * w[:, None].expand_as(p).reshape(-1)
    nz = wx > 0
    if not bool(nz.any()):
        return 1.0  # a constant prediction: every f_k is flat and any grid bounds it exactly
    r, wx = y[nz] / x[nz], wx[nz]
    order = argsort(r)
    r, cum = r[order], wx[order].cumsum(0)
    quart = torch.searchsorted(cum, cum[-1] * torch.tensor([0.25, 0.75], dtype=cum.dtype, device=cum.device))
    lo, hi = r[quart.clamp_max(len(r) - 1)].tolist()
    spread = hi - lo
    if not (spread > 0 and math.isfinite(spread)):
        spread = 1e-6 * max(abs(lo), abs(hi), 1e-300)
    return spread


def _next_scales(at: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Scales where the survivors' bounds are lowest (quantiles of those points), new ones only, sorted."""
    finite = at[torch.isfinite(at)]
    parts = []
    if finite.numel():
        levels = torch.linspace(0, 1, _SCALES_PER_ROUND, dtype=at.dtype, device=at.device)
        parts.append(torch.quantile(finite, levels))
    span = float(scales[-1] - scales[0])
    if bool((at == -math.inf).any()):
        parts.append((scales[0] - 8 * span).reshape(1))
    if bool((at == math.inf).any()):
        parts.append((scales[-1] + 8 * span).reshape(1))
    if not parts:
        return scales[:0]
    new = torch.unique(torch.cat(parts))
    return new[~torch.isin(new, scales)]
