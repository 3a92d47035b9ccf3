"""The trainer: prepared shards -> checkpoints, the same code on one CPU or under ``torchrun`` on many GPUs.

The loop fits on a screen (nanoGPT style); each concern lives in its own module: configuration
(``train_config``), process groups and wrapping (``distributed``), averages (``ema``), atomic checkpoints
(``checkpoint``), pictures (``visualize``). Exact resume rests on two facts: the loader's sample sequence is
a pure function of (source, seed, step), and the flow's noise and time of every sample are drawn from a
generator seeded by (seed, step, sample id), so nothing but the step has to be restored for the data and the
randomness; the weights, both EMAs and the optimizer come from the checkpoint.

Under ``run.parallel=fsdp`` (see ``distributed``) the parameters, the optimizer state and both EMAs are the
ranks' shards; a checkpoint is gathered into the same single file as under DDP, so either reads the other's.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pointdit import checkpoint as ckpt
from pointdit.batch import to_device
from pointdit.configs import get_config
from pointdit.distributed import (
    DistInfo,
    all_reduce_mean,
    all_reduce_sum_int,
    barrier,
    cleanup,
    full_tensor,
    gather_model_state_dict,
    gather_optimizer_state_dict,
    init_distributed,
    is_fsdp,
    load_model_state_dict,
    load_optimizer_state_dict,
    unwrap,
    wrap_model,
)
from pointdit.ema import EMA
from pointdit.flow import FlowConfig, camera_in_normalized_frame, training_loss
from pointdit.model import PointDiT, build_model, flops_breakdown
from pointdit.normalize import normalize_points
from pointdit.train_config import TrainConfig

# Device types on which run.precision="bf16" turns bf16 autocast on. Not the CPU: without AMX its bf16 matmuls
# are slower than fp32. Tests add "cpu" to run the CUDA path's mixed precision through this same loop.
BF16_AUTOCAST_DEVICES: tuple[str, ...] = ("cuda",)


class FlowLoss(nn.Module):
    """Model + loss in one module, so that DDP sees the whole forward (encoder call included) and FSDP gathers
    the root's weights (embeddings, head, a trainable encoder) for all of it. Its state keys are the model's
    with a ``model.`` prefix (``PREFIX``)."""

    PREFIX = "model."

    def __init__(self, model: PointDiT, flow: FlowConfig) -> None:
        super().__init__()
        self.model = model
        self.flow = flow

    def forward(self, image, target, weights, t, eps, camera=None):
        return training_loss(self.model, image, target, weights, self.flow, camera=camera, t=t, eps=eps)


def sample_seed(seed: int, step: int, sample_id: str) -> int:
    """A 63-bit seed from (run seed, step, sample id): the same draw whatever rank or worker sees the sample."""
    digest = hashlib.blake2b(f"{seed}|{step}|{sample_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def draw_time_and_noise(
    ids: list[str], shape: tuple[int, int, int], seed: int, step: int, flow: FlowConfig, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample t and eps, each from its own generator (independent of batch composition).

    On CUDA the generators live on the GPU: eps is drawn where it is used, with no host-side randn (a CPU
    generator fills ~50 ms of noise per 512x512 sample, seconds per step) and no pageable host->device copy
    (which would make the host wait for the GPU every step). Each device's draws are reproducible on it."""
    from pointdit.flow import sample_noise, sample_t

    gen_device = device if device.type == "cuda" else torch.device("cpu")
    ts, eps = [], []
    for sid in ids:
        g = torch.Generator(device=gen_device).manual_seed(sample_seed(seed, step, sid))
        ts.append(sample_t(1, flow, g, gen_device))
        eps.append(sample_noise((1, *shape), flow, g, gen_device))
    return torch.cat(ts).to(device), torch.cat(eps).to(device)


