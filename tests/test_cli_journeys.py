"""`pointdit` the way a user runs it: `pointdit bench --model`, `pointdit train --resume` keeping the run's
config, and the numeric options of train / eval / predict / bench checked before any work (one line)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pointdit.cli import OPTION_RULES, main
from pointdit.train import checkpoint as ckpt
from tests.fixtures.shards import procedural_dataset
from tests.test_evaluate import one_torch_thread  # noqa: F401 (autouse fixture)

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "tiny.yaml")
QUIET = ["--set", "log.progress=false", "--set", "log.tensorboard=false", "--set", "log.image_every=0"]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return procedural_dataset(tmp_path_factory.mktemp("journeys"), n=8, size=32)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_bench_model_runs_the_trainers_step_as_a_command() -> None:
    """The README's `pointdit bench` as a subprocess: it times the trainer's own step and prints its line."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "pointdit.cli", "bench", "--model", "tiny", "--resolution", "32"]
    argv += ["--batch", "2", "--steps", "1", "--warmup", "1", "--device", "cpu"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout
    assert lines[0].startswith("tiny @ 32px, batch 2, cpu: ") and "samples/s" in lines[0], lines[0]
    assert "the trainer's step" in lines[0]
    loss = float(lines[0].rsplit("loss ", 1)[1].rstrip(")"))
    assert 0 < loss < 100  # a real loss of the trainer's FlowLoss, not a placeholder
    # --config (a YAML file for `train`) is not a bench option any more
    old = subprocess.run(
        argv[:4] + ["--config", "tiny"], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert old.returncode == 2 and "unrecognized arguments: --config tiny" in old.stderr, old.stderr


def test_resume_refuses_a_changed_config_and_keeps_the_runs(data: Path, tmp_path: Path, capsys) -> None:
    """A run trained at resolution 32, batch 4; resumed with the README's command (no overrides: the recipe's
    64 and 16) it is refused, naming both fields with both values, and nothing is written; resumed with no
    --config at all it continues with RUN/config.yaml, applying and saying the safe change (max steps)."""
    run = tmp_path / "run"
    base = ["train", "--source", str(data / "manifest.parquet"), "--out", str(run)]
    first = [*base, "--config", TINY, "--max-steps", "2", *QUIET]
    first += [
        "--set",
        "model.resolution=32",
        "--set",
        "data.global_batch=4",
        "--set",
        "run.checkpoint_every=1",
    ]
    assert main(first) == 0
    capsys.readouterr()
    saved = (run / "config.yaml").read_bytes()
    before = [p.name for p in ckpt.list_checkpoints(run)]

    assert main([*base, "--config", TINY, "--max-steps", "4", "--resume"]) == 2
    err = _one_line_error(capsys)
    assert "model.resolution: run 32, now 64" in err, err
    assert "data.global_batch: run 4, now 16" in err, err
    assert "run.max_steps" not in err.split(" in ", 1)[1].split(": a resumed run")[0]  # safe: not refused
    assert (run / "config.yaml").read_bytes() == saved  # the run's config is not rewritten
    assert [p.name for p in ckpt.list_checkpoints(run)] == before

    assert main([*base, "--max-steps", "4", "--resume"]) == 0  # no --config / --set: the run's own config
    out = capsys.readouterr().out
    assert "resume: applying run.max_steps 2 -> 4" in out, out
    assert "resumed from" in out and "at step 2" in out, out
    state = ckpt.load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["step"] == 4
    assert state["config"]["model"]["resolution"] == 32 and state["config"]["data"]["global_batch"] == 4
    assert state["model_config"]["resolution"] == 32


def test_resume_without_config_needs_a_run(tmp_path: Path, capsys) -> None:
    assert main(["train", "--out", str(tmp_path / "nothing"), "--resume"]) == 2
    err = _one_line_error(capsys)
    assert "--resume without --config" in err and str(tmp_path / "nothing" / "config.yaml") in err


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (
            ["eval", "--checkpoint", "c.pt", "--resolution", "-64"],
            "--resolution=-64: expected an integer >= 1",
        ),
        (["eval", "--checkpoint", "c.pt", "--steps", "1", "0"], "--steps=0: expected an integer >= 1"),
        (["eval", "--checkpoint", "c.pt", "--batch-size", "0"], "--batch-size=0: expected an integer >= 1"),
        (["eval", "--checkpoint", "c.pt", "--limit", "-1"], "--limit=-1: expected an integer >= 1"),
        (["eval", "--checkpoint", "c.pt", "--seeds", "-3"], "--seeds=-3: expected an integer >= 0"),
        (["eval", "--checkpoint", "c.pt", "--max-norm", "nan"], "--max-norm=nan: expected a number > 0"),
        (["predict", "i.png", "--checkpoint", "c.pt", "--out", "o", "--resolution", "0"], "--resolution=0"),
        (["predict", "i.png", "--checkpoint", "c.pt", "--out", "o", "--steps", "-2"], "--steps=-2"),
        (["predict", "i.png", "--checkpoint", "c.pt", "--out", "o", "--seed", "-1"], "--seed=-1"),
        (["train", "--config", TINY, "--max-steps", "0"], "--max-steps=0: expected an integer >= 1"),
        (["bench", "--batch", "0"], "--batch=0: expected an integer >= 1"),
        (["bench", "--warmup", "-1"], "--warmup=-1: expected an integer >= 0"),
    ],
)
def test_numeric_options_are_checked_before_any_work(argv, expected, tmp_path, capsys, monkeypatch) -> None:
    """Each bad value is one line naming the option, the value and what is allowed, before a checkpoint or a
    file is opened (the checkpoint c.pt does not exist: a later check would name it instead)."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = _one_line_error(capsys)
    assert expected in err, err
    assert "c.pt" not in err and not (tmp_path / "o").exists()


def test_every_numeric_option_has_a_rule() -> None:
    """Every int / float option of the four commands is in OPTION_RULES (a new one cannot skip the check)."""
    from pointdit.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, cmd in sub.choices.items():
        numeric = {a.dest for a in cmd._actions if a.type in (int, float)}
        assert numeric == set(OPTION_RULES.get(name, {})), name


def test_no_ema_help_names_the_checkpoints_decay(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "0.9999" not in text and "optim.ema_decays[0] of the checkpoint's config" in text


def test_a_resume_may_move_the_shard_cache_but_not_the_data(tmp_path: Path) -> None:
    """The node-local cache is where a node keeps bytes it read, not what the run reads: a resume on another
    node (another local disk, another size) applies it; another data source is still refused."""
    from pointdit.train.config import check_resume, load_config

    tiny = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
    saved = load_config(
        tiny, ["data.source=a.parquet", "data.cache_dir=/ssd0/cache", "data.cache_limit=10GB"]
    )
    moved = load_config(tiny, ["data.source=a.parquet", "data.cache_dir=/ssd1/cache", "data.cache_limit=5GB"])
    assert [c.name for c in check_resume(saved, moved, "RUN/config.yaml")] == [
        "data.cache_dir",
        "data.cache_limit",
    ]
    other = load_config(
        tiny, ["data.source=b.parquet", "data.cache_dir=/ssd0/cache", "data.cache_limit=10GB"]
    )
    with pytest.raises(ValueError, match="data.source"):
        check_resume(saved, other, "RUN/config.yaml")
