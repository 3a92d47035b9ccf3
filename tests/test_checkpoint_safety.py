"""Checkpoints are untrusted input: a crafted pickle is refused without running, old-format files convert
safely, the RNG states round-trip as plain data, and start-up removes only the temp files of dead saves."""

from __future__ import annotations

import os
import pickle
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pointdit.train import checkpoint as ckpt
from tests.fixtures.shards import procedural_dataset


class _Evil:
    """Unpickling this calls ``func(*args)``: what an attacker's checkpoint does."""

    def __init__(self, func, *args) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _state(**extra) -> dict:
    state = {
        "model": {"w": torch.ones(2)},
        "ema1": {"w": torch.ones(2)},
        "ema2": {"w": torch.ones(2)},
        "optimizer": {},
        "step": 3,
        "loader": {},
        "rng": {},
        "config": {},
    }
    state.update(extra)
    return state


def _payloads(marker: Path) -> dict[str, _Evil]:
    return {
        "os.system": _Evil(os.system, f"touch {marker}"),
        "open": _Evil(open, str(marker), "w"),
        "subprocess": _Evil(subprocess.call, ["touch", str(marker)]),
    }


@pytest.mark.parametrize("payload", ["os.system", "open", "subprocess"])
@pytest.mark.parametrize("container", ["torch.save", "raw pickle"])
def test_malicious_checkpoint_is_refused_without_running(
    tmp_path: Path, payload: str, container: str
) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    state = _state(model={"w": _payloads(marker)[payload]})
    if container == "torch.save":
        torch.save(state, evil)
    else:
        evil.write_bytes(pickle.dumps(state, protocol=2))
    with pytest.raises(RuntimeError, match="refused") as info:
        ckpt.load_checkpoint(evil)
    assert isinstance(info.value, ckpt.UnsafeCheckpointError)
    msg = str(info.value)
    assert str(evil) in msg and "refused" in msg and "\n" not in msg
    assert not marker.exists(), "the pickle's code ran"


def _train_state(step: int = 5) -> dict:
    return _state(
        step=step,
        rng=ckpt.rng_state(),
        config={"run": {"betas": (0.9, 0.95), "max_steps": None}},
        optimizer={"state": {0: {"step": torch.tensor(3.0)}}, "param_groups": [{"betas": (0.9, 0.95)}]},
    )


def test_trainer_checkpoints_hold_only_tensors_and_plain_data(tmp_path: Path) -> None:
    path = ckpt.save_checkpoint(tmp_path, _train_state())
    assert torch.serialization.get_unsafe_globals_in_checkpoint(path) == []
    state = torch.load(path, weights_only=True)  # plain torch, no allow-list
    assert state["step"] == 5 and state["config"]["run"]["betas"] == (0.9, 0.95)


def test_rng_states_round_trip_through_a_checkpoint(tmp_path: Path) -> None:
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.normal()  # a cached Gaussian is part of NumPy's state
    path = ckpt.save_checkpoint(tmp_path, _train_state())
    expected = (torch.rand(3), np.random.normal(size=3), [random.random() for _ in range(3)])
    torch.manual_seed(9)
    np.random.seed(9)
    random.seed(9)
    ckpt.set_rng_state(ckpt.load_checkpoint(path)["rng"])
    got = (torch.rand(3), np.random.normal(size=3), [random.random() for _ in range(3)])
    assert torch.equal(expected[0], got[0])
    np.testing.assert_array_equal(expected[1], got[1])
    assert expected[2] == got[2]


def test_old_format_checkpoint_converts_safely(tmp_path: Path) -> None:
    """Before this format the trainer pickled NumPy's state as an ndarray: read with exactly the array
    globals allowed, converted to the plain form, and it restores the same stream."""
    np.random.seed(4)
    legacy_rng = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    expected = np.random.random(4)
    path = tmp_path / "old.pt"
    torch.save(_state(rng=legacy_rng), path)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(path)  # it does need the allow-list
    state = ckpt.load_checkpoint(path)
    assert isinstance(state["rng"]["numpy"], dict) and isinstance(state["rng"]["numpy"]["keys"], torch.Tensor)
    np.random.seed(0)
    ckpt.set_rng_state(state["rng"])
    np.testing.assert_array_equal(np.random.random(4), expected)
    # re-saved, it is the new format
    again = ckpt.save_checkpoint(tmp_path / "again", state)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(again) == []


@pytest.mark.parametrize("dtype", [np.float64, np.uint32])  # float64: not allow-listed; uint32: wrong slot
def test_arrays_outside_the_old_rng_slot_are_refused(tmp_path: Path, dtype) -> None:
    path = tmp_path / "arrays.pt"
    torch.save(_state(config={"x": np.zeros(3, dtype)}), path)
    with pytest.raises(RuntimeError, match="arrays.pt.*refused"):
        ckpt.load_checkpoint(path)


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "not a readable checkpoint"),
        (b"PK\x03\x04 garbage that is no zip", "not a readable checkpoint"),
        ([1, 2, 3], "not a checkpoint"),
        ({"model": {}}, "lacks"),
        (pickle.dumps([1, 2, 3], protocol=2), "not a readable checkpoint"),  # no torch magic number
        (pickle.dumps({"model": {}}, protocol=4), "refused to load: not a pickle the safe loader reads"),
    ],
)
def test_damaged_checkpoints_name_the_file(tmp_path: Path, content, match: str) -> None:
    path = tmp_path / "bad.pt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    with pytest.raises(RuntimeError, match=match) as info:
        ckpt.load_checkpoint(path)
    assert str(path) in str(info.value)


