"""The trainer's state as one object: everything a checkpoint holds, saved and restored in one place.

torchtitan's pattern: each part has ``state_dict()`` / ``load_state_dict()`` and the train state only composes
them, so the loop never sees how a part is stored. The parts: the weights (``ModelPart``), the optimizer
(``OptimizerPart``), both averages (``pointdit.train.ema.EMA``), the stream position (``datakit.PointMapStream``),
the RNGs (``RngPart``) and the step.

DDP against FSDP is decided here, once. Under FSDP (``fsdp_root``: the sharded module around the model) the
weights, the optimizer and the EMAs are the ranks' shards: ``state_dict`` gathers them collectively into full
CPU tensors (every rank calls it; rank 0 gets the dict, the others ``{}``), and ``load_state_dict`` takes the
full dict on every rank and keeps each rank's shard. Without FSDP only rank 0 builds the dict. Either way the
file is the same, so DDP and FSDP checkpoints resume each other. Its layout (unchanged by this module):
``model`` (``PointDiT.trainable_state_dict`` names), ``ema1``, ``ema2`` (the same names), ``optimizer``
(``Optimizer.state_dict``'s index-keyed form), ``step``, ``loader`` (the stream's ``state_dict`` at ``step``),
``rng``, ``config`` and ``model_config`` (what ``pointdit.loading`` rebuilds the model from).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from pointdit.model.network import PointDiT
from pointdit.train import checkpoint as ckpt
from pointdit.train.distributed import (
    DistInfo,
    barrier,
    gather_model_state_dict,
    gather_optimizer_state_dict,
    load_model_state_dict,
    load_optimizer_state_dict,
)
from pointdit.train.ema import EMA

if TYPE_CHECKING:
    from datakit import PointMapStream


@dataclass
class ModelPart:
    """The trainable weights, keyed as ``PointDiT.trainable_state_dict`` (``prefix``: the model's name under
    ``fsdp_root``)."""

    model: PointDiT
    fsdp_root: nn.Module | None = None
    prefix: str = ""

    def state_dict(self, keep: bool = True) -> dict[str, torch.Tensor]:
        if self.fsdp_root is not None:  # collective; only rank 0 receives the tensors
            keys = list(self.model.trainable_state_dict())
            return gather_model_state_dict(self.fsdp_root, keys, prefix=self.prefix)
        if not keep:
            return {}
        return {k: v.detach().cpu() for k, v in self.model.trainable_state_dict().items()}

    def load_state_dict(self, state: dict[str, torch.Tensor], where: str = "checkpoint") -> None:
        if self.fsdp_root is None:
            self.model.load_trainable_state_dict(state)
            return
        bad = sorted(set(self.model.trainable_state_dict()) ^ set(state))
        if bad:
            raise KeyError(f"{where}: model state does not match the model: {bad[:8]}")
        load_model_state_dict(self.fsdp_root, state, prefix=self.prefix)


@dataclass
class OptimizerPart:
    """The optimizer in ``Optimizer.state_dict``'s own index-keyed format, sharded or not (``names``: the FQNs
    of its parameters under ``fsdp_root``, in order)."""

    optimizer: torch.optim.Optimizer
    fsdp_root: nn.Module | None = None
    names: tuple[str, ...] = ()

    def set_lr(self, lr: float) -> float:
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        return lr

    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    def step(self) -> None:
        self.optimizer.step()

    def state_dict(self, keep: bool = True) -> dict[str, Any]:
        if self.fsdp_root is not None:
            return gather_optimizer_state_dict(self.fsdp_root, self.optimizer, list(self.names))
        return self.optimizer.state_dict() if keep else {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.fsdp_root is not None:
            load_optimizer_state_dict(self.fsdp_root, self.optimizer, state, list(self.names))
        else:
            self.optimizer.load_state_dict(state)


class RngPart:
    """torch / NumPy / Python (and CUDA) global RNG states, as plain data (``pointdit.train.checkpoint.rng_state``)."""

    def state_dict(self) -> dict[str, Any]:
        return ckpt.rng_state()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        ckpt.set_rng_state(state)


@dataclass
class TrainState:
    """Model, optimizer, EMAs, stream, RNG and step of one run; ``params`` are the trainable parameters in
    the optimizer's and the EMAs' order (shards under FSDP). ``meta`` goes into every checkpoint as is."""

    model: ModelPart
    optimizer: OptimizerPart
    ema1: EMA
    ema2: EMA
    stream: PointMapStream
    params: list[nn.Parameter]
    info: DistInfo
    meta: dict[str, Any]
    rng: RngPart = field(default_factory=RngPart)
    step: int = 0

    @property
    def fsdp(self) -> bool:
        return self.model.fsdp_root is not None

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint dict on rank 0, ``{}`` on the others. Under FSDP a collective: every rank calls it."""
        keep = self.info.is_main
        if not (keep or self.fsdp):
            return {}
        weights = self.model.state_dict(keep)
        averages = self.ema1.state_dict(keep=keep), self.ema2.state_dict(keep=keep)
        optim = self.optimizer.state_dict(keep)
        if not keep:
            return {}
        return {
            "model": weights,
            "ema1": averages[0],
            "ema2": averages[1],
            "optimizer": optim,
            "step": self.step,
            "loader": self.stream.state_dict(step=self.step),
            "rng": self.rng.state_dict(),
            **self.meta,
        }

    def load_state_dict(self, state: dict[str, Any], where: str = "checkpoint") -> None:
        """Continue from a checkpoint dict (the full dict on every rank; DDP's and FSDP's files alike)."""
        self.model.load_state_dict(state["model"], where)
        self.optimizer.load_state_dict(state["optimizer"])
        self.ema1.load_state_dict(state["ema1"])
        self.ema2.load_state_dict(state["ema2"])
        self.step = int(state["step"])
        self.stream.load_state_dict(state["loader"])
        self.rng.load_state_dict(state["rng"])

    def save(self, run_dir: str | Path, keep: int) -> None:
        """Write ``RUN/checkpoints/step_<step>.pt`` (rank 0, atomically); every rank returns once it is there."""
        state = self.state_dict()
        if self.info.is_main:
            ckpt.save_checkpoint(run_dir, state, keep=keep)
        barrier(self.info)

    def resume(self, run_dir: str | Path) -> Path | None:
        """Load the run's newest checkpoint, if there is one; returns its path."""
        found = ckpt.latest_checkpoint(run_dir)
        if found is not None:
            self.load_state_dict(ckpt.load_checkpoint(found, map_location="cpu"), str(found))
        return found

    @torch.no_grad()
    def ema_sample(self, image: torch.Tensor, n: int = 4) -> torch.Tensor:
        """One-step predictions of up to ``n`` images with the EMA-1 weights (the raw weights are put back).

        Under FSDP the sampler calls the model outside the root's forward, so the root's own shards (embeddings,
        head) are gathered explicitly around it; the blocks gather themselves. Every rank must call it then."""
        from pointdit.model.flow import sample

        root = self.model.fsdp_root
        backup = [p.detach().clone() for p in self.params]
        self.ema1.copy_to(self.params)
        try:
            if root is not None:
                root.unshard()
            try:
                return sample(self.model.model, image[:n].float(), steps=1, init="zeros")
            finally:
                if root is not None:
                    root.reshard()
        finally:
            for p, b in zip(self.params, backup):
                p.copy_(b)


__all__ = ["ModelPart", "OptimizerPart", "RngPart", "TrainState"]
