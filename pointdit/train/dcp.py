"""Sharded checkpoints (``run.checkpoint_format=dcp``): every rank writes its own shards, in parallel, and a
checkpoint written on N ranks resumes on M.

Why: the file format gathers the full state (weights, two EMAs, both Adam moments) into rank 0's memory and
one process writes it; for PointDiT-H that is ~19 GB on one host while every other GPU waits. With
``torch.distributed.checkpoint`` (DCP, torchtitan's choice) each rank saves the shards it holds: under FSDP
the ``DTensor`` shards of the weights, the EMAs and the optimizer moments; under DDP (identical replicas) DCP
spreads the tensors over the ranks. DCP records each tensor's global shape, so loading on another world size
or under the other parallelism reads exactly the pieces each rank now holds (resharding).

What one checkpoint holds, as DCP's nested state dict (tensors only: ``dcp_store`` refuses anything else):
``model`` and ``ema1`` / ``ema2`` keyed by ``PointDiT.trainable_state_dict`` names, ``optimizer`` (the
per-parameter Adam state, keyed by the same names) and ``extra``: one uint8 tensor holding a
``torch.save`` of the plain-data parts (step, loader position, RNG, config, model_config, the optimizer's
param groups), read back with ``weights_only=True``. Only rank 0 writes ``extra``; every rank reads it.

Saving is ``dcp.save`` (or ``dcp.async_save``: the state is staged to CPU memory, then written by a
background thread while training goes on; the previous save is awaited before the next one and at the end)
on a gloo process group of its own, so the checkpoint's collectives never interleave with the training's.
``last`` moves to a step directory only after its save has finished (``dcp_store``).
"""

from __future__ import annotations

import io
import time
import warnings
from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch import nn

from pointdit.train.dcp_store import SafeReader, StepDirs, writer_for

if TYPE_CHECKING:
    from pointdit.train.state import TrainState

EXTRA = "extra"


def pack(obj: dict[str, Any]) -> torch.Tensor:
    """Plain data (tensors, numbers, strings, lists, dicts) -> one uint8 tensor DCP stores like any other."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return torch.frombuffer(bytearray(buf.getvalue()), dtype=torch.uint8)


def unpack(t: torch.Tensor, where: str) -> dict[str, Any]:
    """The inverse of ``pack``, with the file format's safe loader rule (``weights_only=True``)."""
    import pickle

    try:
        obj = torch.load(io.BytesIO(t.numpy().tobytes()), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        from pointdit.train.checkpoint import UnsafeCheckpointError

        raise UnsafeCheckpointError(f"{where}: refused to load the plain-data part ({first})") from None
    if not isinstance(obj, dict):
        raise RuntimeError(f"{where}: the plain-data part is a {type(obj).__name__}, not a dict")
    return obj


@contextmanager
def quiet_single_process() -> Iterator[None]:
    """DCP warns on every single-process call that it assumes one process; that is what ``no_dist`` says."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        yield


def _options(**kw: Any):
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=False, **kw)


def _root(state: TrainState) -> tuple[nn.Module, str]:
    """The module the optimizer's FQNs are computed under and the prefix of the model's names in it."""
    if state.model.fsdp_root is not None:
        return state.model.fsdp_root, state.model.prefix
    return state.model.model, ""


def _strip(d: dict[str, Any], prefix: str) -> dict[str, Any]:
    return {k[len(prefix) :]: v for k, v in d.items() if k.startswith(prefix)}


def _model_tensors(state: TrainState) -> dict[str, torch.Tensor]:
    """The trainable weights as the tensors the model holds (shards under FSDP): DCP reads and writes them
    in place."""
    names = list(state.model.model.trainable_state_dict())
    if state.model.fsdp_root is None:
        own = state.model.model.trainable_state_dict()
    else:
        from torch.distributed.checkpoint.state_dict import get_model_state_dict

        full = get_model_state_dict(state.model.fsdp_root, options=_options(ignore_frozen_params=True))
        own = _strip(full, state.model.prefix)
    return {k: own[k] for k in names}


def _optimizer_state(state: TrainState) -> dict[str, Any]:
    """``get_optimizer_state_dict``'s FQN-keyed form (it initialises an empty optimizer's state with a zero
    step, so that a fresh run has tensors to load into), names without the root's prefix."""
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    root, prefix = _root(state)
    osd = get_optimizer_state_dict(root, state.optimizer.optimizer, options=_options())
    groups = [{**g, "params": [p[len(prefix) :] for p in g["params"]]} for g in osd["param_groups"]]
    return {"state": _strip(osd["state"], prefix), "param_groups": groups}


def dcp_state_dict(state: TrainState, with_extra: bool) -> dict[str, Any]:
    """What a checkpoint holds (module docstring), as tensors aliasing the live state; ``extra`` (rank 0's
    plain data, with the key orders a consolidated file keeps) only ``with_extra``."""
    optim = _optimizer_state(state)
    out: dict[str, Any] = {
        "model": _model_tensors(state),
        "ema1": dict(zip(state.ema1.names, state.ema1.shadow)),
        "ema2": dict(zip(state.ema2.names, state.ema2.shadow)),
        "optimizer": optim["state"],
    }
    if with_extra:
        out[EXTRA] = pack(
            {
                "step": state.step,
                "loader": state.stream.state_dict(step=state.step),
                "rng": state.rng.state_dict(),
                "param_groups": optim["param_groups"],
                "model_keys": list(out["model"]),
                "ema_keys": list(state.ema1.names),
                **state.meta,
            }
        )
    return out