def test_weights_that_are_not_tensors_are_refused(tmp_path: Path) -> None:
    path = ckpt.save_checkpoint(tmp_path, _state(ema1={"w": [1.0, 2.0]}))
    with pytest.raises(RuntimeError, match="ema1"):
        ckpt.load_checkpoint(path)


# ------------------------------------------------------------------------------------------------ stale temps


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_remove_stale_temps_only_removes_dead_writers_files(tmp_path: Path) -> None:
    run = tmp_path / "run"
    d = ckpt.checkpoint_dir(run)
    d.mkdir(parents=True)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.2)
        files = {
            "dead": d / f".tmp-{_dead_pid()}-step_00000003.pt",
            "dead_last": d / f".tmp-{_dead_pid()}-last.pt",
            "dead_uuid": d / f".tmp-{_dead_pid()}-0badc0de-step_00000004.pt",  # datakit.temp_path's scheme
            "live_uuid": d / f".tmp-{live.pid}-0badc0de-last.pt",
            "own": d / f".tmp-{os.getpid()}-step_00000006.pt",
            "live": d / f".tmp-{live.pid}-step_00000009.pt",  # a running writer's file: kept
            "reused": d / f".tmp-{live.pid}-step_00000012.pt",  # older than that process: its PID was reused
            "other_name": d / ".tmp-notes.pt",
            "real": d / "step_00000003.pt",
            "outside": run / f".tmp-{_dead_pid()}-step_00000003.pt",  # not in the checkpoint dir
        }
        for p in files.values():
            p.write_bytes(b"x" * 10)
        hour_ago = time.time() - 3600
        os.utime(files["reused"], (hour_ago, hour_ago))
        removed = ckpt.remove_stale_temps(run)
        assert sorted(p.name for p, _ in removed) == sorted(
            files[k].name for k in ("dead", "dead_last", "dead_uuid", "own", "reused")
        )
        assert all(size == 10 for _, size in removed)
        for key in ("live", "live_uuid", "other_name", "real", "outside"):
            assert files[key].exists(), key
        for key in ("dead", "dead_last", "dead_uuid", "own", "reused"):
            assert not files[key].exists(), key
    finally:
        live.kill()
        live.wait()
    assert ckpt.remove_stale_temps(tmp_path / "no_such_run") == []


# ------------------------------------------------------------------------------------------------ the trainer


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return procedural_dataset(tmp_path_factory.mktemp("ckpt_safety_data"), n=8)


def _cfg(shards: Path, out: Path, steps: int, *extra: str):
    from pointdit.train.config import load_config

    overrides = [
        f"data.source={shards / 'manifest.parquet'}",
        f"run.out={out}",
        f"run.max_steps={steps}",
        "model.resolution=32",
        "data.global_batch=4",
        "run.checkpoint_every=3",
        "log.every=1",
        "log.image_every=0",
        "log.tensorboard=false",
        "log.progress=false",
        *extra,
    ]
    return load_config(Path(__file__).resolve().parent.parent / "configs" / "tiny.yaml", overrides)


def _evil_file(path: Path, marker: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(_state(model={"w": _Evil(os.system, f"touch {marker}")}), path)
    return path


def test_resume_and_init_from_refuse_a_malicious_checkpoint(shards: Path, tmp_path: Path) -> None:
    from pointdit.train.trainer import train

    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    _evil_file(run / "checkpoints" / "last.pt", marker)
    with pytest.raises(RuntimeError, match=r"last\.pt: refused to load"):
        train(_cfg(shards, run, 2), resume=True)
    evil = _evil_file(tmp_path / "stage1.pt", marker)
    with pytest.raises(RuntimeError, match=r"stage1\.pt: refused to load"):
        train(_cfg(shards, tmp_path / "stage2", 2, f"run.init_from={evil}"))
    assert not marker.exists()
    assert not (tmp_path / "stage2").exists()  # refused before the run wrote anything


def test_trainer_start_up_removes_stale_checkpoint_temps(shards: Path, tmp_path: Path) -> None:
    from pointdit.train.trainer import train

    run = tmp_path / "run"
    d = ckpt.checkpoint_dir(run)
    d.mkdir(parents=True)
    stale = d / f".tmp-{_dead_pid()}-step_00000003.pt"
    stale.write_bytes(b"half a checkpoint")
    sibling = tmp_path / "other_run" / "checkpoints" / stale.name  # another run's dir: not ours to clean
    sibling.parent.mkdir(parents=True)
    sibling.write_bytes(b"x")
    train(_cfg(shards, run, 1))
    assert not stale.exists()
    assert sibling.exists()
    assert not [p for p in d.iterdir() if p.name.startswith(".tmp")]


def test_log_has_one_row_per_step_after_a_resume(shards: Path, tmp_path: Path, monkeypatch) -> None:
    """Killed after logging steps 4-6 but before checkpointing 6: the resume recomputes 4-6 and the log ends
    with each step once, the resumed rows replacing the lost ones."""
    import json

    from pointdit.train.trainer import train

    run = tmp_path / "run"
    train(_cfg(shards, run, 3))
    real_save = torch.save

    def dying_save(obj, f, *a, **k):
        raise KeyboardInterrupt  # killed while writing the step-6 checkpoint

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(shards, run, 6), resume=True)
    monkeypatch.setattr(torch, "save", real_save)
    with open(run / "log.jsonl", "a") as f:
        f.write('{"step": 7, "loss')  # and a torn line from the kill
    first = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()[:6]]
    res = train(_cfg(shards, run, 6), resume=True)
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [r["loss"] for r in rows[:3]] == [r["loss"] for r in first[:3]]
    assert [r["loss"] for r in rows[3:]] == pytest.approx(res.losses)
    assert [r["loss"] for r in rows[3:]] == [r["loss"] for r in first[3:6]]  # exact resume: same values
