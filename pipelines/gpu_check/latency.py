"""Inference latency: ``flow.sample`` at batch 1, 1 and 4 Euler steps, against the paper's Table 2."""

from __future__ import annotations

import statistics
import time
from typing import Any

import torch

from pipelines.gpu_check.train_step import _sync

PAPER_LATENCY_MS = {"B": 31.0, "L": 65.0, "H": 72.0}  # paper Table 2: 1 Euler step at 512, GPU not stated


def bench_latency(
    model, name: str, res: int, dev: torch.device, bf16: bool, runs: int
) -> list[dict[str, Any]]:
    """Median (and p90) ms of ``flow.sample`` at batch 1, encoder included, for 1 and 4 Euler steps."""
    from pointdit.model.flow import sample
    from pointdit.train.batch import image_to_float

    model.set_resolution(res)
    model.eval()
    img = torch.randint(0, 256, (1, 3, res, res), dtype=torch.uint8).to(dev)
    out = []
    for steps in (1, 4):

        def once(steps: int = steps) -> None:
            with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=bf16):
                sample(model, image_to_float(img), steps=steps, init="zeros")

        for _ in range(3):
            once()
        times = []
        for _ in range(runs):
            _sync(dev)
            t0 = time.perf_counter()
            once()
            _sync(dev)
            times.append((time.perf_counter() - t0) * 1e3)
        times.sort()
        med = statistics.median(times)
        paper = PAPER_LATENCY_MS.get(name) if steps == 1 and res == 512 else None
        out.append(
            {
                "config": name,
                "resolution": res,
                "steps": steps,
                "runs": runs,
                "median_ms": round(med, 2),
                "p90_ms": round(times[min(len(times) - 1, int(0.9 * len(times)))], 2),
                "paper_ms": paper,
                "vs_paper": round(med / paper, 3) if paper else None,
                "goal_ms": round(paper / 3, 1) if paper else None,
            }
        )
    return out
