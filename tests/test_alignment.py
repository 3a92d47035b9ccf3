"""Tests for pointdit.evaluate.alignment and pointdit.evaluate.anchor_search: the weighted-median primitive, MoGe's 64 x 64 sample
set, alignment recovering known transforms, and the fast anchor search returning exactly what the exhaustive search
returns, on the CPU (numpy sorts) and on the accelerator code path (torch sorts, run here on CPU tensors).
Brute-force references are independent numpy code."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pointdit.evaluate import alignment as A
from pointdit.evaluate import anchor_search as S
from pointdit.evaluate.metrics import evaluate_sample
from tests.fixtures.wall_scene import wall_scene

# ------------------------------------------------------------------------------------------ weighted median / L1


def _np_weighted_l1_min(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> float:
    """min_a sum w |a x - y| by evaluating every breakpoint y_i / x_i (the optimum is one of them)."""
    nz = x != 0
    cands = y[nz] / x[nz]
    if len(cands) == 0:
        return float(np.sum(w * np.abs(y)))
    obj = (w[None] * np.abs(cands[:, None] * x[None] - y[None])).sum(axis=1)
    return float(obj.min())


def test_weighted_l1_scale_is_the_brute_force_minimum():
    rng = np.random.default_rng(0)
    for trial in range(30):
        n = int(rng.integers(1, 40))
        x = rng.normal(size=n)
        x[rng.random(n) < 0.15] = 0.0  # zero terms carry no weight on a
        y = 2.0 * x + rng.normal(size=n) * (0.1 + trial / 10)
        w = rng.random(n) + 0.01
        a, loss, idx = A.weighted_l1_scale(torch.tensor(x), torch.tensor(y), torch.tensor(w))
        brute = _np_weighted_l1_min(x, y, w)
        assert float(loss) == pytest.approx(brute, rel=1e-12, abs=1e-12)
        # loss is the objective at a, and a is the ratio of the returned term
        assert float(loss) == pytest.approx(float(np.sum(w * np.abs(float(a) * x - y))), rel=1e-12, abs=1e-12)
        if x[int(idx)] != 0:
            assert float(a) == pytest.approx(y[int(idx)] / x[int(idx)], rel=1e-12)


def test_weighted_l1_scale_batched_rows_are_independent():
    rng = np.random.default_rng(1)
    x, y, w = rng.normal(size=(5, 17)), rng.normal(size=(5, 17)), rng.random((5, 17))
    a, loss, _ = A.weighted_l1_scale(torch.tensor(x), torch.tensor(y), torch.tensor(w))
    for r in range(5):
        a_r, loss_r, _ = A.weighted_l1_scale(torch.tensor(x[r]), torch.tensor(y[r]), torch.tensor(w[r]))
        assert float(a[r]) == float(a_r) and float(loss[r]) == float(loss_r)


def test_weighted_median_hand_cases_and_first_crossing_rule():
    assert A.weighted_median(np.array([3.0, 1.0, 2.0]), np.ones(3)) == 2.0
    assert A.weighted_median(np.array([1.0, 2.0, 3.0]), np.array([3.0, 1.0, 1.0])) == 1.0
    assert A.weighted_median(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 3.0])) == 3.0
    # Even split: the first value where 2 * cumulative - total >= 0, i.e. the lower median.
    assert A.weighted_median(np.array([5.0, 7.0]), np.array([1.0, 1.0])) == 5.0
    rng = np.random.default_rng(2)
    for _ in range(20):
        v, wt = rng.normal(size=25), rng.random(25)
        order = np.argsort(v)
        cum = np.cumsum(wt[order])
        expected = v[order][np.argmax(2 * cum - cum[-1] >= 0)]
        assert A.weighted_median(v, wt) == expected


# ------------------------------------------------------------------------------------------ masked nearest resize


def _brute_resize_index(mask: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Loop version of the rule in docs/metrics.md 1.2 (+ utils3d's receptive-field restriction)."""
    h, w = mask.shape
    th, tw = size
    fh, fw = h / th, w / tw
    kh, kw = math.ceil(fh), math.ceil(fw)
    eps = float(np.finfo(np.float32).eps) * max(h, w)
    rows, cols, valid = np.zeros(size, int), np.zeros(size, int), np.zeros(size, bool)
    for i in range(th):
        for j in range(tw):
            cy, cx = (i + 0.5) * fh, (j + 0.5) * fw
            r0, c0 = round(cy - fh / 2), round(cx - fw / 2)  # python round = half to even, like torch.round
            best = math.inf
            for r in range(r0, r0 + kh):
                for c in range(c0, c0 + kw):
                    if not (0 <= r < h and 0 <= c < w) or not mask[r, c]:
                        continue
                    dy, dx = r + 0.5 - cy, c + 0.5 - cx
                    if not (-fh / 2 + eps < dy <= fh / 2 + eps and -fw / 2 + eps < dx <= fw / 2 + eps):
                        continue
                    d = dy * dy + dx * dx
                    if d < best:
                        best, rows[i, j], cols[i, j], valid[i, j] = d, r, c, True
    return rows, cols, valid