def learning_rate(cfg: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """lr = blr x global batch / 256, linear warm-up per iteration over warmup_epochs, then constant."""
    peak = cfg.optim.blr * cfg.data.global_batch / 256.0
    warm = cfg.optim.warmup_epochs * steps_per_epoch
    return peak * min(1.0, step / warm) if warm > 0 else peak


@dataclass
class TrainResult:
    step: int
    losses: list[float]
    run_dir: Path
    skipped: int


def build_stream(cfg: TrainConfig, info: DistInfo, train: bool = True):
    from datakit import PRESETS, AugmentConfig, PointMapStream

    if cfg.data.global_batch % info.world_size:
        raise ValueError(
            f"data.global_batch {cfg.data.global_batch} is not divisible by {info.world_size} ranks"
        )
    if cfg.data.augment not in PRESETS:
        raise ValueError(f"data.augment must be one of {sorted(PRESETS)}, got {cfg.data.augment!r}")
    return PointMapStream(
        cfg.data.source,
        resolution=cfg.model.resolution,
        seed=cfg.run.seed,
        rank=info.rank,
        world_size=info.world_size,
        train=train,
        augment=AugmentConfig.preset(cfg.data.augment),
        batch_size=cfg.data.global_batch // info.world_size,
        epoch_size=cfg.data.epoch_size,
    )


def build_model_from_config(cfg: TrainConfig, device: torch.device | str | None = None) -> PointDiT:
    overrides = dict(cfg.model.overrides)
    allow_random = bool(overrides.pop("allow_random_encoder", False))
    mcfg = get_config(cfg.model.name, resolution=cfg.model.resolution, **overrides)
    if (
        mcfg.encoder == "dinov3"
        and not (cfg.model.encoder_weights or mcfg.dinov3_weights)
        and not allow_random
    ):
        # A frozen encoder with random weights trains a model that is useless; refuse rather than warn.
        raise ValueError(
            f"model {mcfg.name} uses a frozen DINOv3 ({mcfg.dinov3}) but model.encoder_weights is not set: put the "
            "weights in a local directory (save_pretrained layout: config.json + model.safetensors, see README "
            "'DINOv3 weights') and set model.encoder_weights=DIR, or set model.overrides.allow_random_encoder=true"
        )
    return build_model(mcfg, device=device, encoder_weights=cfg.model.encoder_weights)


def init_from_stage1(model: PointDiT, path: str) -> int:
    """Load a stage-1 checkpoint's EMA-1 weights (the ones the paper evaluates) into a model at any resolution.

    Positions are derived tables, not weights: the model's own ``set_resolution`` has already built them for
    the new grid (bicubic interpolation of the 16x16 sin-cos table to 32x32, RoPE at the same positions)."""
    state = ckpt.load_checkpoint(path)
    weights = state["ema1"] if state.get("ema1") else state["model"]
    model.load_trainable_state_dict({**model.trainable_state_dict(), **weights}, strict=True)
    return int(state["step"])


def train(cfg: TrainConfig, resume: bool = False) -> TrainResult:
    cfg.validate()  # the whole config, before a process group, a model or a file exists
    info = init_distributed(cfg.run.device)
    try:
        return _train(cfg, info, resume)
    finally:
        cleanup()


def _train(cfg: TrainConfig, info: DistInfo, resume: bool) -> TrainResult:
    device = info.device
    if device.type == "cpu":
        # Adam drives tiny updates into denormal floats, which x86 CPUs process ~100x slower: flush them.
        torch.set_flush_denormal(True)
    run_dir = Path(cfg.run.out)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"run.out={str(run_dir)!r}: expected a run directory, but it is a file")
    torch.manual_seed(cfg.run.seed)
    np.random.seed(cfg.run.seed % (2**32))
    random.seed(cfg.run.seed)

    model = build_model_from_config(cfg, device)
    if cfg.run.init_from and not resume:
        from_step = init_from_stage1(model, cfg.run.init_from)
        if info.is_main:
            print(
                f"initialised from {cfg.run.init_from} (stage-1 step {from_step}) at {cfg.model.resolution}px"
            )
    loss_module = FlowLoss(model, cfg.flow)
    wrapped = wrap_model(loss_module, info, cfg.run.parallel)
    fsdp = is_fsdp(wrapped)  # then loss_module itself is the FSDP root and the parameters are DTensor shards
    # Optimizer and EMAs after wrapping: fully_shard replaces the parameters (DDP and one process keep them).
    named = model.trainable_named_parameters()
    params = [p for _, p in named]
    fqns = [FlowLoss.PREFIX + n for n, _ in named]  # the parameters' names under the FSDP root
    optimizer = torch.optim.AdamW(
        params, lr=0.0, betas=tuple(cfg.optim.betas), weight_decay=cfg.optim.weight_decay, fused=False
    )
    ema1, ema2 = EMA(named, cfg.optim.ema_decays[0]), EMA(named, cfg.optim.ema_decays[1])
    stream = build_stream(cfg, info)
    steps_per_epoch = max(1, math.ceil(stream.epoch_size / cfg.data.global_batch))
    total_steps = cfg.run.max_steps or int(cfg.optim.epochs * steps_per_epoch)
    if info.is_main:  # written only now: a bad source, model or init_from has failed before this point
        run_dir.mkdir(parents=True, exist_ok=True)
        cfg.save(run_dir / "config.yaml")
        stale = ckpt.remove_stale_temps(run_dir)
        if stale:
            mb = sum(size for _, size in stale) / 2**20
            print(f"removed {len(stale)} temporary checkpoint file(s) left by killed saves ({mb:.1f} MiB)")

    step = 0
    if resume:
        found = ckpt.latest_checkpoint(run_dir)
        if found is not None:
            state = ckpt.load_checkpoint(found, map_location="cpu")
            if fsdp:  # every rank reads the full file and keeps its shards
                own = model.trainable_state_dict()
                bad = sorted(set(own) ^ set(state["model"]))
                if bad:
                    raise KeyError(f"{found}: model state does not match the model: {bad[:8]}")
                load_model_state_dict(loss_module, state["model"], prefix=FlowLoss.PREFIX)
                load_optimizer_state_dict(loss_module, optimizer, state["optimizer"], fqns)
            else:
                unwrap(model).load_trainable_state_dict(state["model"])
                optimizer.load_state_dict(state["optimizer"])
            ema1.load_state_dict(state["ema1"])
            ema2.load_state_dict(state["ema2"])
            step = int(state["step"])
            stream.load_state_dict(state["loader"])
            ckpt.set_rng_state(state["rng"])
            if info.is_main:
                print(f"resumed from {found} at step {step}")
        elif info.is_main:
            print(f"--resume: no checkpoint under {run_dir}, starting from scratch")

    if cfg.run.compile:
        wrapped = torch.compile(wrapped)
    use_bf16 = device.type in BF16_AUTOCAST_DEVICES and cfg.run.precision == "bf16"

    loader = torch.utils.data.DataLoader(
        stream,
        batch_size=None,
        num_workers=cfg.data.num_workers,
        persistent_workers=False,
        pin_memory=device.type == "cuda",
        prefetch_factor=4 if cfg.data.num_workers else None,
    )
    logger = _Logger(run_dir, cfg, info, start_step=step) if info.is_main else None
    flops = flops_breakdown(model.config, cfg.model.resolution)["train"]
    losses_t: list[torch.Tensor] = []
    skipped = 0
    t_last, samples_since = time.time(), 0
    bar = _progress(total_steps, step, info.is_main and cfg.log.progress)
    it = iter(loader)
    model.train()
    while step < total_steps:
        batch = next(it)
        # uint8 image / float16 points across the loader's process boundary, widened on the device
        on_device = to_device(batch, device)
        image, points, valid, sky = (on_device[k] for k in ("image", "points", "valid", "sky"))
        stream.observe(batch)  # position and per-worker skip counts, for the log and the checkpoint
        skipped = stream.skipped
        norm = normalize_points(points, valid, sky)
        t, eps = draw_time_and_noise(
            list(batch["id"]), tuple(points.shape[1:]), cfg.run.seed, step, cfg.flow, device
        )
        lr = learning_rate(cfg, step, steps_per_epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_bf16):
            camera = camera_in_normalized_frame(norm.centroid, norm.scale)  # L_rel's origin (flow.rel_origin)
            loss, terms = wrapped(image, norm.points, norm.weights, t, eps, camera)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clip = cfg.optim.grad_clip if cfg.optim.grad_clip else float("inf")
        grad_norm_t = full_tensor(torch.nn.utils.clip_grad_norm_(params, clip))  # a DTensor under FSDP
        optimizer.step()
        ema1.update(params)
        ema2.update(params)
        step += 1
        samples_since += image.shape[0] * info.world_size

        # Kept on the device: reading a value (float()) waits for the GPU, so that happens only when logging.
        losses_t.append(all_reduce_mean(terms["loss"].detach(), info))
        log_now = step % cfg.log.every == 0 or step == total_steps
        if bar is not None:
            bar.update(1)
        if log_now:
            loss_value, grad_norm = float(losses_t[-1]), float(grad_norm_t)
            if bar is not None:
                rate = bar.format_dict.get("rate") or 0.0  # tqdm's smoothed steps/s
                bar.set_postfix(
                    loss=f"{loss_value:.4f}", lr=f"{lr:.2e}", samples_s=f"{rate * cfg.data.global_batch:.0f}"
                )
        # a collective: every rank calls it
        skipped_total = all_reduce_sum_int(skipped, info) if log_now else 0
        if logger and log_now:
            dt = max(time.time() - t_last, 1e-9)
            sps = samples_since / dt
            logger.scalars(
                step,
                {
                    "loss": loss_value,
                    "loss_fm": float(terms["fm"]),
                    "loss_rel": float(terms["rel"]),
                    "lr": lr,
                    "grad_norm": grad_norm,
                    "samples_per_s": sps,
                    "tflops": sps * flops / 1e12,
                    "skipped_samples": skipped_total,
                    "epoch": step / steps_per_epoch,
                },
            )
            t_last, samples_since = time.time(), 0
        if (logger or fsdp) and cfg.log.image_every and step % cfg.log.image_every == 0:
            # under FSDP every rank runs the sampler's forward (its all-gathers); rank 0 draws the picture
            pred = _ema_sample(model, image, ema1, params, loss_module if fsdp else None)
            if logger:
                logger.picture(step, image, norm, pred)
        if step % cfg.run.checkpoint_every == 0 or step == total_steps:
            _save(
                run_dir, cfg, info, model, ema1, ema2, optimizer, step, stream, loss_module if fsdp else None
            )
    if bar is not None:
        bar.close()
    if logger:
        logger.close()
    losses = torch.stack(losses_t).float().cpu().tolist() if losses_t else []
    return TrainResult(step=step, losses=losses, run_dir=run_dir, skipped=all_reduce_sum_int(skipped, info))