def _apply(state: TrainState, loaded: dict[str, Any], extra: dict[str, Any], where: str) -> None:
    """After ``dcp.load`` filled the live tensors in place: the parts that need more than a copy."""
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    root, prefix = _root(state)
    if state.model.fsdp_root is None:
        state.model.model.load_trainable_state_dict(
            {**state.model.model.trainable_state_dict(), **loaded["model"]}
        )
    groups = extra["param_groups"]
    if len(groups) != len(state.optimizer.optimizer.param_groups):
        raise ValueError(f"{where}: optimizer param groups do not match the model's")
    osd = {
        "state": {prefix + k: v for k, v in loaded["optimizer"].items()},
        "param_groups": [{**g, "params": [prefix + p for p in g["params"]]} for g in groups],
    }
    set_optimizer_state_dict(root, state.optimizer.optimizer, osd, options=_options())
    for group, saved in zip(state.optimizer.optimizer.param_groups, groups):
        group.update({k: v for k, v in saved.items() if k != "params"})  # tuples stay tuples
    state.step = int(extra["step"])
    state.stream.load_state_dict(extra["loader"])
    state.rng.load_state_dict(extra["rng"])


def _group() -> Any:
    """A gloo group for the checkpoint's collectives (async saves run them in a background thread)."""
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return dist.new_group(backend="gloo")
    return None


@dataclass
class DcpCheckpointer:
    """Saves and resumes one run's ``TrainState`` as DCP step directories under ``location``."""

    state: TrainState
    location: str
    keep: int = 3
    use_async: bool = False
    dirs: StepDirs = field(init=False)
    group: Any = field(init=False, default=None)
    pending: tuple[Future, str] | None = field(init=False, default=None)
    blocked_s: list[float] = field(init=False, default_factory=list)  # time each save held the loop

    def __post_init__(self) -> None:
        self.dirs = StepDirs(self.location)
        self.group = _group()
        if self.state.info.is_main:
            for name in self.dirs.incomplete():  # saves killed before their metadata: never valid
                self.dirs.remove(name)
                print(f"removed the incomplete checkpoint {self.dirs.path(name)} left by a killed save")
        self._barrier()

    @property
    def _single(self) -> bool:
        return self.group is None

    def _barrier(self) -> None:
        if self.group is not None:
            dist.barrier(group=self.group)

    def save(self) -> str:
        """Write this step's directory (every rank calls it); returns its location."""
        start = time.perf_counter()
        self.wait()  # the previous save's collectives are done before this one's begin
        name = self.dirs.name(self.state.step)
        if self.state.info.is_main and (name in self.dirs.complete() or name in self.dirs.incomplete()):
            self.dirs.remove(name)  # an older timeline's step directory: replaced, not merged
        self._barrier()
        sd = dcp_state_dict(self.state, with_extra=self.state.info.is_main)
        writer = writer_for(self.dirs, name)
        kw = {"storage_writer": writer, "process_group": self.group, "no_dist": self._single}
        with quiet_single_process():
            if self.use_async:
                fut = dcp.async_save(sd, **kw)
                self.pending = (getattr(fut, "upload_completion", fut), name)
            else:
                dcp.save(sd, **kw)
        if not self.use_async:
            self._commit(name)
        self.blocked_s.append(time.perf_counter() - start)
        return self.dirs.path(name)

    def wait(self) -> None:
        """Finish an asynchronous save in flight (its errors surface here), then move ``last`` to it."""
        if self.pending is not None:
            fut, name = self.pending
            self.pending = None
            fut.result()
            self._commit(name)

    def _commit(self, name: str) -> None:
        if not self.state.info.is_main:
            return
        self.dirs.point_to(name)
        if self.keep > 0:
            for old in self.dirs.complete()[: -self.keep]:
                self.dirs.remove(old)

    def close(self) -> None:
        self.wait()
        self._barrier()

    def load(self, name: str) -> str:
        """Restore the state from step directory ``name`` (every rank calls it, any world size)."""
        where = self.dirs.path(name)
        with SafeReader(self.dirs, name) as reader:
            meta = reader.read_metadata()
            if EXTRA not in meta.state_dict_metadata:
                raise RuntimeError(f"{where}: not a trainer checkpoint (no {EXTRA!r} entry)")
            size = meta.state_dict_metadata[EXTRA].size
            sd = dcp_state_dict(self.state, with_extra=False)
            sd[EXTRA] = torch.empty(size, dtype=torch.uint8)
            try:
                with quiet_single_process():
                    dcp.load(sd, storage_reader=reader, process_group=self.group, no_dist=self._single)
            except Exception as exc:  # noqa: BLE001 - DCP wraps rank failures; name the checkpoint
                raise RuntimeError(f"{where}: could not be loaded into this model ({exc})") from exc
        _apply(self.state, sd, unpack(sd[EXTRA], where), where)
        return where

    def latest(self) -> str | None:
        return self.dirs.latest()


__all__ = ["DcpCheckpointer", "dcp_state_dict", "pack", "quiet_single_process", "unpack"]
