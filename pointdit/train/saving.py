"""The run's checkpointer: which format it writes, and resuming from the newest checkpoint of either format.

``run.checkpoint_format`` picks the writer (``RunSection.resolved_checkpoint_format``: ``file`` under DDP and
on one process, ``dcp`` under FSDP or when ``run.checkpoint_dir`` is set). Resuming does not care what wrote
the newest checkpoint: a DDP run's ``.pt`` file resumes under FSDP (which then writes DCP), and a DCP
checkpoint resumes under DDP, on any number of ranks with the same global batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pointdit.train import checkpoint as ckpt
from pointdit.train.dcp import DcpCheckpointer
from pointdit.train.export import newest_in

if TYPE_CHECKING:
    from pointdit.train.config import TrainConfig
    from pointdit.train.state import TrainState


def checkpoint_location(cfg: TrainConfig) -> str:
    return cfg.run.checkpoint_dir or str(ckpt.checkpoint_dir(cfg.run.out))


@dataclass
class RunCheckpointer:
    """``save`` at the loop's checkpoint steps, ``resume`` once before the loop, ``close`` after it."""

    state: TrainState
    run_dir: Path
    location: str
    keep: int
    dcp: DcpCheckpointer | None = None

    def save(self) -> None:
        if self.dcp is not None:
            self.dcp.save()
        else:
            self.state.save(self.run_dir, self.keep)

    def resume(self) -> str | None:
        """Load the newest checkpoint of either format; returns where it was (None: none yet)."""
        found = newest_in(self.location)
        if found is None:
            return None
        if found.file is not None:
            self.state.load_state_dict(ckpt.load_checkpoint(found.file, map_location="cpu"), str(found.file))
            return str(found.file)
        if self.dcp is not None:
            return self.dcp.load(found.name)
        reader = DcpCheckpointer(self.state, self.location, keep=0)  # a file-format run resuming from DCP
        return reader.load(found.name)

    def close(self) -> None:
        if self.dcp is not None:
            self.dcp.close()


def open_checkpointer(cfg: TrainConfig, state: TrainState, run_dir: Path) -> RunCheckpointer:
    """The checkpointer ``cfg`` asks for (every rank calls it: a DCP one makes a process group)."""
    location = checkpoint_location(cfg)
    writer = None
    if cfg.run.resolved_checkpoint_format() == "dcp":
        writer = DcpCheckpointer(state, location, cfg.run.keep_checkpoints, cfg.run.async_checkpoint)
    return RunCheckpointer(state, run_dir, location, cfg.run.keep_checkpoints, writer)


__all__ = ["RunCheckpointer", "checkpoint_location", "open_checkpointer"]
