"""`pointdit bench`: forward+backward throughput, peak memory and achieved TFLOP/s of a configuration; and
``python -m pointdit.bench``: the parameter table of every configuration against the paper's counts.

Achieved TFLOP/s uses the analytic count of ``pointdit.model.network.flops_breakdown(...)["train"]`` (real FLOPs =
2 x MAC of matmuls and attention): 3 x trunk (forward + backward) + the frozen encoder's forward only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from pointdit.model.configs import config_names, get_config
from pointdit.model.flow import FlowConfig, training_loss
from pointdit.model.network import build_model, flops_breakdown, parameter_counts


@dataclass
class BenchResult:
    config: str
    resolution: int
    batch: int
    device: str
    samples_per_s: float
    step_ms: float
    peak_mem_gb: float | None
    tflops: float

    def line(self) -> str:
        mem = f"{self.peak_mem_gb:.2f} GB" if self.peak_mem_gb is not None else "n/a (CPU)"
        return (
            f"{self.config} @ {self.resolution}px, batch {self.batch}, {self.device}: "
            f"{self.samples_per_s:.1f} samples/s ({self.step_ms:.1f} ms/step), peak memory {mem}, "
            f"{self.tflops:.2f} TFLOP/s achieved"
        )


def run_bench(
    config: str = "tiny",
    resolution: int | None = None,
    batch: int = 8,
    steps: int = 5,
    warmup: int = 2,
    device: str = "auto",
    precision: str = "bf16",
    compile: bool = False,
) -> BenchResult:
    dev = torch.device(
        "cuda" if (device == "auto" and torch.cuda.is_available()) or device == "cuda" else "cpu"
    )
    mcfg = get_config(config, **({"resolution": resolution} if resolution else {}))
    res = mcfg.resolution
    model = build_model(mcfg, device=dev)
    model.train()
    params = model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), weight_decay=0.0)
    flow = FlowConfig()
    image = torch.rand(batch, 3, res, res, device=dev)
    target = torch.randn(batch, 3, res, res, device=dev)
    weights = torch.ones(batch, res, res, device=dev)
    use_bf16 = dev.type == "cuda" and precision == "bf16"
    step_fn = training_loss
    if compile:
        model = torch.compile(model)

    def one_step() -> None:
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=use_bf16):
            loss, _ = step_fn(model, image, target, weights, flow)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(warmup):
        one_step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(steps):
        one_step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / steps
    per_sample = flops_breakdown(mcfg, res)["train"]
    peak = torch.cuda.max_memory_allocated() / 1e9 if dev.type == "cuda" else None
    return BenchResult(
        config, res, batch, str(dev), batch / dt, dt * 1e3, peak, batch * per_sample / dt / 1e12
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
