"""One GPU check, at most 8 minutes on one H100 / H200: what the trainer, sampler, evaluator and predictor do there.

    python -m pipelines.gpu_check                 # on the GPU machine: gpu-check.json + a table
    python -m pipelines.gpu_check --quick         # the same code paths on CPU, tiny model, < 3 minutes

Parts, in priority order, each behind a time guard (a part that does not fit the budget left is skipped with
a note, never cut short silently):

1. attention + precision: which SDPA kernels one bf16 training step hits (flash / efficient / cudnn / math),
   the dtypes inside the frozen encoder and the trunk, and host syncs per step (``HostReadCounter`` on any
   device, plus ``torch.cuda.set_sync_debug_mode`` on CUDA).
2. training step (the trainer's loop body: batch to device, normalise, per-sample noise, forward + backward
   with the frozen encoder, clip, AdamW, two EMAs) for B / L / H at 256 and 512 at the largest batch that fits
   (doubling, then bisection on OOM: ``find_max_batch``): samples/s, achieved TFLOP/s from the model's own count
   (``flops_breakdown``), MFU against the device's dense bf16 peak (``PEAK_BF16_TFLOPS``), peak memory.
3. inference latency at 512, batch 1, 1 and 4 Euler steps: median of 20 after warm-up, synchronised.
4. the data path: the real trainer (tiny model, procedural shards, loader workers) for N steps uninterrupted
   and as N/2 + resume, final weights compared bit for bit (in a subprocess with deterministic settings).
5. evaluation throughput (``evaluate_benchmark`` at 512, 1 step, metrics with BF1 included) and
   ``pointdit predict`` on one image.
6. ``torch.compile`` of B's training step at 256, then 512, as far as the budget allows.

The DINOv3 encoders are built from randomly initialised ``transformers`` configs of the released sizes: no
network, and timing does not depend on the weights; every model here has random weights.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves
from torch.utils.weak import WeakIdKeyDictionary

# Dense bf16 tensor-core peaks (TFLOP/s, no sparsity) of the devices we rent, matched on the CUDA device name.
# Names not listed (H100 PCIe / NVL, H200 NVL, anything else) get no peak and an MFU of n/a, not a guess.
# (label, name contains, name must not contain, TFLOP/s); the SXM H100 calls itself "NVIDIA H100 80GB HBM3".
PEAK_BF16_TFLOPS: tuple[tuple[str, str, tuple[str, ...], float], ...] = (
    ("H100 SXM", "H100", ("PCIE", "NVL"), 989.0),  # PCIe / NVL parts run lower clocks: not this peak
    ("H200", "H200", ("NVL",), 989.0),
    ("A100", "A100", (), 312.0),  # SXM and PCIe alike
)
PAPER_LATENCY_MS = {"B": 31.0, "L": 65.0, "H": 72.0}  # paper Table 2: 1 Euler step at 512, GPU not stated
RANDOM_WEIGHTS_NOTE = (
    "every model has random weights; the DINOv3 encoders are built from randomly initialised transformers "
    "configs of the released sizes (no network; timing does not depend on the weights)"
)


# ----------------------------------------------------------------------------------------------------------
# Pure parts: peaks, MFU, the batch search, the time budget
# ----------------------------------------------------------------------------------------------------------


def peak_tflops(device_name: str) -> tuple[str | None, float | None]:
    """(table entry, dense bf16 peak TFLOP/s) for a CUDA device name, or (None, None) if it is not in the table."""
    upper = device_name.upper()
    for label, needle, unless, peak in PEAK_BF16_TFLOPS:
        if needle in upper and not any(tag in upper for tag in unless):
            return label, peak
    return None, None


def mfu(achieved_tflops: float, peak: float | None) -> float | None:
    """Model FLOP utilisation: achieved / peak, both in TFLOP/s; None without a peak."""
    if peak is None or not peak > 0:
        return None
    return achieved_tflops / peak


def achieved_tflops(samples_per_s: float, flops_per_sample: float) -> float:
    return samples_per_s * flops_per_sample / 1e12


@dataclass
class BatchSearch:
    batch: int  # the largest batch that fitted (0: not even the first one)
    tried: list[tuple[int, bool]] = field(default_factory=list)
    how: str = ""


def find_max_batch(
    fits: Callable[[int], bool],
    start: int = 1,
    limit: int = 1024,
    deadline: float | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> BatchSearch:
    """The largest batch for which ``fits(batch)`` is True: double from ``start`` up to ``limit`` until it fails,
    then bisect between the last fit and the first failure down to a step of 1/8 of the fit (at most 12.5 %
    below the true largest). ``fits`` returns False on OOM (see ``oom_guard``). At ``deadline`` the search
    stops with the best batch so far and says so."""
    tried: list[tuple[int, bool]] = []

    def attempt(b: int) -> bool:
        ok = bool(fits(b))
        tried.append((b, ok))
        return ok

    def late() -> bool:
        return deadline is not None and clock() >= deadline

    if not attempt(start):
        return BatchSearch(0, tried, f"batch {start} does not fit")
    lo, hi = start, None
    while hi is None:
        if lo * 2 > limit:
            return BatchSearch(lo, tried, f"doubling from {start} reached the cap {limit} without OOM")
        if late():
            return BatchSearch(lo, tried, f"doubling from {start} stopped by the time guard at {lo}")
        if attempt(lo * 2):
            lo *= 2
        else:
            hi = lo * 2
    while hi - lo > max(1, lo // 8):
        if late():
            return BatchSearch(lo, tried, f"bisection [{lo}, {hi}) stopped by the time guard")
        mid = (lo + hi) // 2
        if attempt(mid):
            lo = mid
        else:
            hi = mid
    return BatchSearch(
        lo,
        tried,
        f"doubling from {start}, then bisection to within {max(1, lo // 8)} (fits {lo}, OOM at {hi})",
    )


def free_memory() -> None:
    """Return a failed or finished part's device memory to the allocator's pool (a no-op without CUDA)."""
    if torch.cuda.is_available():
        gc.collect()  # reference cycles can hold tensors; costs ~0.1 s, so not on the CPU
        torch.cuda.empty_cache()


def oom_guard(fn: Callable[[int], Any]) -> Callable[[int], bool]:
    """``fn(batch)`` -> True, or False when it runs out of device memory (memory freed before returning: the
    exception's frames, which hold the failed step's tensors, are gone by then)."""

    def fits(batch: int) -> bool:
        ok = True
        try:
            fn(batch)
        except torch.OutOfMemoryError:
            ok = False
        free_memory()
        return ok

    return fits


class Budget:
    """Wall-clock budget of the whole check; parts ask before they start."""

    def __init__(self, total_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock, self.start, self.total = clock, clock(), total_s
        self.skipped: list[str] = []

    def left(self) -> float:
        return self.total - (self.clock() - self.start)

    def allows(self, what: str, need_s: float) -> bool:
        if self.left() >= need_s:
            return True
        self.skipped.append(
            f"{what}: skipped, needs ~{need_s:.0f} s and {max(self.left(), 0):.0f} s were left"
        )
        return False

    def deadline(self, share_s: float) -> float:
        """A part's own deadline: ``share_s`` from now, never past the end of the budget."""
        return self.clock() + min(share_s, max(self.left(), 0.0))


