"""Benchmark evaluation: the loader's evaluation pass, predict, align (MoGe), score (paper Tables 7-9).

For every benchmark of the eval spec and every (init, steps, seed) setting, each sample is predicted from
the same network, aligned to the ground truth (``pointdit.evaluate.alignment``) and scored (``pointdit.evaluate.metrics``) at
full working resolution on every GT-valid pixel (``evaluate_sample``: points with scale + xyz shift, depth = z
of the prediction with its own scale + shift). BF1 is computed on the benchmarks whose data carries the
``bf1`` flag (HAMMER, iBims-1, Booster; ``eval_setup.data_bf1``), or on all with ``bf1_everywhere``.
The prediction's sky filter (norm > 2.9) is not applied: like MoGe's, the protocol scores every GT-valid pixel
(``max_norm`` turns the filter on and counts the pixels it drops).

Pixels. Samples come from ``PointMapStream(train=False)`` (``eval_setup.eval_stream``), the training loader in
evaluation mode: shorter side to S, centre crop, nearest neighbour for points and masks, every row once in
order; batches of uint8 image / float16 points, widened on the device by ``pointdit.train.batch.to_device``. The
ground truth is therefore exactly the stored points at the evaluation resolution, and training and
evaluation see the same pixels by construction. A sample the loader cannot read is dropped from its batch,
counted (``skipped_unreadable``) and named in the report, never scored.

Sampling uses the checkpoint's own flow settings (``loading.flow_config_from_state``). With ``init="noise"``
each sample's starting noise is drawn from a generator seeded by (seed, sample id), so a sample gets the
same noise whatever the batch size, the order or ``limit``; the Euler loop is ``flow.sample``'s, with that
noise passed in (``flow.sample(z0=...)``).

Outputs under ``cfg.out``:

* ``benchmarks/<name>.json``: every sample's scores under every setting, per-setting means, timings and a
  fingerprint of what determines them (checkpoint file, resolution, settings, limit, weights, the benchmark's
  manifest file). A rerun with the same fingerprint reuses the file; anything else recomputes that
  benchmark only. So an interrupted evaluation resumes at the first unfinished benchmark.
* ``report.md``, ``summary.json`` / ``summary.csv`` and ``per_sample.csv`` (``pointdit.evaluate.tables``).
* ``<name>_best3_worst3.png``: the three best and three worst samples of each benchmark by Rel^p under the
  first setting (``pointdit.evaluate.pictures``).

Timing is the median over batches of (wall time of one batched sampler call) / (batch size), encoder
included, after one untimed warm-up call per step count and benchmark, with CUDA synchronised around it.
On CUDA the network runs under bf16 autocast (``precision="bf16"``, as in training); the metrics run in
float64 on the model's device.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datakit import atomic_write, torch_seed
from pointdit.evaluate.metrics import evaluate_sample
from pointdit.evaluate.pictures import best_worst_grid, choose_best_worst
from pointdit.evaluate.setup import (  # noqa: F401 - re-exported: the evaluation's public names live here too
    ALL_METRICS,
    BASELINE_LABEL,
    DISPLAY_NAMES,
    METRIC_KEYS,
    MIN_VALID_PX,
    PAPER_ORDER,
    RESULT_VERSION,
    Benchmark,
    EvalConfig,
    Setting,
    benchmark_ids,
    benchmark_rows,
    benchmark_size,
    data_bf1,
    eval_stream,
    resolve_benchmarks,
)
from pointdit.evaluate.tables import EvalReport, summarize, write_tables
from pointdit.loading import checkpoint_identity, flow_config_from_state, load_model_from_checkpoint
from pointdit.model.flow import FlowConfig, sample
from pointdit.train.batch import to_device

# Device types on which precision="bf16" autocasts the network (CPU bf16 matmuls are slow; tests add "cpu").
BF16_AUTOCAST_DEVICES: tuple[str, ...] = ("cuda",)


def plane_baseline(gt_points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The trivial baseline: a fronto-parallel plane z = 1 seen through the true pixel rays (oracle focal).

    Aligned and scored like a prediction, it measures what the metrics give for knowing the camera but
    nothing of the scene; a model that does not beat it has learned no geometry. A scene that *is* a
    fronto-parallel plane scores perfectly (Rel 0)."""
    z = np.where(valid, gt_points[..., 2], 1.0)
    plane = gt_points / np.maximum(z, 1e-9)[..., None]
    return np.where(valid[..., None], plane, 0.0).astype(np.float32)


