"""The trainer: prepared shards -> checkpoints, the same code on one CPU or under ``torchrun`` on many GPUs.

The loop (``_train``) fits on a screen (nanoGPT style) and only delegates (torchtitan style): the parts are
built here (``build_state``), and everything a checkpoint holds -- weights, both EMAs, the optimizer, the
stream position, the step and the RNGs -- is one ``TrainState`` (``train_state``) that saves and restores
itself, DDP or FSDP alike. Each other concern has its own module: configuration (``train_config``), process
groups and wrapping (``distributed``), averages (``ema``), atomic checkpoints (``checkpoint``), reporting
(``train_log``). Exact resume rests on two facts: the loader's sample sequence is a pure function of
(source, seed, step), and the flow's noise and time of every sample are drawn from a generator seeded by
(seed, step, sample id) (``datakit.seeding``), so nothing but the step has to be restored for the data and
the randomness; the weights, both EMAs and the optimizer come from the checkpoint.

Under ``run.parallel=fsdp`` (see ``distributed``) the parameters, the optimizer state and both EMAs are the
ranks' shards; a checkpoint is gathered into the same single file as under DDP, so either reads the other's.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from datakit import torch_seed
from pointdit.model.configs import get_config
from pointdit.model.flow import FlowConfig, camera_in_normalized_frame, training_loss
from pointdit.model.network import PointDiT, build_model, flops_breakdown
from pointdit.model.normalize import NormalizedPoints, normalize_points
from pointdit.train import checkpoint as ckpt
from pointdit.train.batch import to_device
from pointdit.train.config import TrainConfig, check_resume, load_config
from pointdit.train.device_augment import augment_on_device
from pointdit.train.distributed import (
    DistInfo,
    all_reduce_sum_int,
    cleanup,
    init_distributed,
    is_fsdp,
    wrap_model,
)
from pointdit.train.ema import EMA
from pointdit.train.export import read_checkpoint
from pointdit.train.log import TrainMonitor, truncate_log  # noqa: F401 - truncate_log: public here too
from pointdit.train.saving import open_checkpointer
from pointdit.train.state import ModelPart, OptimizerPart, TrainState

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


def draw_time_and_noise(
    ids: list[str], shape: tuple[int, int, int], seed: int, step: int, flow: FlowConfig, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample t and eps, each from its own generator seeded by (seed, step, sample id), so the same
    whatever rank or worker sees the sample and whatever else is in its batch.

    On CUDA the generators live on the GPU: eps is drawn where it is used, with no host-side randn (a CPU
    generator took ~56 ms per 512x512 sample on a loaded dev core: seconds per step) and no pageable
    host->device copy (which makes the host wait for the GPU every step). Each device's draws are
    reproducible on it."""
    from pointdit.model.flow import sample_noise, sample_t

    gen_device = device if device.type == "cuda" else torch.device("cpu")
    ts, eps = [], []
    for sid in ids:
        g = torch.Generator(device=gen_device).manual_seed(torch_seed(seed, "flow-noise", step, sid))
        ts.append(sample_t(1, flow, g, gen_device))
        eps.append(sample_noise((1, *shape), flow, g, gen_device))
    return torch.cat(ts).to(device), torch.cat(eps).to(device)


def learning_rate(cfg: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """lr = blr x global batch / 256, linear warm-up per iteration over warmup_epochs, then constant.
    ``steps_per_epoch`` is the stream's (``PointMapStream.steps_per_epoch``), the one definition of an epoch."""
    peak = cfg.optim.blr * cfg.data.global_batch / 256.0
    warm = cfg.optim.warmup_epochs * steps_per_epoch
    return peak * min(1.0, step / warm) if warm > 0 else peak


@dataclass
class StepParts:
    """What one training step touches: the (wrapped) loss module, the optimizer, the trainable parameters in
    its order, the averages, and the settings the loop fixes once (``train_step``)."""

    forward: nn.Module  # FlowLoss, maybe under DDP / FSDP / torch.compile
    optimizer: OptimizerPart
    params: list[torch.Tensor]
    emas: tuple[EMA, ...]
    flow: FlowConfig
    seed: int
    device: torch.device
    use_bf16: bool = False
    clip: float = float("inf")


@dataclass
class StepOutput:
    terms: dict[str, torch.Tensor]  # the loss terms, still on the device
    grad_norm: torch.Tensor  # before clipping (FSDP: a partial DTensor, made whole at log steps)
    image: torch.Tensor  # the batch's images on the device, float32 in [0, 1]
    norm: NormalizedPoints  # the normalised targets and loss weights


def train_step(parts: StepParts, batch: dict, step: int, lr: float) -> StepOutput:
    """One optimisation step on a loader batch (the loop's body; ``pointdit bench`` times this same function):
    to the device, normalise, per-sample t and noise, forward and backward, clip, AdamW, both EMAs."""
    on = to_device(batch, parts.device)  # uint8 image / float16 points, widened on the device
    on = augment_on_device(on, batch)  # the loader's photometric draws, when it shipped them
    norm = normalize_points(on["points"], on["valid"], on["sky"])
    shape = tuple(norm.points.shape[1:])
    t, eps = draw_time_and_noise(list(batch["id"]), shape, parts.seed, step, parts.flow, parts.device)
    parts.optimizer.set_lr(lr)
    with torch.autocast(device_type=parts.device.type, dtype=torch.bfloat16, enabled=parts.use_bf16):
        camera = camera_in_normalized_frame(norm.centroid, norm.scale)  # L_rel's origin (flow.rel_origin)
        loss, terms = parts.forward(on["image"], norm.points, norm.weights, t, eps, camera)
    parts.optimizer.zero_grad()
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(parts.params, parts.clip)
    parts.optimizer.step()
    for ema in parts.emas:
        ema.update(parts.params)
    return StepOutput(terms, grad_norm, on["image"], norm)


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
        cache_dir=cfg.data.cache_dir,
        cache_limit=cfg.data.cache_limit,
        photometric_on_device=cfg.data.photometric_on_device,
    )


