"""Evaluation throughput (``evaluate_benchmark``, all metrics) and ``pointdit predict`` end to end on one image."""

from __future__ import annotations

import statistics
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from pipelines.gpu_check.train_step import _sync


def bench_eval(
    model, name: str, res: int, dev: torch.device, manifest: Path, n: int, bf16: bool
) -> dict[str, Any]:
    """``evaluate_benchmark`` on ``n`` procedural images: 1 step, zeros init, all metrics (BF1 on)."""
    from pointdit.evaluate.runner import Benchmark, EvalConfig, evaluate_benchmark

    model.set_resolution(res)
    model.eval()
    cfg = EvalConfig(
        checkpoint="(in memory)",
        resolution=res,
        steps=(1,),
        limit=n,
        batch_size=4,
        progress=False,
        precision="bf16" if bf16 else "fp32",
    )
    bench = Benchmark("procedural", manifest, bf1=True)
    _sync(dev)
    t0 = time.perf_counter()
    out = evaluate_benchmark(model, bench, cfg, dev)
    _sync(dev)
    wall = time.perf_counter() - t0
    return {
        "config": name,
        "resolution": res,
        "images": out["n"],
        "batch_size": cfg.batch_size,
        "images_per_s": round(out["n"] / wall, 2),
        "wall_s": round(wall, 2),
        "network_ms_per_image": out["ms_per_image"].get("1"),
        "metrics": "rel/delta1 points+depth, BF1",
        "precision": cfg.precision,
    }


def bench_predict(
    model, name: str, res: int, dev: torch.device, root: Path, image_size: tuple[int, int]
) -> dict[str, Any]:
    """`pointdit predict` (the CLI, end to end: checkpoint load, model build, predict, files) on one image."""
    import numpy as np
    from PIL import Image

    import pointdit.predict as predict_mod
    from pointdit.cli import main as cli_main
    from pointdit.predict import predict_image
    from pointdit.train import checkpoint as ckpt

    state = {
        "model": {k: v.detach().cpu() for k, v in model.trainable_state_dict().items()},
        "ema1": {},
        "ema2": {},
        "optimizer": {},
        "step": 0,
        "loader": {},
        "rng": ckpt.rng_state(),
        "config": {"model": {"encoder_weights": None}},
        "model_config": model.config.to_dict(),
    }
    path = ckpt.save_checkpoint(root / "predict-ckpt", state)
    h, w = image_size
    rng = np.random.default_rng(0)
    img = (np.linspace(0, 255, w)[None, :, None] * 0.6 + rng.integers(0, 100, (h, w, 3))).astype(np.uint8)
    Image.fromarray(img).save(root / "photo.png")
    argv = [
        "predict",
        str(root / "photo.png"),
        "--checkpoint",
        str(path),
        "--out",
        str(root / "pred"),
        "--no-ema",
        "--resolution",
        str(res),
        "--device",
        dev.type,
    ]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = cli_main(argv)
    wall = time.perf_counter() - t0
    model.set_resolution(res)
    model.eval()
    predict_image(model, img, device=dev)  # warm
    times = []
    for _ in range(3):
        _sync(dev)
        t1 = time.perf_counter()
        predict_image(model, img, device=dev)
        _sync(dev)
        times.append((time.perf_counter() - t1) * 1e3)
    return {
        "config": name,
        "resolution": res,
        "image": f"{w}x{h} synthetic (no photo offline)",
        "exit_code": rc,
        "cli_wall_s": round(wall, 2),
        "predict_image_ms": round(statistics.median(times), 1),
        "outputs": sorted(p.name for p in (root / "pred").iterdir()),
        "precision": "bf16 autocast" if dev.type in predict_mod.BF16_AUTOCAST_DEVICES else "fp32",
    }
