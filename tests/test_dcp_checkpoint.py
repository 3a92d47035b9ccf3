"""DCP checkpoints (run.checkpoint_format=dcp) in one process: a save/resume round trip equals an uninterrupted
file-format run, a consolidated export equals the file format's checkpoint, a killed save keeps the previous
checkpoint, s3:// checkpoint directories, and a crafted .metadata is refused without running."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch

from pointdit.train import checkpoint as ckpt
from pointdit.train.export import read_checkpoint
from pointdit.train.trainer import train
from tests.fixtures.shards import procedural_dataset
from tests.fixtures.train_config import tiny_config

STEPS, EVERY = 4, 2
CONFIG = Path(__file__).resolve().parent.parent / "configs" / "tiny.yaml"


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return procedural_dataset(tmp_path_factory.mktemp("dcp_data"), n=12)


def _cfg(shards: Path, out: Path, steps: int, **extra: str):
    return tiny_config(shards, out, steps, **{"run.checkpoint_every": str(EVERY), **extra})


@pytest.fixture(scope="module")
def file_run(shards: Path, tmp_path_factory) -> tuple[Path, list[float]]:
    """The reference: an uninterrupted file-format run."""
    out = tmp_path_factory.mktemp("dcp_ref") / "file"
    return out, train(_cfg(shards, out, STEPS, **{"run.checkpoint_format": "file"})).losses


def _equal(a, b, path: str = "") -> None:
    """Exact nested equality (tensors bit for bit, tuples stay tuples)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), path
        for k in a:
            _equal(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _equal(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


def _same_run(a: dict, b: dict) -> None:
    for key in ("model", "ema1", "ema2", "optimizer", "step", "loader", "rng", "model_config"):
        _equal(a[key], b[key], key)
    ca, cb = dict(a["config"]), dict(b["config"])
    ca["run"], cb["run"] = dict(ca["run"]), dict(cb["run"])
    for c in (ca, cb):
        for k in ("out", "checkpoint_format", "checkpoint_dir", "async_checkpoint", "checkpoint_every"):
            c["run"].pop(k)
    assert ca == cb


def test_dcp_round_trip_equals_the_file_format(shards, file_run, tmp_path: Path) -> None:
    """Save at step 2, resume, finish: every tensor equals the uninterrupted file-format run's; the consolidated
    export is that run's checkpoint; eval/predict's loader reads the DCP run."""
    ref_dir, ref_losses = file_run
    run = tmp_path / "dcp"
    train(_cfg(shards, run, EVERY, **{"run.checkpoint_format": "dcp"}))
    d = run / "checkpoints"
    assert (d / "last").read_text().strip() == "step_00000002" and (
        d / "step_00000002" / ".metadata"
    ).is_file()
    resumed = train(_cfg(shards, run, STEPS, **{"run.checkpoint_format": "dcp"}), resume=True)
    assert resumed.losses == ref_losses[EVERY:]  # the same batches and noise after the resume
    assert (d / "last").read_text().strip() == "step_00000004"
    assert not list(d.glob("*.pt"))  # nothing gathered into one file
    ref = ckpt.load_checkpoint(ref_dir / "checkpoints" / "last.pt")
    _same_run(read_checkpoint(run), ref)

    from pointdit.cli import main

    out = tmp_path / "shared" / "model.pt"
    assert main(["export-checkpoint", str(run), str(out)]) == 0
    _same_run(ckpt.load_checkpoint(out), ref)  # the file format's own safe loader reads it
    assert torch.serialization.get_unsafe_globals_in_checkpoint(out) == []

    from pointdit.loading import load_model_from_checkpoint

    model, _ = load_model_from_checkpoint(d / "step_00000004", device="cpu")
    for k, v in model.trainable_state_dict().items():
        assert torch.equal(v, ref["ema1"][k]), k


@pytest.mark.slow
def test_killed_dcp_save_keeps_the_previous_checkpoint(shards, file_run, tmp_path: Path, monkeypatch) -> None:
    """Killed after the shards but before the metadata of step 4: ``last`` stays on step 2, the half directory
    is never read, and the resume that replaces it ends where the uninterrupted run did."""
    from torch.distributed.checkpoint import FileSystemWriter
    from torch.distributed.checkpoint.api import CheckpointException

    run = tmp_path / "run"
    train(_cfg(shards, run, EVERY, **{"run.checkpoint_format": "dcp"}))

    def dying_finish(self, metadata, results):
        raise KeyboardInterrupt  # the process dies between the shard files and the commit

    monkeypatch.setattr(FileSystemWriter, "finish", dying_finish)
    with pytest.raises(CheckpointException, match="KeyboardInterrupt"):  # DCP reports the rank that died
        train(_cfg(shards, run, STEPS, **{"run.checkpoint_format": "dcp"}), resume=True)
    monkeypatch.undo()
    d = run / "checkpoints"
    assert list((d / "step_00000004").glob("*.distcp")) and not (d / "step_00000004" / ".metadata").exists()
    assert (d / "last").read_text().strip() == "step_00000002"
    assert read_checkpoint(run)["step"] == 2
    train(_cfg(shards, run, STEPS, **{"run.checkpoint_format": "dcp"}), resume=True)
    _same_run(read_checkpoint(run), ckpt.load_checkpoint(file_run[0] / "checkpoints" / "last.pt"))


@pytest.mark.slow
def test_async_dcp_run_equals_the_file_format(shards, file_run, tmp_path: Path) -> None:
    run = tmp_path / "async"
    extra = {"run.checkpoint_format": "dcp", "run.async_checkpoint": "true", "run.checkpoint_every": "1"}
    res = train(_cfg(shards, run, STEPS, **extra))
    assert res.losses == file_run[1]
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["last", "step_00000002", "step_00000003", "step_00000004"]  # keep_checkpoints=3
    _same_run(read_checkpoint(run), ckpt.load_checkpoint(file_run[0] / "checkpoints" / "last.pt"))


@pytest.mark.slow
def test_checkpoint_dir_on_s3(shards, file_run, tmp_path: Path, s3_env) -> None:
    """Step directories on the local S3 server through the store layer: save, resume, read back."""
    from datakit import open_store

    url = f"s3://{s3_env.bucket}/dcp-run/checkpoints"
    extra = {"run.checkpoint_dir": url}  # a checkpoint_dir selects dcp
    train(_cfg(shards, tmp_path / "run", EVERY, **extra))
    train(_cfg(shards, tmp_path / "run", STEPS, **extra), resume=True)
    keys = open_store(url).list("")
    assert "last" in keys and "step_00000004/.metadata" in keys and "step_00000002/.metadata" in keys
    assert open_store(url).read_bytes("last").decode().strip() == "step_00000004"
    assert not (tmp_path / "run" / "checkpoints").exists()
    _same_run(read_checkpoint(url), ckpt.load_checkpoint(file_run[0] / "checkpoints" / "last.pt"))
    _equal(read_checkpoint(url + "/step_00000002")["step"], 2)


class _Evil:
    def __init__(self, func, *args) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def test_malicious_metadata_is_refused_without_running(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    step = tmp_path / "run" / "checkpoints" / "step_00000002"
    step.mkdir(parents=True)
    (step / ".metadata").write_bytes(pickle.dumps(_Evil(os.system, f"touch {marker}")))
    with pytest.raises(ckpt.UnsafeCheckpointError, match="refused") as info:
        read_checkpoint(tmp_path / "run")
    msg = str(info.value)
    assert str(step / ".metadata") in msg and "posix.system" in msg and "\n" not in msg
    assert not marker.exists(), "the pickle's code ran"


def test_pickled_entries_and_plain_data_are_refused(tmp_path: Path) -> None:
    """DCP stores a non-tensor value as a pickle it reads with weights_only=False: such a checkpoint is refused
    from its metadata; the plain-data tensor is read with weights_only=True."""
    import torch.distributed.checkpoint as dcp

    from pointdit.train.dcp import pack, quiet_single_process, unpack

    step = tmp_path / "step_00000001"
    with quiet_single_process():
        dcp.save(
            {"model": {"w": torch.ones(2)}, "note": {"any": "object"}}, checkpoint_id=str(step), no_dist=True
        )
    with pytest.raises(
        ckpt.UnsafeCheckpointError, match=r"step_00000001/.metadata: refused.*\['note.any'\] are pickled"
    ):
        read_checkpoint(step)
    marker = tmp_path / "pwned"
    blob = pack({"step": 1, "rng": {"x": _Evil(os.system, f"touch {marker}")}})
    with pytest.raises(ckpt.UnsafeCheckpointError, match="here: refused"):
        unpack(blob, "here")
    assert not marker.exists()
    assert unpack(pack({"step": 3, "t": torch.arange(3)}), "ok")["step"] == 3


def test_checkpoint_dir_needs_dcp(shards: Path, tmp_path: Path) -> None:
    with pytest.raises(
        ValueError, match=r"run.checkpoint_dir='/x': expected only with run.checkpoint_format=dcp"
    ):
        _cfg(shards, tmp_path, 2, **{"run.checkpoint_format": "file", "run.checkpoint_dir": "/x"})
    assert _cfg(shards, tmp_path, 2, **{"run.parallel": "fsdp"}).run.resolved_checkpoint_format() == "dcp"
    assert _cfg(shards, tmp_path, 2).run.resolved_checkpoint_format() == "file"
