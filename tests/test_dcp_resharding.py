"""DCP checkpoints across world sizes, under torchrun and gloo: a run checkpointed on 2 ranks resumes on 1 and
one checkpointed on 1 resumes on 2, under DDP and FSDP, with the same global batch; right after the resume the
weights, EMAs and optimizer state are the checkpoint's, and the steps after it see the batches an uninterrupted
run sees. A process killed with SIGKILL inside a DCP save resumes bit-identically."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pointdit.train.config import load_config
from pointdit.train.export import read_checkpoint
from pointdit.train.trainer import train
from tests.fixtures.shards import procedural_dataset
from tests.fixtures.train_config import tiny_overrides
from tests.s3server import free_port

pytestmark = pytest.mark.slow  # each case starts torchrun twice (~20-40 s on 2 cores)

ROOT = Path(__file__).resolve().parent.parent
WORKER = ROOT / "tests" / "dcp_worker.py"
STEPS, HALF = 4, 2


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return procedural_dataset(tmp_path_factory.mktemp("reshard_data"), n=12)


def _overrides(shards: Path, out: Path, steps: int, parallel: str = "ddp") -> list[str]:
    extra = {"run.parallel": parallel, "run.checkpoint_format": "dcp", "run.checkpoint_every": str(HALF)}
    return tiny_overrides(shards / "manifest.parquet", out, steps, **extra)


def _run(mode: str, overrides: list[str], arg: str = "", ranks: int = 1) -> subprocess.CompletedProcess:
    head = [sys.executable]
    if ranks > 1:
        head += ["-m", "torch.distributed.run", f"--nproc-per-node={ranks}", "--nnodes=1"]
        head += ["--master-addr=127.0.0.1", f"--master-port={free_port()}"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [*head, str(WORKER), mode, json.dumps(overrides), arg]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def _ok(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.fixture(scope="module")
def reference(shards: Path, tmp_path_factory) -> Path:
    """An uninterrupted run on one process (global batch 4), checkpoints at steps 2 and 4."""
    out = tmp_path_factory.mktemp("reshard_ref") / "ref"
    train(load_config(ROOT / "configs" / "tiny.yaml", _overrides(shards, out, STEPS)))
    return out


def _losses(run: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (run / "log.jsonl").read_text().splitlines()]


def _equal(a, b, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(map(str, a)) == sorted(map(str, b)), path
        for k in a:
            _equal(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.shape == b.shape and torch.equal(a, b), path
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _equal(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


def _state_is_checkpoint(dump: Path, ckpt: dict) -> None:
    got = torch.load(dump, weights_only=True)["state"]
    for key in ("model", "ema1", "ema2"):
        _equal(got[key], ckpt[key], key)
    _equal(got["optimizer"]["state"], ckpt["optimizer"]["state"], "optimizer")
    assert got["step"] == ckpt["step"] == HALF
    samples = [sd["step"] * sd["batch_size"] * sd["world_size"] for sd in (got["loader"], ckpt["loader"])]
    assert samples[0] == samples[1] == HALF * 4  # the same position, in global samples


def _continues_like(run: Path, ref: Path) -> None:
    """The steps after the resume match the uninterrupted run (a rank split only reorders float sums)."""
    torch.testing.assert_close(torch.tensor(_losses(run)[HALF:]), torch.tensor(_losses(ref)[HALF:]))
    a, b = read_checkpoint(run), read_checkpoint(ref)
    assert a["step"] == b["step"] == STEPS
    for key in ("model", "ema1", "ema2"):
        for k in a[key]:
            where = f"{key}/{k}"
            torch.testing.assert_close(
                a[key][k], b[key][k], rtol=1e-4, atol=1e-6, msg=lambda m, w=where: f"{w}: {m}"
            )


@pytest.mark.parametrize("parallel", ["ddp", "fsdp"])
def test_two_ranks_resume_on_one(shards: Path, reference: Path, tmp_path: Path, parallel: str) -> None:
    run = tmp_path / "run"
    _ok(_run("train", _overrides(shards, run, HALF, parallel), ranks=2))
    step_dir = run / "checkpoints" / "step_00000002"
    assert sorted(p.name for p in step_dir.glob("*.distcp")) == [
        "__0_0.distcp",
        "__1_0.distcp",
    ]  # both ranks wrote
    dump = tmp_path / "resumed.pt"
    _ok(_run("inspect", _overrides(shards, run, STEPS, parallel), str(dump), ranks=1))
    _state_is_checkpoint(dump, read_checkpoint(step_dir))
    _continues_like(run, reference)


@pytest.mark.parametrize("parallel", ["ddp", "fsdp"])
def test_one_rank_resumes_on_two(shards: Path, reference: Path, tmp_path: Path, parallel: str) -> None:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    src = reference / "checkpoints" / "step_00000002"
    shutil.copytree(src, run / "checkpoints" / src.name)  # the reference's own step-2 checkpoint
    (run / "checkpoints" / "last").write_text(src.name + "\n")
    shutil.copy(reference / "log.jsonl", run / "log.jsonl")
    dump = tmp_path / "resumed.pt"
    _ok(_run("inspect", _overrides(shards, run, STEPS, parallel), str(dump), ranks=2))
    assert torch.load(dump, weights_only=True)["world"] == 2
    _state_is_checkpoint(dump, read_checkpoint(src))
    _continues_like(run, reference)


def test_kill_9_during_a_dcp_save_resumes_bit_identically(shards: Path, tmp_path: Path) -> None:
    reference = tmp_path / "uninterrupted"  # in a process like the killed one (same thread count)
    _ok(_run("train", _overrides(shards, reference, STEPS)))
    run = tmp_path / "run"
    proc = _run("kill", _overrides(shards, run, STEPS), str(STEPS))
    assert proc.returncode == -9, proc.stderr[-2000:]
    d = run / "checkpoints"
    assert (d / "last").read_text().strip() == "step_00000002"
    assert list((d / "step_00000004").glob("*.distcp")) and not (d / "step_00000004" / ".metadata").exists()
    _ok(_run("train", _overrides(shards, run, STEPS), "resume"))
    assert (d / "last").read_text().strip() == "step_00000004"
    a, b = read_checkpoint(run), read_checkpoint(reference)
    for key in ("model", "ema1", "ema2", "optimizer", "loader", "rng"):
        _equal(a[key], b[key], key)
    assert _losses(run) == _losses(reference)
