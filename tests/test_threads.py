"""Thread settings under contention (issue 20, item 5): the trainer computes on one intra-op thread on the CPU
(unless OMP_NUM_THREADS says otherwise) and each DataLoader worker on one torch and one OpenCV thread, checked
in a real worker process. ``pipelines/bench_contention.py`` measures why."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import pytest
import torch
from torch.utils.data import DataLoader

import pointdit.train.trainer as trainer
from datakit import PointMapStream
from pointdit.train.config import load_config
from tests.fixtures.shards import procedural_dataset

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return procedural_dataset(tmp_path_factory.mktemp("threads_data"), n=4)


@pytest.fixture
def two_threads_in_this_process():
    """The parent's pools set to 2 threads (what a worker would inherit), restored afterwards."""
    saved = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(2)
    cv2.setNumThreads(2)
    yield
    torch.set_num_threads(saved[0])
    cv2.setNumThreads(saved[1])


class ThreadReportingStream(PointMapStream):
    """Each batch says with how many threads the process that made it computes."""

    def make_batch(self, step: int, worker: int = 0) -> dict[str, Any]:
        batch = super().make_batch(step, worker)
        return {**batch, "threads": (torch.get_num_threads(), cv2.getNumThreads())}


def test_loader_worker_computes_on_one_torch_and_one_opencv_thread(
    shards, two_threads_in_this_process
) -> None:
    stream = ThreadReportingStream(shards, resolution=32, batch_size=2, steps=2)
    batches = list(DataLoader(stream, batch_size=None, num_workers=1, multiprocessing_context="fork"))
    assert len(batches) == 2 and {b["pid"] for b in batches} != {stream._pid}  # made in the worker
    assert [tuple(b["threads"]) for b in batches] == [(1, 1), (1, 1)]
    assert (torch.get_num_threads(), cv2.getNumThreads()) == (2, 2)  # the parent's own pools are untouched


def test_cpu_threads_rule(monkeypatch) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert trainer.cpu_threads(torch.device("cpu"), 2) == 1
    assert trainer.cpu_threads(torch.device("cuda"), 8) == 8  # the host side of a GPU run: torch's choice
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert trainer.cpu_threads(torch.device("cpu"), 2) == 2  # the user's explicit choice wins


def test_cpu_training_runs_on_one_thread_and_gives_the_setting_back(
    shards, two_threads_in_this_process, monkeypatch
) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    seen: list[int] = []
    monkeypatch.setattr(trainer, "_train", lambda cfg, info, resume: seen.append(torch.get_num_threads()))
    cfg = load_config(ROOT / "configs" / "tiny.yaml", [f"data.source={shards}", "run.device=cpu"])
    trainer.train(cfg)
    assert seen == [1]
    assert torch.get_num_threads() == 2
