"""`pointdit` on bad input: one line on stderr naming the input, exit code 2, and nothing written or run."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from pointdit.cli import main
from tests.test_evaluate import make_checkpoint, one_torch_thread  # noqa: F401 (autouse fixture)

TINY = str(Path(__file__).resolve().parent.parent / "configs" / "tiny.yaml")


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A converted benchmark (2 samples), a good checkpoint, a malicious one and an image."""
    import cv2

    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    base = tmp_path_factory.mktemp("cli_errors")
    write_raw(base / "raw", SynthConfig(n=2, size=24, seed=0), progress=False)
    convert(ConvertConfig("procedural", base / "raw", base / "bench", use_ray=False, progress=False))
    good, _ = make_checkpoint(base / "run", resolution=16)
    evil = base / "evil.pt"
    state = {k: {} for k in ("ema1", "ema2", "optimizer", "loader", "rng", "config")}
    torch.save({**state, "step": 0, "model": {"w": _Evil(base / "pwned")}}, evil)
    image = base / "img.png"
    cv2.imwrite(str(image), np.full((20, 26, 3), 120, np.uint8))
    not_parquet = base / "mix.parquet"
    not_parquet.write_text("hello")
    return {
        "base": base,
        "bench": base / "bench",
        "good": good,
        "evil": evil,
        "image": image,
        "np": not_parquet,
    }


def _fails(argv: list[str], capsys, *expected: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for text in expected:
        assert text in err, err
    return err


# ------------------------------------------------------------------------------------------------ checkpoints


def test_predict_refuses_a_malicious_checkpoint(world, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    argv = ["predict", str(world["image"]), "--checkpoint", str(world["evil"]), "--out", str(out)]
    _fails(argv + ["--device", "cpu"], capsys, str(world["evil"]), "refused to load", "posix.system")
    assert not (world["base"] / "pwned").exists()
    assert not out.exists()


def test_eval_refuses_a_malicious_checkpoint(world, tmp_path, capsys) -> None:
    argv = ["eval", "--checkpoint", str(world["evil"]), "--mixture", str(world["bench"])]
    _fails(argv + ["--out", str(tmp_path / "r"), "--device", "cpu", "--quiet"], capsys, "refused to load")
    assert not (world["base"] / "pwned").exists()


# ------------------------------------------------------------------------------------------------ predict


def test_predict_out_naming_an_existing_file(world, tmp_path, capsys) -> None:
    out = tmp_path / "result.txt"
    out.write_text("keep me")
    argv = ["predict", str(world["image"]), "--checkpoint", str(world["good"]), "--out", str(out)]
    _fails(argv, capsys, str(out), "existing file")
    assert out.read_text() == "keep me"


def test_predict_bad_steps(world, tmp_path, capsys) -> None:
    argv = ["predict", str(world["image"]), "--checkpoint", str(world["good"]), "--out", str(tmp_path / "o")]
    _fails(argv + ["--steps", "0"], capsys, "steps=0", "expected an integer >= 1")
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------------ eval


def test_eval_refuses_an_empty_manifest(world, tmp_path, capsys) -> None:
    from datakit.format.manifest import write_manifest

    empty = tmp_path / "empty"
    empty.mkdir()
    write_manifest(empty, [], "nyuv2", "1")
    report = tmp_path / "report"
    argv = ["eval", "--checkpoint", str(world["good"]), "--mixture", str(empty), "--out", str(report)]
    _fails(argv + ["--device", "cpu", "--quiet"], capsys, "nothing to evaluate", "nyuv2", "0 samples")
    assert not report.exists()


def test_eval_non_parquet_mixture_says_what_it_is(world, tmp_path, capsys) -> None:
    argv = ["eval", "--checkpoint", str(world["good"]), "--mixture", str(world["np"])]
    _fails(
        argv + ["--out", str(tmp_path / "r"), "--quiet"],
        capsys,
        str(world["np"]),
        "a text file of 5 bytes starting 'hello'",
        "expected a parquet manifest or mixture",
    )


def test_eval_out_naming_an_existing_file(world, tmp_path, capsys) -> None:
    out = tmp_path / "report.md"
    out.write_text("x")
    argv = ["eval", "--checkpoint", str(world["good"]), "--mixture", str(world["bench"]), "--out", str(out)]
    _fails(argv + ["--quiet"], capsys, str(out), "existing file")


# ------------------------------------------------------------------------------------------------ train


@pytest.mark.parametrize(
    "override, expected",
    [
        ("run.checkpoint_every=0", "run.checkpoint_every=0: expected an integer >= 1"),
        ("log.every=0", "log.every=0: expected an integer >= 1"),
        ("optim.blr=[1,2]", "optim.blr=[1, 2]: expected a number > 0"),
        ("optim.betas=foo", "optim.betas='foo': expected a list of 2 numbers"),
    ],
)
def test_train_bad_override_fails_before_writing(world, tmp_path, capsys, override, expected) -> None:
    out = tmp_path / "run"
    argv = ["train", "--config", TINY, "--source", str(world["bench"]), "--out", str(out), "--set", override]
    _fails(argv, capsys, "pointdit train: error:", expected)
    assert not out.exists()


@pytest.mark.parametrize(
    "text, expected", [("model: {name: tiny\n", "not valid YAML"), ("[1, 2]\n", "expected a mapping")]
)
def test_train_bad_config_file(world, tmp_path, capsys, text, expected) -> None:
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(text)
    out = tmp_path / "run"
    _fails(
        ["train", "--config", str(cfg), "--source", str(world["bench"]), "--out", str(out)], capsys, str(cfg)
    )
    assert not out.exists()


def test_train_non_parquet_source(world, tmp_path, capsys) -> None:
    out = tmp_path / "run"
    argv = ["train", "--config", TINY, "--source", str(world["np"]), "--out", str(out), "--max-steps", "1"]
    _fails(argv, capsys, str(world["np"]), "a text file of 5 bytes", "expected a parquet manifest or mixture")
    assert not out.exists()


def test_eval_parquet_that_is_no_manifest(world, tmp_path, capsys) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"a": [1, 2]}), other)
    argv = ["eval", "--checkpoint", str(world["good"]), "--mixture", str(other), "--out", str(tmp_path / "r")]
    _fails(argv + ["--quiet"], capsys, str(other), "not a manifest or mixture", "lacks columns")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("command", ["inspect", "verify", "preview"])
def test_datakit_describes_a_non_parquet_manifest(world, tmp_path, capsys, command) -> None:
    """The description lives in the one parquet reader (datakit.format.manifest), so every datakit command gets it."""
    from datakit.cli import main as datakit_main

    argv = [command, str(world["np"])] + (["--out", str(tmp_path / "p.png")] if command == "preview" else [])
    datakit_main(argv)
    out = capsys.readouterr()
    assert "a text file of 5 bytes starting 'hello'" in out.err + out.out