def _save(run_dir, cfg, info, model, ema1, ema2, optimizer, step, stream, fsdp_root=None) -> None:
    """Rank 0 writes the checkpoint. Under FSDP (``fsdp_root``: the sharded FlowLoss) every rank first takes
    part in gathering the full weights, EMAs and optimizer state, so the file is the same as under DDP."""
    if fsdp_root is not None:
        names = [FlowLoss.PREFIX + n for n, _ in model.trainable_named_parameters()]
        weights = gather_model_state_dict(
            fsdp_root, list(model.trainable_state_dict()), prefix=FlowLoss.PREFIX
        )
        averages = ema1.state_dict(keep=info.is_main), ema2.state_dict(keep=info.is_main)
        optim = gather_optimizer_state_dict(fsdp_root, optimizer, names)
    elif info.is_main:
        weights = {k: v.detach().cpu() for k, v in unwrap(model).trainable_state_dict().items()}
        averages = ema1.state_dict(), ema2.state_dict()
        optim = optimizer.state_dict()
    if info.is_main:
        state = {
            "model": weights,
            "ema1": averages[0],
            "ema2": averages[1],
            "optimizer": optim,
            "step": step,
            "loader": {**stream.state_dict(), "step": step},
            "rng": ckpt.rng_state(),
            "config": cfg.to_dict(),
            "model_config": unwrap(model).config.to_dict(),
        }
        ckpt.save_checkpoint(run_dir, state, keep=cfg.run.keep_checkpoints)
    barrier(info)


