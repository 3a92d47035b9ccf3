"""The main job end to end: the smoke form (every stage, a rerun reuses them), the documented quick form as a user
runs it (slow), Ctrl-C (one line, exit 130) and a rerun that resumes training, and one loss summary for the
demo's log and its report."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipelines.demo import DemoConfig, run
from pointdit.train.log import LossSummary, read_log

ROOT = Path(__file__).resolve().parent.parent
LOSS_LINE = re.compile(r"loss (\d+\.\d{4}) -> (\d+\.\d{4}) \(mean of the first and last (\d+) logged steps\)")


def test_smoke_demo_runs_every_stage_and_reuses_them(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    report = run(DemoConfig.smoke(str(out)))
    text = report.read_text()
    for needle in (
        "## Training",
        "## Held-out evaluation",
        "baseline: fronto-parallel plane",
        "## Prediction",
    ):
        assert needle in text
    for rel in ("preview.png", "pictures/loss_curve.png", "run/checkpoints/last.pt", "eval/summary.json"):
        assert (out / rel).exists(), rel
    assert list((out / "predict").glob("*.ply")) and list((out / "pictures").glob("cloud_*.png"))
    rows = json.loads((out / "eval" / "summary.json").read_text())["rows"]
    assert any(r["setting"].startswith("baseline") for r in rows)
    # the demo's log line and its report give the same loss figures (one definition, LossSummary)
    log_line = LOSS_LINE.search(capsys.readouterr().out)
    assert log_line and log_line.group(0) in text
    run(DemoConfig.smoke(str(out)))  # second run: everything reused
    log = capsys.readouterr().out
    for stage in ("synth", "convert", "mix", "train", "eval", "predict"):
        assert f"[{stage}] reusing the finished stage" in log


def test_loss_summary_is_the_mean_of_the_first_and_last_tenth_of_the_logged_steps() -> None:
    rows = [{"step": 10 * (i + 1), "loss": float(i)} for i in range(40)]  # losses 0..39, k = 4
    s = LossSummary.of(rows)
    assert (s.steps, s.k, s.first, s.last) == (400, 4, 1.5, 37.5)
    assert s.text() == "loss 1.5000 -> 37.5000 (mean of the first and last 4 logged steps)"
    one = LossSummary.of([{"step": 3, "loss": 2.0, "time": 0}, {"step": 4, "time": 0}])  # a row without loss
    assert (one.steps, one.k, one.first, one.last) == (3, 1, 2.0, 2.0)
    assert LossSummary.of([]) is None


def test_report_and_demo_log_share_the_loss_summary(tmp_path: Path) -> None:
    """The report's training line is ``LossSummary.text()`` of the run's log, as the demo prints it."""
    from pipelines.report import demo_report

    out = tmp_path / "demo"
    (out / "run").mkdir(parents=True)
    (out / "eval").mkdir()
    rows = [{"step": 10 * i, "loss": 3.0 / i, "samples_per_s": 50.0} for i in range(1, 31)]
    (out / "run" / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"step": 31, "lo')
    (out / "eval" / "summary.json").write_text(json.dumps({"rows": []}))
    text = demo_report(out, {}, 60.0)
    summary = LossSummary.of(read_log(out / "run"))  # the torn last line is skipped
    assert summary.steps == 300 and f"300 steps; {summary.text()}" in text


def test_ctrl_c_during_a_checkpoint_write_counts_as_ctrl_c() -> None:
    """torch.save interrupted mid-file fails in its clean-up ("unexpected pos"), replacing the KeyboardInterrupt
    with a RuntimeError whose context it is: still Ctrl-C for the demo (one line, 130), not a traceback."""
    from pipelines.demo import _interrupted

    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos") from None
    except RuntimeError as exc:
        wrapped = exc
    assert wrapped.__cause__ is None and isinstance(wrapped.__context__, KeyboardInterrupt)
    assert _interrupted(wrapped) and _interrupted(KeyboardInterrupt())
    assert not _interrupted(RuntimeError("a real failure")) and not _interrupted(None)


def test_make_demo_quick_runs_the_quick_mode() -> None:
    """`make demo QUICK=1` is `python -m pipelines.demo --quick`; plain `make demo` is the full demo."""
    import shutil

    if shutil.which("make") is None:
        pytest.skip("no make on this machine")

    def recipe(*args: str) -> str:
        dry = subprocess.run(
            ["make", "-n", "demo", *args], cwd=ROOT, capture_output=True, text=True, timeout=60
        )
        assert dry.returncode == 0, dry.stderr
        return next(line for line in dry.stdout.splitlines() if "pipelines.demo" in line)

    assert recipe("QUICK=1").split()[-2:] == ["pipelines.demo", "--quick"]
    assert recipe().split()[-1] == "pipelines.demo"


def _demo(out: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    argv = [sys.executable, "-m", "pipelines.demo", "--out", str(out), *args]
    return subprocess.Popen(
        argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


class _Reader:
    """Collects a pipe's text in a thread, so the test can watch it while the process runs."""

    def __init__(self, pipe) -> None:
        self.text = ""
        self.thread = threading.Thread(target=self._read, args=(pipe,), daemon=True)
        self.thread.start()

    def _read(self, pipe) -> None:
        for chunk in iter(lambda: pipe.read(1), ""):
            self.text += chunk


