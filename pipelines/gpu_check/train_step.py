"""The training step, as the trainer's loop body runs it, on a fixed host batch; its timing at the largest batch
that fits (samples/s, TFLOP/s, MFU, peak memory, host reads per step)."""

from __future__ import annotations

import time
import warnings
from typing import Any

import torch

from pipelines.gpu_check.budget import achieved_tflops, find_max_batch, free_memory, mfu, oom_guard
from pipelines.gpu_check.counters import HostReadCounter, cuda_sync_counter


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def host_batch(batch: int, res: int, pin: bool, seed: int = 0) -> dict[str, Any]:
    """A batch in the loader's contract (uint8 image, float16 points, bool masks), pinned like the DataLoader's."""
    g = torch.Generator().manual_seed(seed)
    z = 1.0 + 4.0 * torch.rand(batch, 1, res, res, generator=g)
    xy = (torch.rand(batch, 2, res, res, generator=g) - 0.5) * z
    out = {
        "image": torch.randint(0, 256, (batch, 3, res, res), generator=g, dtype=torch.uint8),
        "points": torch.cat([xy, z], 1).half(),
        "valid": torch.rand(batch, res, res, generator=g) > 0.1,
        "sky": torch.zeros(batch, res, res, dtype=torch.bool),
        "id": [f"s{i}" for i in range(batch)],
    }
    if pin:
        for k in ("image", "points", "valid", "sky"):
            out[k] = out[k].pin_memory()
    return out