@torch.no_grad()
def _ema_sample(
    model: PointDiT, image: torch.Tensor, ema1: EMA, params: list, fsdp_root=None
) -> torch.Tensor:
    """One-step predictions of up to 4 images with the EMA-1 weights (the raw weights are put back after).

    Under FSDP the sampler calls the model outside the root's forward, so the root's own shards (embeddings,
    head) are gathered explicitly around it; the blocks gather themselves. Every rank must call it then."""
    from pointdit.flow import sample

    n = min(4, image.shape[0])
    backup = [p.detach().clone() for p in params]
    ema1.copy_to(params)
    try:
        if fsdp_root is not None:
            fsdp_root.unshard()
        try:
            return sample(model, image[:n].float(), steps=1, init="zeros")
        finally:
            if fsdp_root is not None:
                fsdp_root.reshard()
    finally:
        for p, b in zip(params, backup):
            p.copy_(b)


def _progress(total: int, start: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)


def truncate_log(path: Path, step: int) -> int:
    """Keep the rows of ``path`` (JSON lines) up to ``step``, the step this run continues from.

    A run killed after its last checkpoint logged steps that its resume computes again (bit-identically):
    dropping them leaves one row per step, as an uninterrupted run writes, instead of duplicates to explain.
    A torn last line (a kill mid-write) goes too. Rewritten atomically; returns the rows dropped."""
    if not path.exists():
        return 0
    kept, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row_step = json.loads(line)["step"]
        except (ValueError, KeyError, TypeError):
            dropped += 1
            continue
        if isinstance(row_step, int) and row_step <= step:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        tmp = path.with_name(f".tmp-{path.name}")
        tmp.write_text("".join(f"{line}\n" for line in kept))
        tmp.replace(path)
    return dropped