@pytest.mark.slow
def test_ctrl_c_is_one_line_and_exit_130_and_a_rerun_resumes_training(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    args = ("--smoke", "--train-steps", "120", "--checkpoint-every", "10")
    proc = _demo(out, *args)
    stdout, stderr = _Reader(proc.stdout), _Reader(proc.stderr)
    ckpts = out / "run" / "checkpoints"
    deadline = time.monotonic() + 300
    while not (ckpts.is_dir() and any(p.name.startswith("step_") for p in ckpts.iterdir())):
        assert proc.poll() is None, stderr.text
        assert time.monotonic() < deadline, "no checkpoint within 300 s"
        time.sleep(0.2)
    time.sleep(1.0)
    before = len(stderr.text)
    proc.send_signal(signal.SIGINT)  # what Ctrl-C sends
    assert proc.wait(timeout=120) == 130
    stdout.thread.join(10)
    stderr.thread.join(10)
    after = stderr.text[before:]
    assert "Traceback" not in stderr.text
    assert len(after.strip().splitlines()) == 1, after
    assert after.startswith("demo: interrupted;") and "run the same command again" in after
    assert "[train]" in stdout.text and "[eval]" not in stdout.text

    done = subprocess.run(
        [sys.executable, "-m", "pipelines.demo", "--out", str(out), *args],
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    resumed = re.search(r"resumed from \S+ at step (\d+)", done.stdout)
    assert resumed and int(resumed.group(1)) >= 10, done.stdout
    assert "--resume" in done.stdout and "[train] 120 steps" in done.stdout
    steps = [r["step"] for r in read_log(out / "run")]
    assert steps == sorted(set(steps)) and steps[-1] == 120  # one row per logged step, resumed or not


@pytest.mark.slow
def test_quick_demo_runs_end_to_end_as_documented(tmp_path: Path) -> None:
    """`python -m pipelines.demo --quick` (what `make demo QUICK=1` runs) in a subprocess, end to end; its log
    line and its report give the same loss figures."""
    out = tmp_path / "demo"
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "pipelines.demo", "--quick", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = (out / "report.md").read_text()
    cfg = DemoConfig.quick(str(out))
    assert f"[train] {cfg.train_steps} steps" in done.stdout
    log_line = LOSS_LINE.search(done.stdout)
    assert log_line and log_line.group(0) in report, (log_line, report[:2000])
    assert float(log_line.group(2)) < float(log_line.group(1))  # it learned something in a few minutes
    assert list((out / "predict").glob("*.ply")) and (out / "eval" / "summary.json").exists()
    print(f"quick demo: {time.monotonic() - t0:.0f} s")