# ----------------------------------------------------------------------------------------------------------
# Host reads of device tensors, counted on any device
# ----------------------------------------------------------------------------------------------------------

_READ_OPS = {torch.ops.aten._local_scalar_dense.default}  # item(), float(), int(), bool() of a tensor


class HostReadCounter(TorchDispatchMode):
    """Counts Python-side reads of device tensors: ``item()`` / ``float()`` / ``int()`` / ``bool()`` (aten's
    ``_local_scalar_dense``), ``.cpu()`` / ``.tolist()`` / ``.numpy()`` / ``.to("cpu")``, and copies from a device
    tensor into a host one. Each is a host sync on CUDA. "Device tensors" are the ones ``track`` marks (the
    model's parameters, the batch after ``to_device``) and everything computed from them, so the same count
    works on a CPU-only machine; host-side tensors that stay on the CPU under CUDA too (the loader's counters,
    Adam's step count) are not counted. ``reads`` lists (step, what, where) for each read."""

    def __init__(self) -> None:
        super().__init__()
        self.marked: WeakIdKeyDictionary = WeakIdKeyDictionary()
        self.reads: list[tuple[int, str, str]] = []
        self.step = 0
        self._saved: dict[str, Any] = {}

    def track(self, *objs: Any) -> None:
        for obj in objs:
            if isinstance(obj, torch.nn.Module):
                for t in (*obj.parameters(), *obj.buffers()):
                    self.marked[t] = True
            else:
                for t in tree_leaves(obj):
                    if isinstance(t, torch.Tensor):
                        self.marked[t] = True

    def is_device(self, t: Any) -> bool:
        return isinstance(t, torch.Tensor) and (t.device.type != "cpu" or t in self.marked)

    def _record(self, what: str) -> None:
        stack = [f for f in traceback.extract_stack()[:-2] if f.filename != __file__]
        ours = [f for f in stack if "/torch/" not in f.filename]
        sites = [f for f in (ours[-1:] + [f for f in stack if "/torch/" in f.filename][-1:])]
        where = " <- ".join(f"{Path(f.filename).name}:{f.lineno} ({f.name})" for f in reversed(sites)) or "?"
        self.reads.append((self.step, what, where))

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        inputs = [t for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor)]
        device_in = any(self.is_device(t) for t in inputs)
        if device_in and func in _READ_OPS:
            self._record("scalar read (item, float, int, bool)")
        if func is torch.ops.aten.copy_.default and not self.is_device(args[0]) and self.is_device(args[1]):
            self._record("copy to a host tensor")
        if func is torch.ops.aten._to_copy.default and device_in and _device_kw(kwargs) == "cpu":
            if args[0].device.type != "cpu":
                self._record("copy to the host")
        out = func(*args, **kwargs)
        if device_in and func is not torch.ops.aten.copy_.default:
            for t in tree_leaves(out):
                if isinstance(t, torch.Tensor):
                    self.marked[t] = True
        return out

    # .cpu() / .tolist() / .numpy() of a CPU tensor never reach the dispatcher: wrapped while counting
    def __enter__(self):
        counter = self

        def wrap(name: str) -> None:
            orig = getattr(torch.Tensor, name)
            self._saved[name] = orig

            def method(t, *a, **k):
                if counter.is_device(t):
                    counter._record(f".{name}()")
                return orig(t, *a, **k)

            setattr(torch.Tensor, name, method)

        # not .to(): on a CPU-only machine .to(x.device) and .to("cpu") are the same call (on CUDA the
        # dispatcher sees .to("cpu") of a device tensor as a copy to the host, counted above)
        for name in ("cpu", "tolist", "numpy"):
            wrap(name)
        return super().__enter__()

    def __exit__(self, *exc):
        for name, orig in self._saved.items():
            setattr(torch.Tensor, name, orig)
        self._saved.clear()
        return super().__exit__(*exc)


