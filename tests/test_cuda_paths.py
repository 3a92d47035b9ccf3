"""The CUDA code paths, covered on the CPU where torch allows: bf16 autocast through the real trainer and
evaluator, torch.compile (slow), the batch widened on the device, and no host reads in the training step.

The trainer and the evaluator turn autocast on for the device types in ``BF16_AUTOCAST_DEVICES`` (CUDA only:
CPU bf16 matmuls are slow); adding "cpu" runs their CUDA branch, the same lines, on this machine.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
import torch

import pointdit.evaluate.runner as evaluate_mod
import pointdit.train.trainer as train_mod
from pipelines.gpu_check import trainer_read_counter
from pointdit.train.config import load_config
from pointdit.train.trainer import train
from tests.fixtures.shards import procedural_dataset

ROOT = Path(__file__).resolve().parent.parent
STEPS = 3


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cuda_paths")
    out = {}
    for split, n in (("train", 8), ("test", 3)):
        out[split] = procedural_dataset(root / split, n=n, seed=2, split=split) / "manifest.parquet"
    out["runs"] = root / "runs"
    return out


def _cfg(data: dict[str, Path], name: str, steps: int = STEPS, **extra: str):
    overrides = {
        "data.source": str(data["train"]),
        "run.out": str(data["runs"] / name),
        "run.max_steps": str(steps),
        "model.resolution": "32",
        "data.global_batch": "2",
        "data.num_workers": "0",
        "run.checkpoint_every": str(steps),
        "log.every": "1",
        "log.image_every": "0",
        "log.tensorboard": "false",
        "log.progress": "false",
        "optim.blr": "1e-2",
        "optim.warmup_epochs": "0",
        "run.precision": "bf16",
        "model.overrides.encoder": "dinov3",  # the frozen (random) tiny DINOv3: the encoder under autocast too
        "model.overrides.allow_random_encoder": "true",
        **extra,
    }
    return load_config(ROOT / "configs" / "tiny.yaml", [f"{k}={v}" for k, v in overrides.items()])


def _observed_train(cfg, monkeypatch, autocast_cpu: bool) -> dict:
    """Train, recording the batch before and after ``to_device`` and the dtypes inside the model."""
    seen: dict = {"host": [], "device": [], "dtypes": Counter()}
    orig_to, orig_build = train_mod.to_device, train_mod.build_model_from_config

    def to_device(batch, device):
        out = orig_to(batch, device)
        seen["host"].append({k: batch[k] for k in ("image", "points")})
        seen["device"].append({k: out[k] for k in ("image", "points")})
        return out

    def build(*a, **k):
        model = orig_build(*a, **k)
        enc_block = model.encoder.model.model.layer[0].mlp
        for module, key in ((model.blocks[0].attn.qkv, "trunk"), (enc_block, "encoder")):
            module.register_forward_hook(lambda m, i, o, key=key: seen["dtypes"].update([(key, o.dtype)]))

        def encoder_input(_module, args) -> None:  # None: a hook's return value would replace the input
            seen.setdefault("encoder_input", (args[0].dtype, float(args[0].min()), float(args[0].max())))

        model.encoder.register_forward_pre_hook(encoder_input)
        return model

    monkeypatch.setattr(train_mod, "to_device", to_device)
    monkeypatch.setattr(train_mod, "build_model_from_config", build)
    if autocast_cpu:
        monkeypatch.setattr(train_mod, "BF16_AUTOCAST_DEVICES", ("cuda", "cpu"))
    seen["result"] = train(cfg)
    monkeypatch.undo()
    return seen


@pytest.fixture(scope="module")
def runs(data):
    mp = pytest.MonkeyPatch()
    try:
        fp32 = _observed_train(_cfg(data, "fp32"), mp, autocast_cpu=False)
        bf16 = _observed_train(_cfg(data, "bf16"), mp, autocast_cpu=True)
    finally:
        mp.undo()
    return {"fp32": fp32, "bf16": bf16}


def _logged(seen: dict, key: str) -> list[float]:
    rows = (seen["result"].run_dir / "log.jsonl").read_text().splitlines()
    return [json.loads(row)[key] for row in rows]


def test_bf16_autocast_training_is_finite_and_close_to_fp32(runs) -> None:
    """Same seed, batches and noise: only the arithmetic differs. The first loss is exactly equal (the head is
    zero-initialised, so x_hat = 0 in any precision); the gradients are not: bf16 keeps 8 significant bits
    (2^-9 = 0.2 % relative rounding per value), and a norm over ~3M gradient entries averages that down, so
    the logged grad norms agree within 1 % (measured: 2e-4) and the later losses, after updates of lr ~8e-5
    from those gradients, within 0.1 % (measured: 7e-6). Equal grad norms would mean autocast never ran."""
    a, b = runs["fp32"]["result"].losses, runs["bf16"]["result"].losses
    assert len(a) == len(b) == STEPS
    assert all(torch.isfinite(torch.tensor(b)))
    assert b[0] == a[0]
    assert b == pytest.approx(a, rel=1e-3)
    ga, gb = _logged(runs["fp32"], "grad_norm"), _logged(runs["bf16"], "grad_norm")
    assert len(gb) == STEPS and all(torch.isfinite(torch.tensor(gb))) and min(gb) > 0
    assert gb == pytest.approx(ga, rel=0.01)
    assert ga != gb  # autocast really changed the arithmetic (the patch reached the trainer's branch)
    # bf16 where it is meant: the trunk's matmuls and the frozen encoder's blocks; fp32 without autocast
    assert set(runs["bf16"]["dtypes"]) == {("trunk", torch.bfloat16), ("encoder", torch.bfloat16)}
    assert set(runs["fp32"]["dtypes"]) == {("trunk", torch.float32), ("encoder", torch.float32)}


def test_trainer_widens_the_loader_batch_on_the_device(runs) -> None:
    """uint8 image / float16 points cross the loader; the trainer widens them after the copy (to_device)."""
    seen = runs["fp32"]
    assert len(seen["host"]) == STEPS
    for host, dev in zip(seen["host"], seen["device"]):
        assert host["image"].dtype == torch.uint8 and host["points"].dtype == torch.float16
        assert dev["image"].dtype == torch.float32 and dev["points"].dtype == torch.float32
        assert torch.equal(dev["image"], host["image"].float() / 255)
        assert torch.equal(dev["points"], host["points"].float())  # exact: every float16 is a float32
    dtype, lo, hi = seen["encoder_input"]  # what the frozen encoder was fed
    assert dtype == torch.float32 and 0.0 <= lo and hi <= 1.0


def test_bf16_eval_metrics_close_to_fp32(data, runs, monkeypatch) -> None:
    """The evaluator's CUDA branch (autocast around the sampler, metrics in float64) on the CPU. Predictions
    differ by bf16 rounding (0.2 % relative per value); Rel, a mean over ~1000 pixels, moves by ~1e-4
    (allowed 2e-3); delta1 and BF1 count thresholded pixels, each flip 1/1024 of a 32x32 map: allowed 0.01
    (10 pixels; measured: at most 1)."""
    from pointdit.evaluate.runner import Benchmark, EvalConfig, evaluate_benchmark
    from pointdit.loading import load_model_from_checkpoint

    ckpt = runs["fp32"]["result"].run_dir / "checkpoints" / "last.pt"
    model, _ = load_model_from_checkpoint(ckpt, device="cpu", use_ema=False)
    bench = Benchmark("procedural", data["test"], bf1=True)

    def scores(precision: str) -> dict:
        cfg = EvalConfig(
            checkpoint=str(ckpt), resolution=32, batch_size=3, progress=False, precision=precision
        )
        return evaluate_benchmark(model, bench, cfg, torch.device("cpu"))["per_sample"]

    fp32 = scores("fp32")
    monkeypatch.setattr(evaluate_mod, "BF16_AUTOCAST_DEVICES", ("cuda", "cpu"))
    bf16 = scores("bf16")
    assert len(fp32) == len(bf16) == 3
    differ = False
    for a, b in zip(fp32, bf16):
        ma, mb = a["zeros-1step"], b["zeros-1step"]
        for key in ("rel_p", "rel_d"):
            assert torch.isfinite(torch.tensor(mb[key])) and mb[key] == pytest.approx(ma[key], abs=2e-3)
        for key in ("delta1_p", "delta1_d", "bf1"):
            assert mb[key] == pytest.approx(ma[key], abs=0.01)
        differ |= ma != mb
    assert differ  # bf16 really ran


def test_bf16_predict_close_to_fp32(runs, monkeypatch) -> None:
    """`pointdit predict`'s CUDA branch (bf16 autocast around the sampler, as eval) on the CPU: the normalised
    points move by bf16 rounding only (measured ~1e-3 of their scale; allowed 1e-2), finite, and not equal."""
    import numpy as np

    import pointdit.predict as predict_mod
    from pointdit.loading import load_model_from_checkpoint
    from pointdit.predict import predict_image

    ckpt = runs["fp32"]["result"].run_dir / "checkpoints" / "last.pt"
    model, _ = load_model_from_checkpoint(ckpt, device="cpu", use_ema=False)
    image = np.random.default_rng(0).integers(0, 256, (24, 40, 3), dtype=np.uint8)
    fp32 = predict_image(model, image)["points"]
    monkeypatch.setattr(predict_mod, "BF16_AUTOCAST_DEVICES", ("cuda", "cpu"))
    bf16 = predict_image(model, image)["points"]
    assert bf16.dtype == np.float32 and np.isfinite(bf16).all()
    scale = float(np.abs(fp32).max())
    assert scale > 0 and np.abs(bf16 - fp32).max() <= 1e-2 * scale
    assert not np.array_equal(bf16, fp32)  # autocast really ran


def test_no_host_reads_in_the_training_step_except_at_log_steps(data) -> None:
    """Reading a device tensor on the host (item(), float(), .cpu(), .tolist(), a copy to a host tensor) makes
    the CPU wait for the GPU. The real loop may do it only where it logs and checkpoints (here the last step);
    the counter (pipelines.gpu_check.HostReadCounter) tracks the tensors that live on the device under CUDA,
    so it works on the CPU. It does see the log step's reads: the counting itself is checked."""
    steps = 4
    cfg = _cfg(data, "reads", steps=steps, **{"log.every": str(steps), "run.checkpoint_every": str(steps)})
    with trainer_read_counter() as counter:
        train(cfg)
    per_step = Counter(s for s, _, _ in counter.reads)
    assert counter.step == steps
    at_other_steps = [r for r in counter.reads if r[0] != steps]
    assert not at_other_steps, at_other_steps
    assert per_step[steps] > 0  # the log step's float() of the loss and grad norm, the checkpoint's .cpu()