class TrainStep:
    """The loop body of ``pointdit.train.trainer._train`` without logging, on a fixed host batch per call."""

    def __init__(self, model, dev: torch.device, bf16: bool, compile: bool = False) -> None:
        from pointdit.model.flow import FlowConfig
        from pointdit.train.ema import EMA
        from pointdit.train.trainer import FlowLoss, build_optimizer

        self.model, self.dev, self.bf16 = model, dev, bf16
        self.loss_module = FlowLoss(model, FlowConfig())
        self.forward = torch.compile(self.loss_module) if compile else self.loss_module
        named = model.trainable_named_parameters()
        self.params = [p for _, p in named]
        self.opt = build_optimizer(self.params, (0.9, 0.95), 0.0, lr=1e-4)  # the trainer's (fused on CUDA)
        self.ema1, self.ema2 = EMA(named, 0.9999), EMA(named, 0.9996)
        self.step_index = 0
        self.on_device: dict[str, Any] | None = None  # the last batch after to_device (HostReadCounter)

    def __call__(self, batch: dict[str, Any]) -> torch.Tensor:
        from pointdit.model.flow import camera_in_normalized_frame
        from pointdit.model.normalize import normalize_points
        from pointdit.train.batch import to_device
        from pointdit.train.trainer import draw_time_and_noise

        self.on_device = on = to_device(batch, self.dev)
        norm = normalize_points(on["points"], on["valid"], on["sky"])
        t, eps = draw_time_and_noise(
            list(batch["id"]),
            tuple(on["points"].shape[1:]),
            0,
            self.step_index,
            self.loss_module.flow,
            self.dev,
        )
        with torch.autocast(device_type=self.dev.type, dtype=torch.bfloat16, enabled=self.bf16):
            camera = camera_in_normalized_frame(norm.centroid, norm.scale)
            loss, terms = self.forward(on["image"], norm.points, norm.weights, t, eps, camera)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, float("inf"))
        self.opt.step()
        self.ema1.update(self.params)
        self.ema2.update(self.params)
        self.step_index += 1
        return terms["loss"]

    def close(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        self.opt.state.clear()
        self.ema1.shadow.clear()
        self.ema2.shadow.clear()


def build(name: str, res: int, dev: torch.device):
    """A PointDiT on ``dev`` (random weights; the DINOv3 encoder from its config, built on the device)."""
    from pointdit.model.configs import get_config
    from pointdit.model.network import build_model

    overrides: dict[str, Any] = {"resolution": res}
    if name == "tiny":
        overrides["encoder"] = "dinov3"  # the frozen 4-layer "tiny-test" DINOv3: the paper's encoder path
    cfg = get_config(name, **overrides)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*built without weights.*")
        with torch.device(dev):
            return build_model(cfg, device=dev)


def time_steps(
    step: TrainStep, batch: dict, dev: torch.device, min_steps: int, max_s: float
) -> tuple[int, float]:
    """(steps, seconds) of at least ``min_steps`` synchronised steps, more while under ``max_s``."""
    _sync(dev)
    t0, n, chunk = time.perf_counter(), 0, min_steps
    while True:  # synchronised only between chunks: inside one the host queues steps ahead, as in training
        for _ in range(chunk):
            step(batch)
        n += chunk
        _sync(dev)
        elapsed = time.perf_counter() - t0
        if elapsed >= max_s or n >= 50:
            return n, elapsed
        chunk = max(1, min(50 - n, int(n * (max_s - elapsed) / elapsed)))


def bench_train(
    model,
    name: str,
    res: int,
    dev: torch.device,
    args,
    deadline: float,
    compile: bool = False,
    batch: int | None = None,
) -> dict[str, Any]:
    """Largest batch, samples/s, TFLOP/s, MFU, peak memory and host syncs per step of one configuration."""
    from pointdit.model.network import flops_breakdown

    model.set_resolution(res)
    model.train()
    bf16 = dev.type == "cuda"  # the CPU trains in fp32, as the trainer does (BF16_AUTOCAST_DEVICES)
    step = TrainStep(model, dev, bf16, compile=compile)
    row: dict[str, Any] = {"config": name, "resolution": res, "compile": compile}
    t_setup = time.perf_counter()
    try:
        if batch is None:

            def attempt(b: int) -> None:
                hb = host_batch(b, res, dev.type == "cuda")
                for _ in range(2):  # the second step runs with the optimizer state allocated
                    step(hb)
                _sync(dev)

            search = find_max_batch(
                oom_guard(attempt),
                start=args.batch_start,
                limit=args.batch_cap,
                deadline=time.monotonic() + 0.6 * max(0.0, deadline - time.monotonic()),  # the rest: timing
            )
            row.update(batch=search.batch, batch_search=search.how, batch_tries=search.tried)
            batch = search.batch
        else:
            row.update(batch=batch, batch_search="the eager run's batch")
            t0 = time.perf_counter()
            oom_guard(lambda b: [step(host_batch(b, res, dev.type == "cuda")) for _ in range(2)])(batch)
            row["compile_warmup_s"] = round(time.perf_counter() - t0, 1)
        if not batch:
            row["note"] = "does not fit at the smallest batch"
            return row
        hb = host_batch(batch, res, dev.type == "cuda", seed=1)
        try:
            step(hb)
            _sync(dev)
            if dev.type == "cuda":
                torch.cuda.reset_peak_memory_stats(dev)
            n, dt = time_steps(
                step, hb, dev, args.min_steps, max(1.0, min(args.time_s, deadline - time.monotonic()))
            )
        except torch.OutOfMemoryError:  # fragmentation after the search: report it rather than guess lower
            row["note"] = f"OOM when timing at batch {batch} after the search"
            return row
        flops = flops_breakdown(model.config, res)["train"]
        sps = n * batch / dt
        tf = achieved_tflops(sps, flops)
        row.update(
            steps_timed=n,
            step_ms=round(dt / n * 1e3, 2),
            samples_per_s=round(sps, 2),
            train_flops_per_sample=flops,
            tflops=float(f"{tf:.4g}"),
            mfu=None if args.peak is None else float(f"{mfu(tf, args.peak):.4g}"),
            peak_mem_gib=round(torch.cuda.max_memory_allocated(dev) / 2**30, 2)
            if dev.type == "cuda"
            else None,
            setup_s=round(time.perf_counter() - t_setup - dt, 1),
        )
        counter = HostReadCounter()
        # Adam's "step" counts: host scalars on the CPU path, device tensors read on the device when fused: not tracked
        counter.track(model, hb, [v for st in step.opt.state.values() for k, v in st.items() if k != "step"])
        with cuda_sync_counter() as syncs:
            for _ in range(2):
                if compile:  # a dispatch mode around a compiled graph would recompile it: syncs only
                    step(hb)
                    continue
                with counter:
                    step(hb)
        row["host_reads_per_step"] = None if compile else len(counter.reads) / 2
        row["cuda_syncs_per_step"] = len(syncs) / 2 if dev.type == "cuda" else None
        if counter.reads or syncs:
            row["host_read_sites"] = sorted({w for _, _, w in counter.reads} | {m for _, m in syncs})[:8]
        return row
    finally:
        step.close()
        free_memory()