def _device_kw(kwargs: dict) -> str | None:
    dev = kwargs.get("device")
    return None if dev is None else torch.device(dev).type


@contextmanager
def trainer_read_counter() -> Iterator[HostReadCounter]:
    """A ``HostReadCounter`` over ``pointdit.train.trainer.train`` calls made inside the block: the model, each batch
    after ``to_device`` and each step's noise are tracked as device tensors, and ``counter.step`` is the
    trainer's step (1-based: it advances as each batch reaches the device)."""
    import pointdit.train.trainer as train_mod

    counter = HostReadCounter()
    orig = train_mod.to_device, train_mod.draw_time_and_noise, train_mod.build_model_from_config

    def to_device(batch, device):
        out = orig[0](batch, device)
        counter.step += 1
        counter.track({k: out[k] for k in ("image", "points", "valid", "sky")})
        return out

    def noise(*a, **k):
        out = orig[1](*a, **k)
        counter.track(out)
        return out

    def build_model_from_config(*a, **k):
        model = orig[2](*a, **k)
        counter.track(model)
        return model

    train_mod.to_device, train_mod.draw_time_and_noise = to_device, noise
    train_mod.build_model_from_config = build_model_from_config
    try:
        with counter:
            yield counter
    finally:
        train_mod.to_device, train_mod.draw_time_and_noise, train_mod.build_model_from_config = orig