def build_optimizer(
    params: list[torch.Tensor], betas: tuple[float, float], weight_decay: float, lr: float = 0.0
) -> torch.optim.Optimizer:
    """The trainer's AdamW (``pipelines/gpu_check`` times the same one): the fused kernel on CUDA, one launch for
    all parameters instead of a multi-tensor loop; the CPU keeps the reference implementation, whose results the
    exact-resume tests pin."""
    on_cuda = bool(params) and params[0].device.type == "cuda"
    return torch.optim.AdamW(params, lr=lr, betas=betas, weight_decay=weight_decay, fused=on_cuda)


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
    state = read_checkpoint(path)  # a .pt file or a DCP checkpoint (pointdit.train.export)
    weights = state["ema1"] if state.get("ema1") else state["model"]
    model.load_trainable_state_dict({**model.trainable_state_dict(), **weights}, strict=True)
    return int(state["step"])


def build_state(cfg: TrainConfig, info: DistInfo, resume: bool = False) -> tuple[TrainState, nn.Module]:
    """The parts of a run at step 0 and the (wrapped) loss module that the loop calls."""
    model = build_model_from_config(cfg, info.device)
    if cfg.run.init_from and not resume:
        from_step = init_from_stage1(model, cfg.run.init_from)
        if info.is_main:
            print(
                f"initialised from {cfg.run.init_from} (stage-1 step {from_step}) at {cfg.model.resolution}px"
            )
    loss_module = FlowLoss(model, cfg.flow)
    wrapped = wrap_model(loss_module, info, cfg.run.parallel)
    root = loss_module if is_fsdp(wrapped) else None  # FSDP: the root, its parameters are DTensor shards
    # Optimizer and EMAs after wrapping: fully_shard replaces the parameters (DDP and one process keep them).
    named = model.trainable_named_parameters()
    params = [p for _, p in named]
    optimizer = build_optimizer(params, tuple(cfg.optim.betas), cfg.optim.weight_decay)
    state = TrainState(
        model=ModelPart(model, root, FlowLoss.PREFIX),
        optimizer=OptimizerPart(optimizer, root, tuple(FlowLoss.PREFIX + n for n, _ in named)),
        ema1=EMA(named, cfg.optim.ema_decays[0]),
        ema2=EMA(named, cfg.optim.ema_decays[1]),
        stream=build_stream(cfg, info),
        params=params,
        info=info,
        meta={"config": cfg.to_dict(), "model_config": model.config.to_dict()},
    )
    return state, wrapped


def train(cfg: TrainConfig, resume: bool = False) -> TrainResult:
    cfg.validate()  # the whole config, before a process group, a model or a file exists
    info = init_distributed(cfg.run.device)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(cpu_threads(info.device, threads))
        return _train(cfg, info, resume)
    finally:
        torch.set_num_threads(threads)  # the caller's setting back (the demo evaluates in this process)
        cleanup()


def cpu_threads(device: torch.device, current: int) -> int:
    """Intra-op threads to train with: 1 on the CPU unless ``OMP_NUM_THREADS`` is set, else ``current``.

    Why: torch splits each CPU op over its OpenMP threads in lock-step (a parallel region ends when its slowest
    thread does, the others spinning meanwhile), so when other work takes one of the cores every op waits for
    a descheduled thread. Beside other jobs on 2 cores the tiny model trained 4-7x faster on 1 thread than on
    2 (``pipelines/bench_contention.py``). On a machine of its own more threads may be faster: set
    ``OMP_NUM_THREADS=N`` (torch reads it at import) to train on N."""
    if device.type != "cpu" or os.environ.get("OMP_NUM_THREADS"):
        return current
    return 1