# --------------------------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------------------------


def sample_noise_for(sample_id: str, seed: int, size: int, noise_scale: float = 1.0) -> torch.Tensor:
    """(3, S, S) starting noise of one sample: a function of (seed, sample id) only (CPU generator)."""
    gen = torch.Generator().manual_seed(torch_seed(seed, "eval-noise", sample_id))  # datakit.seeding
    return noise_scale * torch.randn(3, size, size, generator=gen)


def sample_from(model, image: torch.Tensor, z0: torch.Tensor, steps: int, cfg: FlowConfig) -> torch.Tensor:
    """``flow.sample`` from a given start z0 (B, 3, H, W) (zeros = ``init="zeros"``)."""
    return sample(model, image, steps=steps, cfg=cfg, z0=z0)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _predict_batch(
    model,
    images: torch.Tensor,
    ids: list[str],
    setting: Setting,
    cfg: EvalConfig,
    flow_cfg: FlowConfig,
    device: torch.device,
) -> torch.Tensor:
    """(B, 3, S, S) float32 predictions of one setting for a batch of images in [0, 1]."""
    b, _, h, w = images.shape
    if setting.init == "noise":
        z0 = torch.stack([sample_noise_for(i, setting.seed, h, flow_cfg.noise_scale) for i in ids]).to(device)
    else:
        z0 = torch.zeros(b, 3, h, w, device=device)
    use_bf16 = device.type in BF16_AUTOCAST_DEVICES and cfg.precision == "bf16"
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_bf16):
        return sample_from(model, images, z0, setting.steps, flow_cfg).float()


# --------------------------------------------------------------------------------------------------------------
# One benchmark
# --------------------------------------------------------------------------------------------------------------


def _row_finder(bench: Benchmark, rows: np.ndarray):
    """id -> manifest row of the next sample of that id the stream yields (the stream keeps the order of
    ``rows`` and only drops unreadable samples, so the k-th sample of an id is its k-th row)."""
    queue: dict[str, deque[int]] = {}
    for sid, row in zip(benchmark_ids(bench, rows), rows.tolist()):
        queue.setdefault(sid, deque()).append(row)
    return lambda sid: queue[sid].popleft()