@pytest.mark.slow
def test_compiled_model_matches_eager() -> None:
    """torch.compile of the training forward (FlowLoss, as run.compile=true does) on the CPU: loss and gradients
    agree with eager to float32 round-off (inductor reorders reductions and fuses elementwise ops)."""
    from pointdit.model.configs import get_config
    from pointdit.model.flow import FlowConfig
    from pointdit.model.network import build_model
    from pointdit.train.trainer import FlowLoss, draw_time_and_noise

    torch.manual_seed(0)
    model = build_model(get_config("tiny", resolution=32))
    with (
        torch.no_grad()
    ):  # a fresh model has a zero head: perturb so that every output and gradient is non-trivial
        for p in model.trainable_parameters():
            p.add_(0.02 * torch.randn_like(p))
    module = FlowLoss(model, FlowConfig(rel_origin="centroid"))
    g = torch.Generator().manual_seed(1)
    image, target = torch.rand(2, 3, 32, 32, generator=g), torch.randn(2, 3, 32, 32, generator=g)
    weights = torch.ones(2, 32, 32)
    t, eps = draw_time_and_noise(["a", "b"], (3, 32, 32), 0, 0, module.flow, torch.device("cpu"))

    def run(fn):
        model.zero_grad(set_to_none=True)
        loss, _ = fn(image, target, weights, t, eps)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in model.trainable_parameters()]

    from torch._dynamo.utils import counters

    eager_loss, eager_grads = run(module)
    counters.clear()
    compiled_loss, compiled_grads = run(torch.compile(module))
    assert counters["stats"]["unique_graphs"] >= 1  # really compiled, not an eager fallback
    torch.testing.assert_close(compiled_loss, eager_loss, rtol=1e-5, atol=1e-6)
    for a, b in zip(compiled_grads, eager_grads):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    with torch.no_grad():
        x_eager = model(target, t, image=image)
        x_compiled = torch.compile(model)(target, t, image=image)
    torch.testing.assert_close(x_compiled, x_eager, rtol=1e-5, atol=1e-5)
