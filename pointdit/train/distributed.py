"""torch.distributed set-up for ``torchrun`` (NCCL on GPU, gloo on CPU) and model wrapping.

When is FSDP needed? DDP keeps on every GPU the fp32 weights, gradients and AdamW's two moments of the
trainable trunk plus our two fp32 EMAs: 6 x 4 = 24 bytes per trainable parameter, plus the frozen encoder
(4 bytes per parameter) and the activations. PointDiT-H has about 0.97B trainable parameters (23 GB) and an
0.84B encoder (3.4 GB): it fits an 80 GB H100 with DDP at the paper's per-GPU batches. The rule this module
applies is ``24 * trainable + 4 * frozen > 0.5 * GPU memory`` (leave half for activations) -> recommend FSDP;
``run.parallel=fsdp`` shards parameters, gradients and optimizer state over the ranks with PyTorch's own
``fully_shard`` (FSDP2), one unit per transformer block.

So DDP (the default, and faster: no all-gather per block and step) for B, L and H on 80 GB cards; FSDP when the
rule says so: H (27 GB of state) on 40 GB or smaller cards, L (0.46B trainable: 11 GB + 1.2 GB) on
24 GB cards, or a larger trunk anywhere. With N ranks FSDP holds about ``(24 * trainable + 4 * frozen) / N``
bytes of state per GPU, plus one block's full weights at a time.

What FSDP changes in the trainer (``pointdit.train.trainer``): ``wrap_model`` shards every ``model.blocks[i]``, the
frozen encoder (when there is one) as a unit of its own, then the root (the ``FlowLoss`` around the model,
which holds the embeddings, the head and a trainable encoder); the parameters become ``DTensor`` shards, so
the optimizer and both EMAs are built *after* wrapping and hold shards too. A checkpoint is gathered
collectively into full CPU tensors on rank 0, which writes the same file as under DDP (``model`` keyed as
``PointDiT.trainable_state_dict``, optimizer state indexed like ``optimizer.state_dict()``): DDP and FSDP
checkpoints are interchangeable, for resuming, stage-2 initialisation and ``pointdit.loading``. Resuming reads
the full file on every rank and keeps each rank's shard.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "auto") -> DistInfo:
    """Read torchrun's environment; start the process group when there is more than one rank."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("run.device=cuda but no CUDA device is visible")
    if use_cuda:
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    else:
        dev = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return DistInfo(rank=rank, world_size=world, local_rank=local, device=dev)