def _host_gt(host: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(points (B,S,S,3) float32, valid (B,S,S) bool) of a loader batch on the host, for the plane baseline."""
    return host["points"].float().permute(0, 2, 3, 1).numpy(), host["valid"].numpy()


def evaluate_benchmark(
    model, bench: Benchmark, cfg: EvalConfig, device: torch.device, flow_cfg: FlowConfig | None = None
) -> dict[str, Any]:
    """Scores of every sample of one benchmark under every setting, per-setting means and timings."""
    from tqdm.auto import tqdm

    flow_cfg = flow_cfg or FlowConfig()
    settings = cfg.settings()
    per_sample: list[dict[str, Any]] = []
    times: dict[int, list[float]] = {s.steps: [] for s in settings if s.init != "plane"}
    warmed: set[int] = set()
    rows = benchmark_rows(bench, cfg.limit)
    row_of = _row_finder(bench, rows)
    stream = eval_stream(bench, cfg.resolution, cfg.batch_size, rows)
    bar = tqdm(total=len(rows), desc=f"eval {bench.name}", unit="img", disable=not cfg.progress)
    for host in stream:
        ids = list(host["id"])
        if not ids:  # every sample of the batch was unreadable (counted by the stream)
            continue
        batch = to_device(host, device)
        images = batch["image"]
        gt_b = batch["points"].permute(0, 2, 3, 1).contiguous()  # (B, S, S, 3) float32
        valid_b = batch["valid"]
        preds: dict[str, torch.Tensor] = {}
        for s in settings:
            if s.init == "plane":
                gt_np, valid_np = _host_gt(host)
                planes = np.stack([plane_baseline(g, v) for g, v in zip(gt_np, valid_np)])
                preds[s.name] = torch.from_numpy(planes).to(device)
                continue
            if s.steps not in warmed:  # first call pays for kernel selection / allocation: not timed
                _predict_batch(model, images, ids, s, cfg, flow_cfg, device)
                warmed.add(s.steps)
            _sync(device)
            t0 = time.perf_counter()
            x = _predict_batch(model, images, ids, s, cfg, flow_cfg, device)
            _sync(device)
            times[s.steps].append((time.perf_counter() - t0) * 1e3 / len(ids))
            preds[s.name] = x.permute(0, 2, 3, 1)
        for j, sid in enumerate(ids):
            valid_t = valid_b[j]
            n_valid = int(valid_t.sum())
            rec: dict[str, Any] = {"row": row_of(sid), "id": sid, "valid_px": n_valid}
            for s in settings:
                scored, n_scored = valid_t, n_valid  # one device read per count, not one per use
                if cfg.max_norm is not None and s.init != "plane":
                    scored = valid_t & (preds[s.name][j].norm(dim=-1) <= cfg.max_norm)
                    n_scored = int(scored.sum())
                    rec.setdefault("filtered_px", {})[s.name] = n_valid - n_scored
                if n_scored < MIN_VALID_PX:
                    rec[s.name] = None  # too few GT pixels to align: counted, not scored
                    continue
                m = evaluate_sample(preds[s.name][j], gt_b[j], scored, compute_bf1=bench.bf1, sample_id=sid)
                rec[s.name] = {k: float(v) for k, v in m.items()}
            per_sample.append(rec)
        bar.update(len(ids))
    bar.close()
    if stream.skipped:
        print(
            f"eval {bench.name}: {stream.skipped} unreadable samples not scored (`datakit verify` names them)",
            file=sys.stderr,
        )
    first = settings[0].name
    return {
        "version": RESULT_VERSION,
        "benchmark": bench.name,
        "display": bench.display,
        "manifest": str(bench.manifest),
        "component": bench.component,
        "bf1": bench.bf1,
        "resolution": cfg.resolution,
        "n": len(per_sample),
        "skipped_too_few_valid": sum(1 for r in per_sample if r.get(first) is None),
        "skipped_unreadable": int(stream.skipped),
        "settings": [s.name for s in settings],
        "ms_per_image": {str(k): (float(np.median(v)) if v else None) for k, v in times.items()},
        "timing": {"device": str(device), "batch_size": cfg.batch_size, "precision": cfg.precision},
        "summary": summarize(per_sample, settings, bench.bf1),
        "per_sample": per_sample,
    }


def best_worst_picture(
    model,
    bench: Benchmark,
    result: dict,
    cfg: EvalConfig,
    device: torch.device,
    flow_cfg: FlowConfig,
    k: int = 3,
) -> np.ndarray | None:
    """The best k and worst k samples by Rel^p under the first setting, read again through the evaluation
    stream and predicted again (``eval_pictures`` draws them). None if nothing was scored."""
    setting = cfg.settings()[0]
    chosen = choose_best_worst(result["per_sample"], setting.name, k)
    if not chosen:
        return None
    rows = np.array([c[3] for c in chosen], np.int64)
    host = next(iter(eval_stream(bench, cfg.resolution, len(chosen), rows)))
    if list(host["id"]) != [c[4] for c in chosen]:  # a sample became unreadable since it was scored
        raise RuntimeError(
            f"{bench.name}: could not re-read the samples {[c[4] for c in chosen]} for the picture"
        )
    batch = to_device(host, device)
    gt, valid = _host_gt(host)
    if setting.init == "plane":
        pred = np.stack([plane_baseline(g, v) for g, v in zip(gt, valid)])
    else:
        x = _predict_batch(model, batch["image"], list(host["id"]), setting, cfg, flow_cfg, device)
        pred = x.permute(0, 2, 3, 1).cpu().numpy()
    return best_worst_grid(chosen, batch["image"].cpu(), gt, pred, valid)


# --------------------------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------------------------


def benchmark_fingerprint(cfg: EvalConfig, bench: Benchmark, ckpt: dict[str, Any]) -> str:
    """Hash of everything that determines a benchmark's scores; not out, progress, device or batch size."""
    st = Path(bench.manifest).stat()
    keep = {
        "version": RESULT_VERSION,
        "checkpoint": ckpt,
        "resolution": cfg.resolution,
        "settings": [s.name for s in cfg.settings()],
        "limit": cfg.limit,
        "use_ema": cfg.use_ema,
        "encoder_weights": cfg.encoder_weights,
        "precision": cfg.precision,
        "bf1": bench.bf1,
        "manifest": {
            "file": str(Path(bench.manifest).resolve()),
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns,
        },
        "component": bench.component,
    }
    if cfg.max_norm is not None:  # only when set, so that earlier results keep their fingerprint
        keep["max_norm"] = cfg.max_norm
    return hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _cached(path: Path, fingerprint: str) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # a damaged file is recomputed
    return cached if cached.get("fingerprint") == fingerprint else None


def run_evaluation(cfg: EvalConfig) -> EvalReport:
    """Evaluate every benchmark (reusing finished ones with the same fingerprint) and write the report."""
    from pointdit.loading import resolve_device
    from pointdit.visualize import save_png

    cfg.validate()
    benches = resolve_benchmarks(cfg.mixture, cfg.root)
    empty = [f"{b.name} ({b.manifest})" for b in benches if benchmark_size(b, cfg.limit) == 0]
    if not benches or empty:  # a report over 0 samples would read as a result
        raise ValueError(
            f"nothing to evaluate in {cfg.mixture}: "
            + (f"benchmarks with 0 samples: {', '.join(empty)}" if empty else "it names no benchmarks")
        )
    ckpt = checkpoint_identity(cfg.checkpoint)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is an existing file, not a directory: name a folder for the report")
    (out / "benchmarks").mkdir(parents=True, exist_ok=True)
    report = EvalReport(cfg)
    model = flow_cfg = device = None
    for bench in benches:
        bench.bf1 = bench.bf1 or cfg.bf1_everywhere
        path = out / "benchmarks" / f"{bench.name}.json"
        fp = benchmark_fingerprint(cfg, bench, ckpt)
        cached = _cached(path, fp)
        if cached is not None:
            report.results.append(cached)
            if cfg.progress:
                print(f"eval {bench.name}: reusing the finished result {path}")
            continue
        if model is None:
            device = resolve_device(cfg.device)
            model, state = load_model_from_checkpoint(
                cfg.checkpoint,
                cfg.resolution,
                device,
                use_ema=cfg.use_ema,
                encoder_weights=cfg.encoder_weights,
            )
            flow_cfg = flow_config_from_state(state)
        result = evaluate_benchmark(model, bench, cfg, device, flow_cfg)
        result["fingerprint"] = fp
        data = json.dumps(result).encode()
        atomic_write(path, lambda f, data=data: f.write(data), fsync=False)  # lost: a rerun recomputes it
        pic = best_worst_picture(model, bench, result, cfg, device, flow_cfg)
        if pic is not None:
            save_png(out / f"{bench.name}_best3_worst3.png", pic)
        report.results.append(result)
    write_tables(report, out)
    return report