class _Logger:
    """JSONL log + TensorBoard scalars + prediction pictures, on rank 0 only."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, info: DistInfo, start_step: int = 0) -> None:
        self.run_dir = run_dir
        truncate_log(run_dir / "log.jsonl", start_step)
        self.jsonl = open(run_dir / "log.jsonl", "a")  # noqa: SIM115 - closed in close()
        self.tb = None
        if cfg.log.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                # hides the events a killed run logged past the checkpoint, as log.jsonl drops them
                self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=start_step + 1)
            except ImportError:  # tensorboard is a dependency, but keep training if it is missing
                self.tb = None
        self.pictures = run_dir / "pictures"

    def scalars(self, step: int, values: dict[str, float]) -> None:
        self.jsonl.write(json.dumps({"step": step, "time": time.time(), **values}) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(f"train/{k}", v, step)

    def picture(self, step: int, image: torch.Tensor, norm, pred: torch.Tensor) -> Path:
        """Images, targets and the EMA's predictions (``_ema_sample``) of the first ``len(pred)`` samples."""
        from pointdit.visualize import prediction_grid, save_png

        n = pred.shape[0]
        grid = prediction_grid(image[:n], norm.points[:n], pred, norm.weights[:n] >= 0.5)
        path = save_png(self.pictures / f"step_{step:08d}.png", grid)
        if self.tb is not None:
            self.tb.add_image("train/predictions", grid, step, dataformats="HWC")
        return path

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()