def barrier(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.barrier()


def all_reduce_mean(value: torch.Tensor, info: DistInfo) -> torch.Tensor:
    if info.enabled and dist.is_initialized():
        value = value.clone()
        dist.all_reduce(value, op=dist.ReduceOp.SUM)
        value /= info.world_size
    return value


def all_reduce_sum_int(value: int, info: DistInfo) -> int:
    if info.enabled and dist.is_initialized():
        t = torch.tensor([value], dtype=torch.int64, device=info.device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return int(t.item())
    return value


def needs_fsdp(trainable: int, frozen: int, gpu_bytes: int) -> bool:
    """The rule of the module docstring."""
    return 24 * trainable + 4 * frozen > 0.5 * gpu_bytes


def wrap_model(model: nn.Module, info: DistInfo, parallel: str = "ddp") -> nn.Module:
    """DDP (default) or FSDP2 over the trainable trunk; a no-op on a single process.

    ``model`` is a ``PointDiT`` or a module holding one as ``.model`` (the trainer's ``FlowLoss``). FSDP
    shards it in place: one unit per transformer block, one for a frozen encoder, then the root (``model``
    itself, so that its forward gathers the embeddings and head that the loss uses outside the trunk's own
    forward, e.g. ``encode_image``). Build the optimizer and EMAs afterwards: the parameters are new DTensors.
    """
    if not info.enabled:
        return model
    if parallel == "ddp":
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [info.local_rank] if info.device.type == "cuda" else None
        return DDP(model, device_ids=ids, broadcast_buffers=False)
    if parallel == "fsdp":
        from torch.distributed.fsdp import fully_shard

        trunk = getattr(model, "model", model)
        for block in getattr(trunk, "blocks", []):
            fully_shard(block)
        encoder = getattr(trunk, "encoder", None)
        if encoder is not None and getattr(encoder, "frozen", False):
            fully_shard(encoder)  # never trained: gathered for its forward only, no gradients to reduce
        fully_shard(model)
        return model
    raise ValueError(f"run.parallel must be ddp or fsdp, got {parallel!r}")


def is_fsdp(model: nn.Module) -> bool:
    from torch.distributed.fsdp import FSDPModule

    return isinstance(model, FSDPModule)


def full_tensor(value: torch.Tensor) -> torch.Tensor:
    """A DTensor's full value (a collective: every rank of its mesh must call it); other tensors as they are."""
    from torch.distributed.tensor import DTensor

    return value.full_tensor() if isinstance(value, DTensor) else value


def _options(**kw):
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, **kw)


def gather_model_state_dict(root: nn.Module, keys: list[str], prefix: str = "") -> dict[str, torch.Tensor]:
    """Full, unsharded CPU tensors of an FSDP ``root``'s state entries ``prefix + key`` for ``keys``, keyed
    by ``key`` in that order. A collective: every rank calls it; rank 0 gets the tensors, the others {}.
    Frozen parameters (the DINOv3 encoder, not part of a checkpoint) are left out of the gathers."""
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    full = get_model_state_dict(root, options=_options(cpu_offload=True, ignore_frozen_params=True))
    if not full:
        return {}
    missing = [k for k in keys if prefix + k not in full]
    if missing:
        raise KeyError(f"FSDP state dict lacks {missing[:5]}")
    return {k: full[prefix + k] for k in keys}


def load_model_state_dict(root: nn.Module, state: dict[str, torch.Tensor], prefix: str = "") -> None:
    """Load full tensors (the same ``state`` on every rank) into an FSDP ``root``: each rank keeps its shard.
    Entries of ``root`` that ``state`` lacks (a frozen encoder) keep their values; unknown keys are an error."""
    from torch.distributed.checkpoint.state_dict import set_model_state_dict

    own = set(root.state_dict())
    unexpected = sorted(prefix + k for k in state if prefix + k not in own)
    if unexpected:
        raise KeyError(f"state dict has entries the model lacks: {unexpected[:5]}")
    set_model_state_dict(root, {prefix + k: v for k, v in state.items()}, options=_options(strict=False))


def gather_optimizer_state_dict(root: nn.Module, optimizer: torch.optim.Optimizer, names: list[str]) -> dict:
    """The optimizer's full state in ``optimizer.state_dict()``'s own format (state and param groups indexed
    by the position of each parameter in ``names``, the FQNs under ``root`` of the optimizer's parameters in
    order), so that it loads with ``Optimizer.load_state_dict`` on an unsharded model. Collective; rank 0."""
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    full = get_optimizer_state_dict(root, optimizer, options=_options(cpu_offload=True))
    if not full:
        return {}
    index = {n: i for i, n in enumerate(names)}
    return {
        "state": {index[n]: v for n, v in full["state"].items()},
        "param_groups": [{**g, "params": [index[n] for n in g["params"]]} for g in full["param_groups"]],
    }


def load_optimizer_state_dict(
    root: nn.Module, optimizer: torch.optim.Optimizer, state: dict, names: list[str]
) -> None:
    """The inverse of ``gather_optimizer_state_dict``: an index-keyed full state (on every rank) -> shards."""
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    groups = state["param_groups"]
    if len(groups) != len(optimizer.param_groups) or sum(len(g["params"]) for g in groups) != len(names):
        raise ValueError("optimizer state does not match the model's parameters")
    keyed = {
        "state": {names[int(i)]: v for i, v in state["state"].items()},
        "param_groups": [{**g, "params": [names[int(i)] for i in g["params"]]} for g in groups],
    }
    set_optimizer_state_dict(root, optimizer, keyed, options=_options())
    for group, saved in zip(optimizer.param_groups, groups):  # the saved hyper-parameters as they were
        group.update({k: v for k, v in saved.items() if k != "params"})  # (DCP turns tuples into lists)


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") else model


def cleanup() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()