def _train(cfg: TrainConfig, info: DistInfo, resume: bool) -> TrainResult:
    device, run_dir = info.device, _check_run_dir(cfg)
    if resume:
        _check_resume_config(cfg, run_dir, info)  # before anything is built or written
    seed_globals(cfg.run.seed, device)
    state, forward = build_state(cfg, info, resume)
    steps_per_epoch = state.stream.steps_per_epoch
    total_steps = cfg.run.max_steps or int(cfg.optim.epochs * steps_per_epoch)
    _open_run_dir(run_dir, cfg, info)  # only now: a bad source, model or init_from has failed before
    saver = open_checkpointer(cfg, state, run_dir)  # file or DCP (pointdit.train.saving)
    if resume:
        _report_resume(saver.resume(), state.step, run_dir, info)
    if cfg.run.compile:
        forward = torch.compile(forward)
    use_bf16 = device.type in BF16_AUTOCAST_DEVICES and cfg.run.precision == "bf16"
    clip = cfg.optim.grad_clip or float("inf")
    flops = flops_breakdown(state.model.model.config, cfg.model.resolution)["train"]
    monitor = TrainMonitor(cfg, info, run_dir, state.step, total_steps, steps_per_epoch, flops, state.fsdp)
    emas = (state.ema1, state.ema2)
    parts = StepParts(
        forward, state.optimizer, state.params, emas, cfg.flow, cfg.run.seed, device, use_bf16, clip
    )
    batches = iter(_loader(cfg, state, device))
    state.model.model.train()
    while state.step < total_steps:
        batch = next(batches)
        state.stream.observe(batch)  # position and per-worker skip counts, for the log and the checkpoint
        lr = learning_rate(cfg, state.step, steps_per_epoch)
        out = train_step(parts, batch, state.step, lr)
        state.step += 1
        image = out.image
        monitor.after_step(state.step, out.terms, lr, out.grad_norm, image.shape[0], state.stream.skipped)
        if monitor.picture_due(state.step):
            monitor.picture(state.step, image, out.norm, state.ema_sample(image))
        if state.step % cfg.run.checkpoint_every == 0 or state.step == total_steps:
            saver.save()
    saver.close()  # an asynchronous save still in flight is finished and committed
    losses = monitor.close()
    return TrainResult(state.step, losses, run_dir, all_reduce_sum_int(state.stream.skipped, info))


def _check_run_dir(cfg: TrainConfig) -> Path:
    run_dir = Path(cfg.run.out)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"run.out={str(run_dir)!r}: expected a run directory, but it is a file")
    return run_dir


def seed_globals(seed: int, device: torch.device) -> None:
    """The global RNGs (the model's initial weights); per-sample draws never use them (``datakit.seeding``)."""
    if device.type == "cpu":
        # Adam drives tiny updates into denormal floats, which x86 CPUs process ~100x slower: flush them.
        torch.set_flush_denormal(True)
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    random.seed(seed)


def _open_run_dir(run_dir: Path, cfg: TrainConfig, info: DistInfo) -> None:
    if not info.is_main:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg.save(run_dir / "config.yaml")
    stale = ckpt.remove_stale_temps(run_dir)
    if stale:
        mb = sum(size for _, size in stale) / 2**20
        print(f"removed {len(stale)} temporary checkpoint file(s) left by killed saves ({mb:.1f} MiB)")


def _check_resume_config(cfg: TrainConfig, run_dir: Path, info: DistInfo) -> None:
    """A resumed run keeps its config: ``RUN/config.yaml`` (written at the run's start) against this command's,
    refused on any difference outside ``RESUME_SAFE`` (``check_resume``); the safe changes are applied (the
    config saved next holds them) and said. No RUN/config.yaml: a first run, nothing to keep."""
    saved_path = run_dir / "config.yaml"
    if not saved_path.is_file():
        return
    safe = check_resume(load_config(saved_path), cfg, saved_path)
    if safe and info.is_main:
        print("resume: applying " + "; ".join(f"{c.name} {c.saved!r} -> {c.now!r}" for c in safe))


def _report_resume(found: Path | None, step: int, run_dir: Path, info: DistInfo) -> None:
    if info.is_main:
        print(
            f"resumed from {found} at step {step}"
            if found is not None
            else f"--resume: no checkpoint under {run_dir}, starting from scratch"
        )


def _loader(cfg: TrainConfig, state: TrainState, device: torch.device) -> torch.utils.data.DataLoader:
    """The DataLoader over the stream, with a generator of its own: each ``iter()`` draws its workers' base seed
    from it, and from the global generator without one, which a resumed run (restored global RNG, then a new
    iterator) would then be one draw ahead of an uninterrupted run in every later checkpoint. The stream's own
    randomness never uses that seed (``datakit.seeding``)."""
    return torch.utils.data.DataLoader(
        state.stream,
        batch_size=None,
        num_workers=cfg.data.num_workers,
        persistent_workers=False,
        pin_memory=device.type == "cuda",
        prefetch_factor=4 if cfg.data.num_workers else None,
        generator=torch.Generator().manual_seed(torch_seed(cfg.run.seed, "loader-base-seed")),
    )