def test_resize_index_is_identity_at_64():
    rng = np.random.default_rng(3)
    mask = rng.random((64, 64)) > 0.3
    r, c, v = A.masked_nearest_resize_index(mask)
    ii, jj = np.mgrid[0:64, 0:64]
    assert np.array_equal(v, mask)
    assert np.array_equal(r[v], ii[v]) and np.array_equal(c[v], jj[v])


def test_resize_index_at_2x_takes_top_left_then_raster_order():
    mask = np.ones((128, 128), bool)
    r, c, v = A.masked_nearest_resize_index(mask)
    ii, jj = np.mgrid[0:64, 0:64]
    assert v.all() and np.array_equal(r, 2 * ii) and np.array_equal(c, 2 * jj)
    # Top-left of cell (5, 7) invalid: the four centers are equidistant, so raster order picks (10, 15).
    mask[10, 14] = False
    # Whole cell (1, 2) invalid: the cell is invalid.
    mask[2:4, 4:6] = False
    r, c, v = A.masked_nearest_resize_index(mask)
    assert (r[5, 7], c[5, 7]) == (10, 15)
    assert not v[1, 2] and v.sum() == 64 * 64 - 1


def test_resize_index_at_3x_takes_the_nearest_valid():
    mask = np.ones((192, 192), bool)
    r, c, v = A.masked_nearest_resize_index(mask)
    assert (r[4, 9], c[4, 9]) == (13, 28)  # the window's center pixel (3i + 1, 3j + 1)
    mask[13, 28] = False  # center gone: four pixels at distance 1, first in raster order is the top one
    r, c, _ = A.masked_nearest_resize_index(mask)
    assert (r[4, 9], c[4, 9]) == (12, 28)
    mask[12, 28] = False  # next: the left one (before right and bottom in raster order)
    r, c, _ = A.masked_nearest_resize_index(mask)
    assert (r[4, 9], c[4, 9]) == (13, 27)
    mask[13, 27] = mask[13, 29] = mask[14, 28] = (
        False  # all distance-1 pixels gone: a corner (top-left first)
    )
    r, c, _ = A.masked_nearest_resize_index(mask)
    assert (r[4, 9], c[4, 9]) == (12, 27)


@pytest.mark.parametrize("shape", [(96, 80), (150, 97), (24, 40), (70, 64)])
def test_resize_index_matches_loop_reference(shape):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    mask = rng.random(shape) > 0.4
    got = A.masked_nearest_resize_index(mask)
    ref = _brute_resize_index(mask, (64, 64))
    assert np.array_equal(got[2], ref[2])
    v = ref[2]
    assert np.array_equal(got[0][v], ref[0][v]) and np.array_equal(got[1][v], ref[1][v])


def test_resize_index_upsampling_uses_every_valid_pixel_once():
    mask = np.ones((24, 40), bool)
    mask[3, 5] = False
    r, c, v = A.masked_nearest_resize_index(mask)
    picked = sorted(zip(r[v].tolist(), c[v].tolist()))
    expected = sorted(zip(*np.nonzero(mask)))
    assert picked == [tuple(map(int, e)) for e in expected]


# ------------------------------------------------------------------------------------------ alignment


@pytest.mark.parametrize(
    "shape", [(10, 12), (24, 40), (128, 128)]
)  # exact-all path, pruned path, 2x downsample
@pytest.mark.parametrize("scale", [2.5, -0.7])
def test_points_alignment_recovers_known_scale_and_shift(shape, scale):
    rng = np.random.default_rng(4)
    gt, mask = wall_scene(*shape, rng)
    shift = np.array([0.3, -0.2, 1.5])
    pred = (gt - shift) / scale
    s, t = A.align_points_affine(pred, gt, mask)
    assert s == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(t, shift, rtol=0, atol=1e-9)
    assert isinstance(s, float) and isinstance(t, np.ndarray) and t.shape == (3,)


