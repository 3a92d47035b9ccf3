"""Per-image evaluation cost against the cost of its formulas, side by side in one run, single-threaded.

For one 512 x 512 scene (a slanted wavy wall, a nearer box and a sphere, 10 % random holes and an invalid top
band, so the mask has holes and BF1 has edges in all four directions) and several predictions, it times

* formulas: Rel^p, delta1^p, Rel^d, delta1^d and Depth Pro's BF1 on the already aligned prediction (the pure
  functions of ``pointdit.evaluate.metrics`` on the valid pixels' float64 values; the cheapest honest baseline);
* alignment: the 64 x 64 sample set and both anchor searches (points, depth) on those float64 values;
* evaluate_sample: the whole per-image evaluation from the evaluator's float32 tensors (input checks, float64
  conversion, alignment, formulas, BF1), as ``pointdit.evaluate.runner`` calls it,

and prints milliseconds per image and the ratio whole / formulas. Predictions: a good one (the ground truth under
an affine map with 3 % per-pixel noise and a smooth distortion) and unrelated ones (what an untrained model or a
bad checkpoint gives): another scene, white noise, a near-constant map, a mirrored scene. Every figure is the best
of ``--repeats`` runs, in process CPU time on CPU (single-threaded, so it is the work done; time spent waiting for
a core on a shared machine does not count) and wall time on a GPU; the ratio is what to compare across machines. Threads are pinned to one (OMP / MKL / torch) before numpy and torch load.

    .venv/bin/python -m pipelines.bench_eval [--size 512] [--repeats 5] [--device cpu]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pointdit.evaluate import metrics as M  # noqa: E402
from pointdit.evaluate.alignment import align_depth, align_points, lowres_samples  # noqa: E402


def scene(size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-space points (H, W, 3) float32 and the validity mask of an analytic scene."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    f = 0.8 * size
    u, v = (xx + 0.5 - size / 2) / f, (yy + 0.5 - size / 2) / f
    z = 3.0 + rng.uniform(0.2, 0.6) * np.sin(xx / rng.uniform(5, 12)) + rng.uniform(0.5, 2.0) * v
    cx, cy = rng.uniform(0.3, 0.6) * size, rng.uniform(0.3, 0.6) * size
    box = (np.abs(xx - cx) < 0.15 * size) & (np.abs(yy - cy) < 0.2 * size)
    z = np.where(box, 0.6 * z, z)
    # A sphere of radius r centred at c on the optical axis side: nearest ray-sphere hit where it exists.
    c, r = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.2, 0.3), 2.2]), 0.35
    dirs = np.stack([u, v, np.ones_like(u)], axis=-1)
    a, b = (dirs**2).sum(-1), -2 * (dirs @ c)
    disc = b * b - 4 * a * (c @ c - r * r)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    z = np.where((disc > 0) & (t < z), t, z)
    pts = np.stack([u * z, v * z, z], axis=-1)
    mask = rng.random((size, size)) >= 0.1
    mask[: size // 16] = False
    return pts.astype(np.float32), mask


def predictions(gt: np.ndarray, size: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:size, 0:size] / size
    smooth = 1 + 0.05 * np.sin(3 * xx + 1) * np.cos(2 * yy)
    affine = (gt - np.array([0.1, -0.2, 1.0])) / 1.7
    good = affine * smooth[..., None] * (1 + 0.03 * rng.normal(size=gt.shape))
    other, _ = scene(size, seed=7)
    out = {
        "good": good,
        "unrelated: other scene": other,
        "unrelated: white noise": rng.normal(size=gt.shape),
        "unrelated: near-constant": np.array([0.0, 0.0, 1.0]) + 1e-3 * rng.normal(size=gt.shape),
        "unrelated: mirrored scene": gt[::-1, ::-1],
    }
    return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}


def best_ms(fn: Callable[[], object], repeats: int, sync: Callable[[], None], cpu_time: bool) -> float:
    """Best of ``repeats``: process CPU time on CPU (waiting for a core does not count), wall time on a GPU."""
    best = float("inf")
    for _ in range(repeats):
        sync()
        t0 = time.process_time() if cpu_time else time.perf_counter()
        fn()
        sync()
        best = min(best, (time.process_time() if cpu_time else time.perf_counter()) - t0)
    return 1e3 * best


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    gt_np, mask_np = scene(args.size, seed=0)
    gt, mask = torch.from_numpy(gt_np).to(dev), torch.from_numpy(mask_np).to(dev)
    q = gt.double()
    qv = q[mask]
    print(
        f"{args.size}x{args.size}, {int(mask_np.sum())} valid pixels, device {dev}, torch threads "
        f"{torch.get_num_threads()}, best of {args.repeats}"
    )
    print(
        f"{'prediction':28s} {'formulas':>9s} {'alignment':>10s} {'evaluate':>9s} {'ratio':>6s}  (ms / image)"
    )
    worst = 0.0
    for name, pred_np in predictions(gt_np, args.size).items():
        pred = torch.from_numpy(pred_np).to(dev)
        p = pred.double()
        pv = p[mask]
        p_lr, q_lr = lowres_samples(mask, p, q)
        s, t = align_points(p_lr, q_lr)
        a, b = align_depth(p_lr[:, 2], q_lr[:, 2])
        pa, da, depth = s * pv + t, a * pv[:, 2] + b, a * p[..., 2] + b

        def formulas(pa=pa, da=da, depth=depth) -> None:
            M.rel_points(pa, qv), M.delta1_points(pa, qv)
            M.rel_depth(da, qv[:, 2]), M.delta1_depth(da, qv[:, 2])
            M.si_boundary_f1(depth, q[..., 2], mask)

        def alignment(p=p) -> None:
            p_lr, q_lr = lowres_samples(mask, p, q)
            align_points(p_lr, q_lr), align_depth(p_lr[:, 2], q_lr[:, 2])

        def whole(pred=pred) -> None:
            M.evaluate_sample(pred, gt, mask, compute_bf1=True)

        t_f = best_ms(formulas, args.repeats, sync, dev.type == "cpu")
        t_a = best_ms(alignment, args.repeats, sync, dev.type == "cpu")
        t_w = best_ms(whole, args.repeats, sync, dev.type == "cpu")
        worst = max(worst, t_w / t_f)
        print(f"{name:28s} {t_f:9.1f} {t_a:10.1f} {t_w:9.1f} {t_w / t_f:5.2f}x")
    print(f"worst ratio evaluate / formulas: {worst:.2f}x (goal: <= 3x for any prediction)")


if __name__ == "__main__":
    main()
