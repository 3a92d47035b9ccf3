"""What the trainer reports: per-step losses, scalars at log steps, a progress bar and prediction pictures.

Reading a value off the GPU (``float(t)``) makes the host wait for every queued kernel, so between log steps
nothing here reads one: the all-reduced loss of each step stays on the device until a log step (or the end of
the run) reads it. The scalars go to ``RUN/log.jsonl`` and TensorBoard on rank 0 only; a run resumed from an
earlier checkpoint first drops the rows its previous life logged past it (``truncate_log``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from datakit import atomic_write
from pointdit.train.config import TrainConfig
from pointdit.train.distributed import DistInfo, all_reduce_mean, all_reduce_sum_int, full_tensor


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
        data = "".join(f"{line}\n" for line in kept).encode()
        atomic_write(path, lambda f: f.write(data))
    return dropped


def read_log(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of ``RUN/log.jsonl`` (none if there is no log); a torn line (a kill mid-write) is skipped."""
    path = Path(run_dir) / "log.jsonl"
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return rows


@dataclass(frozen=True)
class LossSummary:
    """A run's loss at its start and its end, the one definition every report uses (the demo's log line, its
    report, ``pointdit train``): the mean logged loss of the first and of the last tenth of the logged steps
    (at least one), from ``RUN/log.jsonl``, which holds the whole run however often it was resumed."""

    steps: int  # the last logged step
    first: float
    last: float
    k: int  # logged steps averaged at each end

    @classmethod
    def of(cls, rows: list[dict[str, Any]]) -> LossSummary | None:
        rows = [r for r in rows if "loss" in r and "step" in r]
        if not rows:
            return None
        k = max(1, len(rows) // 10)
        first = sum(float(r["loss"]) for r in rows[:k]) / k
        last = sum(float(r["loss"]) for r in rows[-k:]) / k
        return cls(int(rows[-1]["step"]), first, last, k)

    def text(self) -> str:
        return f"loss {self.first:.4f} -> {self.last:.4f} (mean of the first and last {self.k} logged steps)"


class RunLog:
    """JSONL log + TensorBoard scalars + prediction pictures, on rank 0 only."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, start_step: int = 0) -> None:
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
        """Images, targets and the EMA's predictions (``TrainState.ema_sample``) of the first ``len(pred)``."""
        from pointdit.visualize import prediction_panel, save_png

        n = pred.shape[0]  # targets and predictions in the normalised frame (mean distance 1): no metres
        grid = prediction_panel(image[:n], norm.points[:n], pred, norm.weights[:n] >= 0.5, unit="normalised")
        path = save_png(self.pictures / f"step_{step:08d}.png", grid)
        if self.tb is not None:
            self.tb.add_image("train/predictions", grid, step, dataformats="HWC")
        return path

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()


class TrainMonitor:
    """The loop's one reporting call per step (``after_step``); every rank calls it (it all-reduces)."""

    def __init__(
        self,
        cfg: TrainConfig,
        info: DistInfo,
        run_dir: Path,
        start_step: int,
        total_steps: int,
        steps_per_epoch: int,
        train_flops: float,
        fsdp: bool = False,
    ) -> None:
        self.cfg, self.info, self.total, self.steps_per_epoch = cfg, info, total_steps, steps_per_epoch
        self.flops, self.fsdp = train_flops, fsdp
        self.log = RunLog(run_dir, cfg, start_step) if info.is_main else None
        self.bar = None
        if info.is_main and cfg.log.progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=total_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True
            )
        self.losses: list[torch.Tensor] = []  # on the device: read at log steps and at the end only
        self.t_last, self.samples_since = time.time(), 0

    def after_step(
        self,
        step: int,
        terms: dict[str, torch.Tensor],
        lr: float,
        grad_norm: torch.Tensor,
        batch: int,
        skipped: int,
    ) -> None:
        """Record step ``step`` (1-based: the count of steps done); at log steps, read and write the scalars."""
        self.losses.append(all_reduce_mean(terms["loss"].detach(), self.info))
        self.samples_since += batch * self.info.world_size
        if self.bar is not None:
            self.bar.update(1)
        if not (step % self.cfg.log.every == 0 or step == self.total):
            return
        # grad_norm: a partial DTensor under FSDP, made whole here only (a collective: every rank is here)
        loss, norm = float(self.losses[-1]), float(full_tensor(grad_norm))
        skipped_total = all_reduce_sum_int(skipped, self.info)  # a collective: every rank calls it
        if self.bar is not None:
            rate = self.bar.format_dict.get("rate") or 0.0  # tqdm's smoothed steps/s
            self.bar.set_postfix(
                loss=f"{loss:.4f}", lr=f"{lr:.2e}", samples_s=f"{rate * self.cfg.data.global_batch:.0f}"
            )
        if self.log is not None:
            sps = self.samples_since / max(time.time() - self.t_last, 1e-9)
            values: dict[str, Any] = {
                "loss": loss,
                "loss_fm": float(terms["fm"]),
                "loss_rel": float(terms["rel"]),
                "lr": lr,
                "grad_norm": norm,
                "samples_per_s": sps,
                "tflops": sps * self.flops / 1e12,
                "skipped_samples": skipped_total,
                "epoch": step / self.steps_per_epoch,
            }
            self.log.scalars(step, values)
            self.t_last, self.samples_since = time.time(), 0

    def picture_due(self, step: int) -> bool:
        """A prediction picture at this step? Under FSDP every rank samples (the all-gathers); rank 0 draws."""
        every = self.cfg.log.image_every
        return bool(every) and step % every == 0 and (self.log is not None or self.fsdp)

    def picture(self, step: int, image: torch.Tensor, norm, pred: torch.Tensor) -> None:
        if self.log is not None:
            self.log.picture(step, image, norm, pred)

    def close(self) -> list[float]:
        """Close the bar and the log; the per-step losses as floats (one read of the device)."""
        if self.bar is not None:
            self.bar.close()
        if self.log is not None:
            self.log.close()
        return torch.stack(self.losses).float().cpu().tolist() if self.losses else []


__all__ = ["LossSummary", "RunLog", "TrainMonitor", "read_log", "truncate_log"]