@pytest.mark.parametrize("shape", [(10, 12), (24, 40), (128, 128)])
@pytest.mark.parametrize("scale", [3.0, -1.3])
def test_depth_alignment_recovers_known_scale_and_shift(shape, scale):
    rng = np.random.default_rng(5)
    gt, mask = wall_scene(*shape, rng)
    depth = gt[..., 2]
    pred = (depth - 0.8) / scale
    a, b = A.align_depth_affine(pred, depth, mask)
    assert a == pytest.approx(scale, rel=1e-9)
    assert b == pytest.approx(0.8, rel=1e-9)
    assert isinstance(a, float) and isinstance(b, float)


def _lowres(mask, *maps):
    r, c, v = A.masked_nearest_resize_index(mask)
    return tuple(m[r[v], c[v]] for m in maps)


def _np_anchor_objectives(p: np.ndarray, q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per anchor k: min_s sum_i w_i ||s (p_i - p_k) - (q_i - q_k)||_1, via a numpy weighted median."""
    n, d = p.shape
    ww = np.repeat(w, d)
    out = np.empty(n)
    for k in range(n):
        x, y = (p - p[k]).ravel(), (q - q[k]).ravel()
        nz = x != 0
        r = y[nz] / x[nz]
        order = np.argsort(r)
        cum = np.cumsum((ww[nz] * np.abs(x[nz]))[order])
        a = r[order][np.searchsorted(cum, cum[-1] / 2)]
        out[k] = np.sum(ww * np.abs(a * x - y))
    return out


def _objective(s: float, t: np.ndarray, p: np.ndarray, q: np.ndarray, w: np.ndarray) -> float:
    return float(np.sum(w[:, None] * np.abs(s * p + t - q)))


@pytest.mark.parametrize("case", ["noisy", "outliers", "flipped", "tiny"])
def test_anchor_search_is_never_worse_than_any_anchor(case):
    rng = np.random.default_rng({"noisy": 6, "outliers": 7, "flipped": 8, "tiny": 9}[case])
    shape = (7, 8) if case == "tiny" else (24, 40)  # 56 samples (exact-all path) / 960 samples (pruned path)
    gt, mask = wall_scene(*shape, rng)
    pred = (gt - np.array([0.1, 0.2, 1.0])) / 1.7
    pred *= 1 + 0.1 * rng.normal(size=pred.shape)
    if case == "outliers":
        bad = rng.random(shape) < 0.1
        pred[bad] += rng.normal(size=(bad.sum(), 3)) * 3.0
    if case == "flipped":
        pred = -pred
    p, q = _lowres(mask, pred, gt)
    w = 1.0 / np.linalg.norm(q, axis=-1)
    best_anchor = _np_anchor_objectives(p, q, w).min()
    s, t = A.align_points_affine(pred, gt, mask)
    got = _objective(s, t, p, q, w)
    assert got <= best_anchor * (1 + 1e-12)
    assert got == pytest.approx(best_anchor, rel=1e-10)  # it is the best anchor, not something else
    if case == "tiny":
        # Brute force over every (anchor, breakpoint) pair: nothing in MoGe's search space is better.
        n = len(p)
        for k in range(n):
            x, y = (p - p[k]).ravel(), (q - q[k]).ravel()
            nz = x != 0
            for a in y[nz] / x[nz]:
                assert got <= _objective(a, q[k] - a * p[k], p, q, w) * (1 + 1e-12)
    # Depth: the 2-parameter weighted L1 optimum also interpolates a sample, so the anchor search is exact.
    pd, gd = p[:, 2:], q[:, 2:]
    a, b = A.align_depth_affine(pred[..., 2], gt[..., 2], mask)
    got_d = float(np.sum(np.abs(a * pd[:, 0] + b - gd[:, 0]) / gd[:, 0]))
    assert got_d == pytest.approx(_np_anchor_objectives(pd, gd, 1.0 / gd[:, 0]).min(), rel=1e-10)


def test_pruned_search_matches_exhaustive_search_on_many_random_cases():
    rng = np.random.default_rng(10)
    for trial in range(6):
        n = 300 + 100 * trial
        q = rng.normal(size=(n, 3)) + np.array([0, 0, 4.0])
        p = (
            (q - rng.normal(size=3))
            / rng.uniform(0.3, 3.0)
            * (1 + rng.normal(size=(n, 3)) * 0.2 * (trial % 3))
        )
        if trial == 5:
            p = -p
        pt, qt = torch.tensor(p), torch.tensor(q)
        w = 1.0 / qt.norm(dim=-1)
        loss_all, _ = S.exact_anchors(pt, qt, w, torch.arange(n))
        s, t = S.anchor_search(pt, qt, w, zero_denominator=1.0)
        got = _objective(float(s), t.numpy(), p, q, w.numpy())
        assert got == pytest.approx(float(loss_all.min()), rel=1e-10)


@pytest.mark.parametrize("grid", [[0.2, 0.3, 0.5], [-3.0, -2.0], np.linspace(-4, 4, 81).tolist()])
def test_pruning_bounds_never_exceed_an_anchors_minimum(grid):
    """The convexity bounds are valid wherever the grid lies, even when it misses the minimisers entirely."""
    rng = np.random.default_rng(16)
    n = 200
    q = rng.normal(size=(n, 3)) + np.array([0, 0, 4.0])
    p = -(q - 0.5) / 1.5 * (1 + 0.3 * rng.normal(size=(n, 3)))  # true scale about -1.5
    pt, qt = torch.tensor(p), torch.tensor(q)
    w = 1.0 / qt.norm(dim=-1)
    exact, _ = S.exact_anchors(pt, qt, w, torch.arange(n))
    scales = torch.tensor(sorted(grid), dtype=torch.float64)
    e, g = S.objective_at_scales(pt, qt, w, scales)
    # E at the grid is each anchor's objective at that scale (checked against the direct sum for a few anchors)
    for k in (0, 17, 123):
        for j, s in enumerate(scales.tolist()):
            direct = np.sum(w.numpy()[:, None] * np.abs(s * (p - p[k]) - (q - q[k])))
            assert float(e[j, k]) == pytest.approx(direct, rel=1e-10)
    lb, _ = S.lower_bounds(scales, e, g)
    assert bool((lb <= exact * (1 + 1e-12) + 1e-12).all())
    if len(grid) > 50:  # a dense grid around the minimisers gives tight bounds
        assert float((exact - lb).max()) < 0.05 * float(exact.min())


# ------------------------------------------------------------------------------------------ exactness and device path


def _exhaustive(p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, zero_denominator: float):
    """MoGe's search as written: solve every anchor, first anchor of minimal loss, scale from its median pair."""
    loss, idx = S.exact_anchors(p, q, w, torch.arange(len(p)))
    k = int(loss.argmin())
    scale = S.pair_scale(p, q, k, int(idx[k]), zero_denominator)
    return scale, q[k] - scale * p[k]


def _search_cases(rng: np.random.Generator, n: int):
    """(name, p, q): predictions from good to unrelated, the kinds an untrained model or a bad checkpoint gives."""
    q = rng.normal(size=(n, 3)) * np.array([1.0, 0.7, 0.5]) + np.array([0, 0, 4.0])
    good = (q - np.array([0.2, -0.1, 1.0])) / 1.6 * (1 + 0.03 * rng.normal(size=(n, 3)))
    yield "good", good, q
    yield "flipped", -good, q
    yield "outliers", np.where(rng.random((n, 1)) < 0.2, rng.normal(size=(n, 3)) * 3, good), q
    yield "unrelated", rng.normal(size=(n, 3)), q
    yield "near-constant", np.array([0, 0, 1.0]) + 1e-3 * rng.normal(size=(n, 3)), q
    yield "quantised", np.round(good * 4) / 4, q  # many exactly tied ratios


@pytest.mark.parametrize("dims", [3, 1])
def test_fast_search_returns_the_exhaustive_winner_bit_for_bit(dims):
    """Not just an equally good objective: the same anchor and median term, hence identical scale and shift."""
    rng = np.random.default_rng(21 + dims)
    for n in (300, 700):
        for name, p, q in _search_cases(rng, n):
            pt, qt = torch.tensor(p[:, 3 - dims :]), torch.tensor(q[:, 3 - dims :])
            w = 1.0 / (qt.norm(dim=-1) if dims == 3 else qt[:, 0])
            zd = 1.0 if dims == 3 else 1e-7
            s_ref, t_ref = _exhaustive(pt, qt, w, zd)
            s, t = S.anchor_search(pt, qt, w, zero_denominator=zd)
            assert float(s) == float(s_ref) and torch.equal(t, t_ref), (name, n)


def _device_path_cases():
    rng = np.random.default_rng(23)
    gt, mask = wall_scene(40, 48, rng)  # ~1700 samples: the pruned search
    good = ((gt - np.array([0.1, 0.2, 1.0])) / 1.7 * (1 + 0.05 * rng.normal(size=gt.shape))).astype(
        np.float32
    )
    unrelated = rng.normal(size=gt.shape).astype(np.float32)
    return gt.astype(np.float32), mask, {"good": good, "unrelated": unrelated}


@pytest.mark.parametrize("case", ["good", "unrelated"])
def test_device_code_path_on_cpu_tensors_equals_the_numpy_path(case, monkeypatch):
    """On an accelerator the search sorts with torch.argsort on the device; run that path on CPU tensors and it
    must give exactly what the numpy-sorted CPU path gives (alignment and every metric)."""
    gt, mask, preds = _device_path_cases()
    pred = preds[case]
    want_p = A.align_points_affine(pred, gt, mask)
    want_d = A.align_depth_affine(pred[..., 2], gt[..., 2], mask)
    want = evaluate_sample(pred, gt, mask, compute_bf1=True)
    monkeypatch.setattr(S, "NUMPY_SORT_ON_CPU", False)
    tp, tg, tm = torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(mask)
    got_p = A.align_points_affine(tp, tg, tm)
    assert got_p[0] == want_p[0] and np.array_equal(got_p[1], want_p[1])
    assert A.align_depth_affine(tp[..., 2], tg[..., 2], tm) == want_d
    assert evaluate_sample(tp, tg, tm, compute_bf1=True) == want


def test_search_stays_on_the_device_without_host_copies(monkeypatch):
    """The device path never moves an array to the host: .cpu() / .numpy() are not called (scalars that steer the
    search are read with float() / int()), and the results are tensors on the samples' device."""
    gt, mask, preds = _device_path_cases()
    q = torch.from_numpy(gt).double()
    m = torch.from_numpy(mask)
    p = torch.from_numpy(preds["unrelated"]).double()
    p_lr, q_lr = A.lowres_samples(m, p, q)
    monkeypatch.setattr(S, "NUMPY_SORT_ON_CPU", False)

    def refuse(*args, **kwargs):
        raise AssertionError("host copy inside the search")

    monkeypatch.setattr(torch.Tensor, "cpu", refuse)
    monkeypatch.setattr(torch.Tensor, "numpy", refuse)
    for scale, shift, d in (*A.align_points(p_lr, q_lr), 3), (*A.align_depth(p_lr[:, 2], q_lr[:, 2]), 1):
        assert isinstance(scale, torch.Tensor) and scale.ndim == 0 and scale.dtype == torch.float64
        assert isinstance(shift, torch.Tensor) and shift.numel() == d and shift.device == q.device


def test_lowres_samples_are_the_indexed_pixels():
    rng = np.random.default_rng(24)
    mask = rng.random((150, 97)) > 0.3
    x = rng.normal(size=(150, 97, 3))
    r, c, v = A.masked_nearest_resize_index(mask)
    (got,) = A.lowres_samples(torch.from_numpy(mask), torch.from_numpy(x))
    assert np.array_equal(got.numpy(), x[r[v], c[v]])


def test_exact_ties_between_different_lines_go_to_the_lowest_anchor_like_argmin():
    """300 anchors with exactly equal (integer) losses but different lines: the exhaustive search's argmin takes the
    first, and so must the fast search (another tied anchor would give another scale and shift)."""
    rng = np.random.default_rng(0)
    p = np.repeat([0.0, 1.0], 150)
    q = np.concatenate(
        [np.repeat([0.0, 1.0], 75), np.repeat([3.0, 5.0], 75)]
    )  # optimal b in [0, 1], a + b in [3, 5]
    perm = rng.permutation(300)
    pt, qt, w = torch.tensor(p[perm, None]), torch.tensor(q[perm, None]), torch.ones(300, dtype=torch.float64)
    loss, _ = S.exact_anchors(pt, qt, w, torch.arange(300))
    assert bool((loss == loss.min()).all())  # every anchor ties exactly ...
    s_ref, t_ref = _exhaustive(pt, qt, w, 1e-7)
    s, t = S.anchor_search(pt, qt, w, zero_denominator=1e-7)
    assert float(s) == float(s_ref) and torch.equal(t, t_ref)
    last = S.pair_scale(pt, qt, 299, int(S.exact_anchors(pt, qt, w, torch.tensor([299]))[1][0]), 1e-7)
    assert float(last) != float(s_ref) or not torch.equal(
        qt[299] - last * pt[299], t_ref
    )  # ... on other lines