@contextmanager
def cuda_sync_counter(step_of: Callable[[], int] = lambda: 0) -> Iterator[list[tuple[int, str]]]:
    """On CUDA: (step, message) of each synchronising call made inside the block (``set_sync_debug_mode("warn")``
    turns each into a warning; ``step_of`` says which step it fell in); nothing without CUDA."""
    found: list[tuple[int, str]] = []
    if not torch.cuda.is_available():
        yield found
        return
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        shown = warnings.showwarning

        def record(message, category, filename, lineno, file=None, line=None) -> None:
            text = str(message)
            if "synchroniz" in text.lower():
                found.append((step_of(), f"{text.splitlines()[0][:80]} at {Path(filename).name}:{lineno}"))
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = record
        torch.cuda.set_sync_debug_mode("warn")
        try:
            yield found
        finally:
            torch.cuda.set_sync_debug_mode("default")
            torch.cuda.synchronize()


# ----------------------------------------------------------------------------------------------------------
# The training step, as the trainer's loop body runs it
# ----------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------
# Attention kernels and dtypes
# ----------------------------------------------------------------------------------------------------------


class OpRecorder(TorchDispatchMode):
    """Which aten ops run (and the dtype of each SDPA call's query)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: Counter[str] = Counter()
        self.sdpa_dtypes: Counter[str] = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        self.ops[name] += 1
        if "scaled_dot_product" in name and "backward" not in name and args:
            self.sdpa_dtypes[str(args[0].dtype).replace("torch.", "")] += 1
        return func(*args, **(kwargs or {}))


def check_attention(model, dev: torch.device, res: int, bf16: bool) -> dict[str, Any]:
    """SDPA backends and dtypes of one training step (forward + backward) of ``model``."""
    model.set_resolution(res)
    model.train()
    enc_layers = model.encoder.model.model.layer if hasattr(model.encoder, "model") else []
    dtypes: dict[str, str] = {}

    def note_dtype(key: str):
        def hook(_module, _inputs, output) -> None:  # returns None: a hook's return value replaces the output
            dtypes.setdefault(key, str(output.dtype).replace("torch.", ""))

        return hook

    watched = [(model.encoder, "encoder_tokens"), (model.blocks[0].attn.qkv, "trunk_block0_qkv_out")]
    if len(enc_layers):
        watched.append((enc_layers[0].mlp, "encoder_block0_mlp_out"))
    hooks = [module.register_forward_hook(note_dtype(key)) for module, key in watched]
    step = TrainStep(model, dev, bf16)
    hb = host_batch(2, res, dev.type == "cuda")
    step(hb)  # warm-up outside the recorder
    rec = OpRecorder()
    try:
        with rec:
            step(hb)
        _sync(dev)
    finally:
        for h in hooks:
            h.remove()
        step.close()
    sdpa = {k: v for k, v in rec.ops.items() if "scaled_dot_product" in k or "flash_attention" in k}
    forward = {k: v for k, v in sdpa.items() if "backward" not in k}
    backends = sorted({_backend(k) for k in forward})
    expected = model.config.depth + (len(enc_layers) if len(enc_layers) else 0)
    attn_impl = getattr(
        getattr(getattr(model.encoder, "model", None), "config", None), "_attn_implementation", None
    )
    return {
        "resolution": res,
        "sdpa_ops": sdpa,
        "backends": backends or ["math (decomposed: no fused SDPA op seen)"],
        "sdpa_forward_calls": sum(forward.values()),
        "attention_layers": expected,
        "all_layers_fused": sum(forward.values()) == expected and "math" not in backends,
        "sdpa_query_dtypes": dict(rec.sdpa_dtypes),
        "softmax_ops": rec.ops.get("_softmax", 0),
        "encoder_attn_implementation": attn_impl,
        "dtypes": dtypes,
    }


def _backend(op: str) -> str:
    for key, label in (("flash", "flash"), ("efficient", "efficient"), ("cudnn", "cudnn"), ("math", "math")):
        if key in op:
            return label
    return op


# ----------------------------------------------------------------------------------------------------------
# Inference latency
# ----------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------
# Data: procedural shards; the data path in its own process
# ----------------------------------------------------------------------------------------------------------


def make_shards(root: Path, n: int, size: int, split: str = "train") -> Path:
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    write_raw(root / "raw", SynthConfig(n=n, size=size, seed=3, split=split), progress=False)
    convert(
        ConvertConfig("procedural", root / "raw", root / "out", shard_size=8, use_ray=False, progress=False)
    )
    return root / "out" / "manifest.parquet"


def data_path_child(
    out_json: Path,
    manifest: Path,
    work: Path,
    steps: int,
    workers: int,
    batch: int,
    device: str,
    resolution: int,
) -> None:
    """The real trainer, uninterrupted vs half + resume, on deterministic settings (run as a subprocess)."""
    import pointdit.train.trainer as train_mod
    from pointdit.train import checkpoint as ckpt
    from pointdit.train.config import load_config

    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False
    half = steps // 2

    def cfg(out: Path, max_steps: int):
        return load_config(
            Path(__file__).resolve().parent.parent / "configs" / "tiny.yaml",
            [
                f"data.source={manifest}",
                f"run.out={out}",
                f"run.max_steps={max_steps}",
                f"data.global_batch={batch}",
                f"data.num_workers={workers}",
                f"run.checkpoint_every={half}",
                f"log.every={half}",
                "log.image_every=0",
                "log.tensorboard=false",
                "log.progress=false",
                f"run.device={device}",
                "model.overrides.encoder=dinov3",
                "model.overrides.allow_random_encoder=true",
            ],
        )

    result: dict[str, Any] = {
        "steps": steps,
        "checkpoint_at": half,
        "workers": workers,
        "global_batch": batch,
    }
    nondeterministic: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # uninterrupted, with host reads counted per step (the counter slows it: not timed)
        with trainer_read_counter() as counter, cuda_sync_counter(lambda: counter.step) as syncs:
            train_mod.train(cfg(work / "full", steps))
        log_steps = {half, steps}
        per_step = Counter(s for s, _, _ in counter.reads)
        result["host_reads_at_non_log_steps"] = sum(v for s, v in per_step.items() if s not in log_steps)
        result["host_reads_at_log_steps"] = sum(v for s, v in per_step.items() if s in log_steps)
        result["host_read_sites"] = sorted({w for _, _, w in counter.reads})[:10]
        if torch.cuda.is_available():
            result["cuda_syncs_at_non_log_steps"] = sum(1 for s, _ in syncs if s not in log_steps)
            result["cuda_syncs_at_log_steps"] = sum(1 for s, _ in syncs if s in log_steps)
            result["cuda_sync_sites"] = sorted({m for _, m in syncs})[:10]
        t0 = time.perf_counter()
        train_mod.train(cfg(work / "half", half))
        t1 = time.perf_counter()
        train_mod.train(cfg(work / "half", steps), resume=True)
        t2 = time.perf_counter()
        nondeterministic = sorted(
            {
                str(w.message).splitlines()[0][:160]
                for w in caught
                if "deterministic" in str(w.message).lower()
            }
        )
    a = ckpt.load_checkpoint(work / "full" / "checkpoints" / "last.pt")
    b = ckpt.load_checkpoint(work / "half" / "checkpoints" / "last.pt")
    compared, differing, max_diff = 0, [], 0.0
    for key in ("model", "ema1", "ema2"):
        for name, va in a[key].items():
            vb = b[key][name]
            compared += 1
            if not torch.equal(va, vb):
                differing.append(f"{key}.{name}")
                max_diff = max(max_diff, float((va.float() - vb.float()).abs().max()))
    for pid, st in a["optimizer"]["state"].items():
        for k, va in st.items():
            if isinstance(va, torch.Tensor):
                compared += 1
                if not torch.equal(va, b["optimizer"]["state"][pid][k]):
                    differing.append(f"optimizer.{pid}.{k}")
    result.update(
        device=str(a["config"]["run"]["device"]),
        tensors_compared=compared,
        tensors_differing=len(differing),
        differing_examples=differing[:5],
        max_abs_diff=max_diff,
        bit_exact=not differing and a["step"] == b["step"] == steps,
        loader_state_equal=a["loader"] == b["loader"],
        first_half_s=round(t1 - t0, 2),
        resume_half_s=round(t2 - t1, 2),
        samples_per_s_first_half=round(half * batch / (t1 - t0), 1),
        nondeterministic_op_warnings=nondeterministic,
    )
    out_json.write_text(json.dumps(result, indent=1))


def run_data_path(root: Path, args, timeout: float) -> dict[str, Any]:
    manifest = make_shards(root / "dp", n=16 if args.quick else 256, size=48 if args.quick else 96)
    out = root / "data_path.json"
    env = dict(os.environ, CUBLAS_WORKSPACE_CONFIG=":4096:8", PYTHONHASHSEED="0")
    cmd = [
        sys.executable,
        "-m",
        "pipelines.gpu_check",
        "--data-path-child",
        str(out),
        str(manifest),
        str(root / "dp-runs"),
        str(args.dp_steps),
        str(args.dp_workers),
        str(args.dp_batch),
        "cpu" if args.cpu else "auto",
        str(args.dp_res),
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=Path(__file__).resolve().parent.parent,
    )
    if proc.returncode != 0 or not out.exists():
        return {"error": f"exit {proc.returncode}: {proc.stderr[-1500:]}"}
    res = json.loads(out.read_text())
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    res["settings"] = (
        "torch.use_deterministic_algorithms(True, warn_only=True), CUBLAS_WORKSPACE_CONFIG=:4096:8, "
        "cudnn.benchmark off, one process on one device"
    )
    return res


# ----------------------------------------------------------------------------------------------------------
# Evaluation and predict
# ----------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------------


def environment(dev: torch.device) -> dict[str, Any]:
    info: dict[str, Any] = {
        "device": torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else f"CPU ({platform.processor() or platform.machine()})",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "python": platform.python_version(),
        "cudnn": torch.backends.cudnn.version() if dev.type == "cuda" else None,
        "cpu_threads": torch.get_num_threads(),
    }
    if dev.type == "cuda":
        p = torch.cuda.get_device_properties(dev)
        info.update(gpu_memory_gib=round(p.total_memory / 2**30, 1), capability=f"{p.major}.{p.minor}")
    return info


def run(args) -> dict[str, Any]:
    dev = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    if dev.type == "cpu":
        torch.set_flush_denormal(True)
    budget = Budget(args.budget)
    env = environment(dev)
    label, args.peak = peak_tflops(env["device"]) if dev.type == "cuda" else (None, None)
    report: dict[str, Any] = {
        **env,
        "quick": args.quick,
        "budget_s": args.budget,
        "peak_bf16_tflops": args.peak,
        "peak_table_entry": label,
        "encoder_weights": RANDOM_WEIGHTS_NOTE,
        "flop_count": "pointdit.model.network.flops_breakdown: 2 x MAC of matmuls and attention; train = 3 x trunk + encoder",
        "attention": {},  # per model
        "train": [],
        "latency": [],
        "data_path": None,
        "eval": None,
        "predict": None,
        "notes": [],
        "skipped": budget.skipped,
    }
    names = ["tiny"] if args.quick else ["B", "L", "H"]
    resolutions = (32, 64) if args.quick else (256, 512)
    # bf16 autocast where the trainer uses it (CUDA); the attention check runs it on the CPU too (the CUDA
    # path's dtypes), the timed CPU parts run fp32 as the trainer and evaluator do there (CPU bf16 is slow)
    bf16 = dev.type == "cuda"
    work = Path(tempfile.mkdtemp(prefix="gpu-check-"))
    torch.manual_seed(0)

    def part(title: str, need_s: float, fn: Callable[..., Any], *a: Any, **k: Any) -> Any:
        if not budget.allows(title, need_s):
            return None
        try:
            return fn(*a, **k)
        except Exception as exc:  # one failing part is reported, the others still run
            report["notes"].append(f"{title}: failed: {type(exc).__name__}: {str(exc)[:300]}")
            traceback.print_exc()
            free_memory()
            return None

    # 1-3: per model, attention + dtypes, training at both resolutions, latency at the larger
    for name in names:
        share = budget.left() * (0.3 if args.quick else {"B": 0.2, "L": 0.22, "H": 0.3}[name])
        deadline = budget.deadline(share)
        model = part(f"build {name}", 5, build, name, resolutions[0], dev)
        if model is None:
            continue
        att = part(f"attention check {name}", 5, check_attention, model, dev, resolutions[-1], True)
        if att:
            report["attention"][name] = att
        for res in resolutions:
            left = deadline - time.monotonic()
            per = left / (len(resolutions) - resolutions.index(res) + 0.5)
            row = part(
                f"train {name}@{res}", 3, bench_train, model, name, res, dev, args, time.monotonic() + per
            )
            if row:
                report["train"].append(row)
        lat = part(
            f"latency {name}@{resolutions[-1]}",
            3 if args.quick else 8,
            bench_latency,
            model,
            name,
            resolutions[-1],
            dev,
            bf16,
            args.latency_runs,
        )
        report["latency"].extend(lat or [])
        del model
        free_memory()

    # 4: the data path (subprocess, deterministic)
    report["data_path"] = part(
        "data path",
        25 if args.quick else 70,
        run_data_path,
        work,
        args,
        timeout=max(30.0, budget.left() - 5),
    )
    # 5: eval + predict on the smallest paper model at the larger resolution (tiny with --quick)
    ev_name, ev_res = ("tiny", resolutions[-1]) if args.quick else ("B", 512)
    if budget.allows("eval + predict", 8 if args.quick else 40):
        model = part(f"build {ev_name}", 5, build, ev_name, ev_res, dev)
        if model is not None:
            manifest = part(
                "eval shards",
                5,
                make_shards,
                work / "ev",
                n=args.eval_images,
                size=ev_res,
                split="test",
            )
            if manifest is not None:
                report["eval"] = part(
                    "eval",
                    5,
                    bench_eval,
                    model,
                    ev_name,
                    ev_res,
                    dev,
                    manifest,
                    args.eval_images,
                    bf16,
                )
            img = (96, 128) if args.quick else (768, 1024)
            report["predict"] = part("predict", 5, bench_predict, model, ev_name, ev_res, dev, work, img)
            del model
            free_memory()
    # 6: torch.compile of B (tiny with --quick), eager batch reused
    if not args.no_compile:
        cname = "tiny" if args.quick else "B"
        for res in resolutions:
            eager = next(
                (
                    r
                    for r in report["train"]
                    if r["config"] == cname and r["resolution"] == res and r.get("batch")
                ),
                None,
            )
            if eager is None or not budget.allows(f"compile {cname}@{res}", args.compile_need):
                continue
            model = part(f"build {cname}", 5, build, cname, res, dev)
            if model is None:
                continue
            row = part(
                f"train {cname}@{res} compiled",
                5,
                bench_train,
                model,
                cname,
                res,
                dev,
                args,
                budget.deadline(args.compile_need * 1.5),
                compile=True,
                batch=eager["batch"],
            )
            if row:
                row["speedup_vs_eager"] = (
                    round(row["samples_per_s"] / eager["samples_per_s"], 3)
                    if row.get("samples_per_s") and eager.get("samples_per_s")
                    else None
                )
                report["train"].append(row)
            del model
            free_memory()
            torch._dynamo.reset()
    report["elapsed_s"] = round(args.budget - budget.left(), 1)
    report["notes"] += notes(report, dev)
    return report


def notes(report: dict[str, Any], dev: torch.device) -> list[str]:
    out = [RANDOM_WEIGHTS_NOTE]
    if dev.type != "cuda":
        out.append(
            "CPU run (--quick or no GPU): code paths only, no GPU figure; the attention check ran bf16 autocast on the "
            "CPU (the CUDA path's dtypes), the timed parts fp32 as the trainer and evaluator run there"
        )
    if report["peak_bf16_tflops"] is None and dev.type == "cuda":
        out.append(f"{report['device']} is not in the peak table: MFU n/a")
    dp = report.get("data_path") or {}
    if "bit_exact" in dp:
        out.append(
            f"data path on {dp['device']}: resumed run {'IS' if dp['bit_exact'] else 'is NOT'} bit-exact with the "
            f"uninterrupted one ({dp['tensors_differing']} of {dp['tensors_compared']} tensors differ). Expected "
            "bit-exact on one device with these settings: the same kernels on the same shapes, the loader position, "
            "the per-sample (seed, step, id) noise, fp32 weights / optimizer / EMAs restored exactly. Not bit-exact "
            "across GPU models, driver / CUDA / cuBLAS / torch versions, batch or world sizes (other GEMM tilings and "
            "reduction orders), eager vs compiled, or with deterministic algorithms off (atomic-add backward kernels, "
            "cuBLAS split-K workspaces); CPU and CUDA draw different noise (each device's own generator)."
        )
    for name, att in (report.get("attention") or {}).items():
        if not att.get("all_layers_fused"):
            out.append(
                f"attention {name}: not every layer reached a fused SDPA kernel: {att.get('backends')}"
            )
    return out


def print_table(r: dict[str, Any]) -> None:
    def f(v, fmt="{:.1f}"):
        return "n/a" if v is None else fmt.format(v)

    print(f"\n== gpu_check on {r['device']} (torch {r['torch']}, CUDA {r['cuda']}), {r['elapsed_s']} s ==")
    print(f"   {r['encoder_weights']}")
    for name, att in (r.get("attention") or {}).items():
        print(
            f"attention {name}@{att['resolution']}: SDPA {att['backends']}, {att['sdpa_forward_calls']}/"
            f"{att['attention_layers']} layers fused, queries {att['sdpa_query_dtypes']}, dtypes {att['dtypes']}"
        )
    print(
        f"\n{'train':<18}{'batch':>7}{'samples/s':>11}{'TFLOP/s':>9}{'MFU':>7}{'mem GiB':>9}{'reads/step':>11}  how"
    )
    for t in r["train"]:
        tag = f"{t['config']}@{t['resolution']}{' compiled' if t['compile'] else ''}"
        print(
            f"{tag:<18}{t.get('batch', 0):>7}{f(t.get('samples_per_s')):>11}{f(t.get('tflops'), '{:.3g}'):>9}"
            f"{f(t.get('mfu'), '{:.1%}'):>7}{f(t.get('peak_mem_gib')):>9}{f(t.get('host_reads_per_step')):>11}  "
            f"{t.get('batch_search', t.get('note', ''))}"
        )
    print(f"\n{'latency (batch 1)':<22}{'steps':>6}{'median ms':>11}{'p90 ms':>9}{'paper':>7}{'goal':>7}")
    for row in r["latency"]:
        print(
            f"{row['config'] + '@' + str(row['resolution']):<22}{row['steps']:>6}{row['median_ms']:>11.2f}"
            f"{row['p90_ms']:>9.2f}{f(row['paper_ms'], '{:.0f}'):>7}{f(row['goal_ms']):>7}"
        )
    dp = r.get("data_path")
    if dp:
        print(
            f"\ndata path: {json.dumps({k: dp.get(k) for k in ('device', 'steps', 'bit_exact', 'tensors_differing', 'host_reads_at_non_log_steps', 'samples_per_s_first_half', 'error') if k in dp})}"
        )
    for key in ("eval", "predict"):
        if r.get(key):
            print(f"{key}: {json.dumps(r[key])}")
    for s in r["skipped"]:
        print(f"SKIPPED {s}")
    for n in r["notes"]:
        print(f"note: {n}")


def parse_args(argv: list[str] | None = None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CPU, tiny model, the same code paths, < 3 minutes")
    p.add_argument("--cpu", action="store_true", help="run on the CPU even if CUDA is present")
    p.add_argument("--out", default="gpu-check.json")
    p.add_argument("--budget", type=float, default=None, help="seconds (default 450; --quick 150)")
    p.add_argument("--no-compile", action="store_true")
    p.add_argument(
        "--compile", action="store_true", help="with --quick: also torch.compile on the CPU (slow)"
    )
    p.add_argument("--data-path-child", nargs=8, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    q = args.quick
    args.budget = args.budget or (165.0 if q else 450.0)
    args.batch_start = 1 if q else 8
    args.batch_cap = 2 if q else 2048
    args.min_steps = 1 if q else 3
    args.time_s = 0.5 if q else 2.0
    args.latency_runs = 3 if q else 20  # --quick: the code path, not a figure
    args.dp_steps, args.dp_workers, args.dp_batch, args.dp_res = (4, 1, 2, 32) if q else (200, 4, 16, 64)
    args.eval_images = 2 if q else 32
    args.compile_need = 25.0 if q else 90.0  # compiling cannot be interrupted: ask for room up front
    if q:
        args.cpu = True
        args.no_compile = args.no_compile or not args.compile
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.data_path_child:
        out, manifest, work, steps, workers, batch, device, res = args.data_path_child
        data_path_child(
            Path(out), Path(manifest), Path(work), int(steps), int(workers), int(batch), device, int(res)
        )
        return 0
    if args.quick:
        torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    report = run(args)
    Path(args.out).write_text(json.dumps(report, indent=1, default=str))
    print_table(report)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
