"""`pointdit bench`: samples/s, peak memory and achieved TFLOP/s of the trainer's own step for a model; and
``python -m pointdit.bench``: the parameter table of every configuration against the paper's counts.

The timed step is ``pointdit.train.trainer.train_step``, the training loop's body itself (batch to the
device, normalisation, per-sample t and noise, forward and backward, clipping, AdamW, both EMAs), on a fixed
batch in the loader's contract (uint8 image, float16 points, masks): a bench that times a copy of the step
drifts from the trainer (it once called the loss without the camera that ``flow.rel_origin='camera'`` needs).
The optimizer, EMAs and flow settings are the trainer's defaults (``TrainConfig``).

Achieved TFLOP/s uses the analytic count of ``pointdit.model.network.flops_breakdown(...)["train"]`` (real FLOPs =
2 x MAC of matmuls and attention): 3 x trunk (forward + backward) + the frozen encoder's forward only.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from pointdit.model.configs import config_names, get_config
from pointdit.model.network import build_model, flops_breakdown, parameter_counts

if TYPE_CHECKING:
    from pointdit.model.configs import ModelConfig
    from pointdit.train.config import TrainConfig


@dataclass
class BenchResult:
    model: str
    resolution: int
    batch: int
    device: str
    samples_per_s: float
    step_ms: float
    peak_mem_gb: float | None
    tflops: float
    loss: float  # the last timed step's loss (finite, or the bench is timing a broken step)

    def line(self) -> str:
        mem = f"{self.peak_mem_gb:.2f} GB" if self.peak_mem_gb is not None else "n/a (CPU)"
        return (
            f"{self.model} @ {self.resolution}px, batch {self.batch}, {self.device}: "
            f"{self.samples_per_s:.1f} samples/s ({self.step_ms:.1f} ms/step), peak memory {mem}, "
            f"{self.tflops:.2f} TFLOP/s achieved (the trainer's step; loss {self.loss:.4f})"
        )


def contract_batch(batch: int, res: int, seed: int = 0) -> dict[str, Any]:
    """A loader batch (``datakit.load.batching``'s contract): uint8 image, float16 points in front of the
    camera, 90 % valid pixels, no sky, sample ids."""
    g = torch.Generator().manual_seed(seed)
    z = 1.0 + 4.0 * torch.rand(batch, 1, res, res, generator=g)
    xy = (torch.rand(batch, 2, res, res, generator=g) - 0.5) * z
    return {
        "image": torch.randint(0, 256, (batch, 3, res, res), generator=g, dtype=torch.uint8),
        "points": torch.cat([xy, z], 1).half(),
        "valid": torch.rand(batch, res, res, generator=g) > 0.1,
        "sky": torch.zeros(batch, res, res, dtype=torch.bool),
        "id": [f"bench-{i}" for i in range(batch)],
    }


def run_bench(
    model: str = "tiny",
    resolution: int | None = None,
    batch: int = 8,
    steps: int = 5,
    warmup: int = 2,
    device: str = "auto",
    precision: str = "bf16",
    compile: bool = False,
) -> BenchResult:
    """Time ``steps`` calls of the trainer's ``train_step`` after ``warmup`` untimed ones."""
    if steps < 1 or warmup < 0:
        raise ValueError(f"steps={steps}, warmup={warmup}: expected steps >= 1 and warmup >= 0")
    from pointdit.train.config import TrainConfig
    from pointdit.train.trainer import cpu_threads, seed_globals

    dev = torch.device(
        "cuda" if (device == "auto" and torch.cuda.is_available()) or device == "cuda" else "cpu"
    )
    mcfg = get_config(model, **({"resolution": resolution} if resolution else {}))
    cfg = TrainConfig()  # the trainer's defaults: betas, weight decay, EMA decays, flow, clipping
    seed_globals(cfg.run.seed, dev)  # as the trainer starts (on the CPU: denormals flushed)
    threads = torch.get_num_threads()
    torch.set_num_threads(cpu_threads(dev, threads))  # the trainer's intra-op threads
    try:
        return _timed(model, mcfg, dev, cfg, batch, steps, warmup, precision == "bf16", compile)
    finally:
        torch.set_num_threads(threads)


def _timed(
    name: str,
    mcfg: ModelConfig,
    dev: torch.device,
    cfg: TrainConfig,
    batch: int,
    steps: int,
    warmup: int,
    bf16: bool,
    compile: bool,
) -> BenchResult:
    """Build the trainer's parts for ``mcfg`` (defaults from ``cfg``) and time its step."""
    from pointdit.train.ema import EMA
    from pointdit.train.state import OptimizerPart
    from pointdit.train.trainer import BF16_AUTOCAST_DEVICES, FlowLoss, StepParts, build_optimizer, train_step

    res = mcfg.resolution
    with warnings.catch_warnings():  # a DINOv3 encoder built from its config: timing needs no weights
        warnings.filterwarnings("ignore", message=".*built without weights.*")
        net = build_model(mcfg, device=dev)
    net.train()
    named = net.trainable_named_parameters()
    params = [p for _, p in named]
    forward = FlowLoss(net, cfg.flow)
    parts = StepParts(
        forward=torch.compile(forward) if compile else forward,
        optimizer=OptimizerPart(build_optimizer(params, tuple(cfg.optim.betas), cfg.optim.weight_decay)),
        params=params,
        emas=tuple(EMA(named, d) for d in cfg.optim.ema_decays),
        flow=cfg.flow,
        seed=cfg.run.seed,
        device=dev,
        use_bf16=dev.type in BF16_AUTOCAST_DEVICES and bf16,
        clip=cfg.optim.grad_clip or float("inf"),
    )
    host = contract_batch(batch, res)
    if dev.type == "cuda":
        host = {k: v.pin_memory() if isinstance(v, torch.Tensor) else v for k, v in host.items()}
    lr = 1e-4
    for i in range(warmup):
        train_step(parts, host, i, lr)
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for i in range(steps):
        out = train_step(parts, host, warmup + i, lr)
    loss = float(out.terms["loss"])  # the one host read: after the timed steps' kernels are queued
    dt = (time.perf_counter() - t0) / steps
    per_sample = flops_breakdown(mcfg, res)["train"]
    peak = torch.cuda.max_memory_allocated() / 1e9 if dev.type == "cuda" else None
    return BenchResult(
        name, res, batch, str(dev), batch / dt, dt * 1e3, peak, batch * per_sample / dt / 1e12, loss
    )


def parameter_table() -> str:
    """Trainable / encoder / total parameters of every named configuration beside the paper's counts."""
    rows = [
        f"{'config':<6} {'trunk (trainable)':>18} {'encoder':>10} {'total':>10} {'paper':>8} {'gap':>7}",
    ]
    for name in config_names():
        cfg = get_config(name)
        counts = parameter_counts(build_model(cfg, device="meta"))
        paper = f"{cfg.paper_params_m:,.0f}M" if cfg.paper_params_m else "-"
        gap = f"{100 * (counts['total'] / 1e6 / cfg.paper_params_m - 1):+.2f}%" if cfg.paper_params_m else "-"
        rows.append(
            f"{name:<6} {counts['trainable'] / 1e6:>17.2f}M {counts['encoder'] / 1e6:>9.2f}M "
            f"{counts['total'] / 1e6:>9.2f}M {paper:>8} {gap:>7}"
        )
    rows.append(
        "(trunk = everything the optimiser and EMAs see; the tiny encoder is its trainable linear embed)"
    )
    return "\n".join(rows)


if __name__ == "__main__":
    print(parameter_table())
