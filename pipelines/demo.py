"""The main job, end to end on the built-in procedural data (``make demo``): a laptop, no GPU, < 15 minutes.

synth raw scenes -> ``datakit convert`` on Ray -> ``datakit mix`` -> ``datakit inspect`` / ``preview`` ->
``pointdit train`` (tiny config, CPU) -> ``pointdit eval`` on held-out scenes at 1 and 4 steps (and the
trivial fronto-parallel-plane baseline, aligned the same way) -> ``pointdit predict`` on a few images ->
``demo-out/report.md`` with the pictures and the metric table.

Every stage prints what it did and leaves a ``.done`` stamp holding its settings, so a rerun reuses finished
stages (delete ``demo-out/`` or pass ``--fresh`` to start over). Training checkpoints every 200 steps and a
rerun of an interrupted run resumes from its last checkpoint (``pointdit train --resume``: the same
weights, EMAs, optimizer, loader position and RNG as if it had not stopped). Ctrl-C stops it with one line
and exit code 130. ``--quick`` (``make demo QUICK=1``) is the same journey in a few minutes on fewer, smaller
scenes; ``--smoke`` shrinks everything to seconds (for tests).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from pipelines.real_data import real_data_path

ROOT = Path(__file__).resolve().parent.parent
SHARED_IMAGES = real_data_path("images")  # optional photographs (POINTDIT_REAL_DATA)


@dataclass
class DemoConfig:
    out: str = "demo-out"
    n_train: int = 800
    n_eval: int = 48
    render_size: int = 96
    resolution: int = 64
    train_steps: int = 2400
    batch: int = 16
    workers: int = 2
    eval_steps: tuple[int, ...] = (1, 4)
    seed: int = 0
    checkpoint_every: int = (
        200  # an interrupted run loses at most this many steps (not part of a stage's key)
    )

    @classmethod
    def quick(cls, out: str) -> DemoConfig:
        """Every stage on fewer, smaller scenes: a few minutes on 2 cores."""
        return cls(out=out, n_train=200, n_eval=16, render_size=64, resolution=64, train_steps=800)

    @classmethod
    def smoke(cls, out: str) -> DemoConfig:
        """Seconds: checks the plumbing (tests), not the learning."""
        return cls(
            out=out,
            n_train=24,
            n_eval=6,
            render_size=48,
            resolution=32,
            train_steps=6,
            batch=4,
            checkpoint_every=2,
        )


class Stage:
    """A stamp file records the settings a stage ran with; the stage is skipped when they match."""

    def __init__(self, out: Path, name: str, settings: dict) -> None:
        self.name = name
        self.stamp = out / f".{name}.done"
        self.key = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()

    def done(self) -> bool:
        if self.stamp.exists() and self.stamp.read_text() == self.key:
            print(f"[{self.name}] reusing the finished stage (delete {self.stamp} to redo it)")
            return True
        return False

    def finish(self) -> None:
        self.stamp.write_text(self.key)


def _say(stage: str, text: str) -> None:
    print(f"[{stage}] {text}", flush=True)


def run(cfg: DemoConfig) -> Path:
    from datakit.cli import main as datakit_cli
    from datakit.synth import SynthConfig, write_raw

    t_start = time.time()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    raw_train, raw_eval = out / "raw" / "train", out / "raw" / "eval"
    shards = out / "shards"

    st = Stage(out, "synth", {"n": cfg.n_train, "e": cfg.n_eval, "s": cfg.render_size, "seed": cfg.seed})
    if not st.done():
        _say(
            "synth",
            f"rendering {cfg.n_train} training and {cfg.n_eval} held-out scenes at {cfg.render_size}px",
        )
        for d in (raw_train, raw_eval):
            shutil.rmtree(d, ignore_errors=True)
        write_raw(
            raw_train, SynthConfig(n=cfg.n_train, size=cfg.render_size, seed=cfg.seed, workers=cfg.workers)
        )
        write_raw(
            raw_eval,
            SynthConfig(n=cfg.n_eval, size=cfg.render_size, seed=cfg.seed, split="eval", workers=cfg.workers),
        )
        st.finish()

    st = Stage(out, "convert", {"synth": Stage(out, "synth", {}).stamp.read_text(), "w": cfg.workers})
    if not st.done():
        for name, raw in (("procedural", raw_train), ("procedural_eval", raw_eval)):
            shutil.rmtree(shards / name, ignore_errors=True)
            _say(
                "convert",
                f"datakit convert procedural --src {raw} --out {shards / name} --workers {cfg.workers}",
            )
            code = datakit_cli(
                [
                    "convert",
                    "procedural",
                    "--src",
                    str(raw),
                    "--out",
                    str(shards / name),
                    "--workers",
                    str(cfg.workers),
                    "--shard-size",
                    "32",
                ]
            )
            if code:
                raise SystemExit(f"[convert] failed with exit code {code}")
        st.finish()

    mixture = out / "mixture.parquet"
    st = Stage(out, "mix", {"c": Stage(out, "convert", {}).stamp.read_text()})
    if not st.done():
        _say("mix", f"datakit mix manifests/demo.yaml --root {shards} --out {mixture}")
        if datakit_cli(
            ["mix", str(ROOT / "manifests" / "demo.yaml"), "--root", str(shards), "--out", str(mixture)]
        ):
            raise SystemExit("[mix] failed")
        st.finish()

    _say("inspect", "datakit inspect + preview")
    datakit_cli(["inspect", str(shards / "procedural")])
    datakit_cli(["preview", str(shards / "procedural"), "--n", "6", "--out", str(out / "preview.png")])

    run_dir = out / "run"
    train_settings = {
        "mix": Stage(out, "mix", {}).stamp.read_text(),
        "steps": cfg.train_steps,
        "res": cfg.resolution,
        "batch": cfg.batch,
        "seed": cfg.seed,
    }
    st = Stage(out, "train", train_settings)
    if not st.done():
        from pointdit.train.config import load_config
        from pointdit.train.log import LossSummary, read_log
        from pointdit.train.trainer import train

        resume = _resumable(run_dir, out / ".train.started", st.key)
        if not resume:
            shutil.rmtree(run_dir, ignore_errors=True)
        (out / ".train.started").write_text(st.key)  # the run in run/ has these settings
        overrides = [
            f"data.source={mixture}",
            f"run.out={run_dir}",
            f"run.max_steps={cfg.train_steps}",
            f"model.resolution={cfg.resolution}",
            f"data.global_batch={cfg.batch}",
            f"run.seed={cfg.seed}",
            f"log.image_every={max(1, cfg.train_steps // 3)}",
            f"run.checkpoint_every={cfg.checkpoint_every}",
            f"log.progress={str(sys.stderr.isatty()).lower()}",  # a bar for a person, none in a log file
        ]
        _say(
            "train",
            "pointdit train --config configs/tiny.yaml "
            + " ".join(f"--set {o}" for o in overrides)
            + (" --resume" if resume else ""),
        )
        result = train(load_config(ROOT / "configs" / "tiny.yaml", overrides), resume=resume)
        summary = LossSummary.of(read_log(run_dir))
        _say("train", f"{result.step} steps, {summary.text() if summary else 'no loss logged'}")
        st.finish()
    checkpoint = run_dir / "checkpoints" / "last.pt"

    eval_dir = out / "eval"
    st = Stage(out, "eval", {"train": Stage(out, "train", train_settings).key, "steps": cfg.eval_steps})
    if not st.done():
        from pointdit.evaluate.runner import EvalConfig, run_evaluation

        shutil.rmtree(eval_dir, ignore_errors=True)
        _say(
            "eval",
            f"pointdit eval --checkpoint {checkpoint} --mixture {shards / 'procedural_eval'} "
            f"--resolution {cfg.resolution} --steps {' '.join(map(str, cfg.eval_steps))}",
        )
        report = run_evaluation(
            EvalConfig(
                checkpoint=str(checkpoint),
                mixture=str(shards / "procedural_eval"),
                resolution=cfg.resolution,
                steps=tuple(cfg.eval_steps),
                out=str(eval_dir),
                device="cpu",
                batch_size=8,
                baseline=True,
            )
        )
        print(report.markdown())
        st.finish()

    pred_dir = out / "predict"
    st = Stage(out, "predict", {"train": Stage(out, "train", train_settings).key})
    if not st.done():
        from pointdit.predict import PredictConfig, run_predict

        shutil.rmtree(pred_dir, ignore_errors=True)
        images = [str(p / "rgb.png") for p in sorted((raw_eval / "scenes").iterdir())[:2]]
        if SHARED_IMAGES.is_dir():
            images += [str(p) for p in sorted(SHARED_IMAGES.iterdir())[:2]]
        _say("predict", f"pointdit predict {' '.join(images)} --checkpoint {checkpoint} --out {pred_dir}")
        run_predict(PredictConfig(inputs=images, checkpoint=str(checkpoint), out=str(pred_dir), device="cpu"))
        st.finish()

    report_path = write_report(cfg, out, time.time() - t_start)
    _say("report", f"wrote {report_path}")
    return report_path


def _resumable(run_dir: Path, started: Path, key: str) -> bool:
    """Whether ``run_dir`` holds a checkpoint of an interrupted training with these settings (``key``)."""
    from pointdit.train.checkpoint import latest_checkpoint

    same = started.exists() and started.read_text() == key
    return same and latest_checkpoint(run_dir) is not None


def _interrupted(exc: BaseException | None) -> bool:
    """Ctrl-C, or an error raised while Ctrl-C unwound (a checkpoint's zip writer, interrupted mid-file, fails
    in its clean-up and replaces the KeyboardInterrupt with a RuntimeError that has it as its context)."""
    seen = 0
    while exc is not None and seen < 20:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def write_report(cfg: DemoConfig, out: Path, seconds: float) -> Path:
    from pipelines.report import demo_report

    text = demo_report(out, asdict(cfg), seconds)
    path = out / "report.md"
    path.write_text(text)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-out")
    ap.add_argument("--fresh", action="store_true", help="delete the output folder first")
    size = ap.add_mutually_exclusive_group()
    size.add_argument(
        "--quick",
        action="store_true",
        help="every stage on fewer, smaller scenes: a few minutes (make demo QUICK=1)",
    )
    size.add_argument("--smoke", action="store_true", help="seconds: checks the plumbing, not the learning")
    ap.add_argument("--train-steps", type=int, default=None, help="training steps (default: the mode's)")
    ap.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        help="steps between training checkpoints, where a rerun after Ctrl-C resumes (default: 200; --smoke: 2)",
    )
    args = ap.parse_args(argv)
    for name in ("train_steps", "checkpoint_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            print(f"demo: --{name.replace('_', '-')}={value}: expected an integer >= 1", file=sys.stderr)
            return 2
    make = DemoConfig.quick if args.quick else DemoConfig.smoke if args.smoke else DemoConfig
    cfg = make(out=args.out)
    if args.train_steps is not None:
        cfg.train_steps = args.train_steps
    if args.checkpoint_every is not None:
        cfg.checkpoint_every = args.checkpoint_every
    if args.fresh:
        shutil.rmtree(cfg.out, ignore_errors=True)
    try:
        run(cfg)
    except BaseException as exc:
        if not _interrupted(exc):
            raise
        lead = "\n" if sys.stderr.isatty() else ""  # past the ^C the terminal echoed
        print(
            f"{lead}demo: interrupted; run the same command again to continue (finished stages are reused, "
            f"training resumes from its last checkpoint in {Path(cfg.out) / 'run' / 'checkpoints'})",
            file=sys.stderr,
            flush=True,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
