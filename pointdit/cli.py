"""`pointdit`: train | eval | predict | bench."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from datakit import FieldError, Rule, show_defaults
from pointdit.model.configs import config_names

# What each command's numeric options may be (argparse checks only their type): checked before any work, so a
# bad value is one line naming the option, the value and what is allowed (``--resolution=-64: expected ...``).
OPTION_RULES: dict[str, dict[str, Rule]] = {
    "train": {"max_steps": Rule(ge=1)},
    "eval": {
        "resolution": Rule(ge=1),
        "steps": Rule(ge=1),
        "seeds": Rule(ge=0),
        "limit": Rule(ge=1),
        "batch_size": Rule(ge=1),
        "max_norm": Rule(gt=0, finite=False),
    },
    "predict": {"steps": Rule(ge=1), "resolution": Rule(ge=1), "seed": Rule(ge=0)},
    "bench": {"resolution": Rule(ge=1), "batch": Rule(ge=1), "steps": Rule(ge=1), "warmup": Rule(ge=0)},
}


def check_options(args: argparse.Namespace) -> None:
    """Refuse a numeric option outside ``OPTION_RULES`` (every element of a list option)."""
    for name, rule in OPTION_RULES.get(args.command, {}).items():
        value = getattr(args, name)
        for v in value if isinstance(value, list) else [value]:
            if v is not None and not rule.allows(v):
                kind = "an integer" if isinstance(v, int) else "a number"
                raise FieldError("--" + name.replace("_", "-"), v, f"{kind} {rule.bounds()}")


def _checked(cmd: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        check_options(args)
        return cmd(args)

    return run


def _cmd_train(args: argparse.Namespace) -> int:
    from pointdit.train.config import RunSection, load_config
    from pointdit.train.log import LossSummary, read_log
    from pointdit.train.trainer import train

    overrides = list(args.set or [])
    if args.source:
        overrides.append(f"data.source={args.source}")
    if args.out:
        overrides.append(f"run.out={args.out}")
    if args.max_steps is not None:
        overrides.append(f"run.max_steps={args.max_steps}")
    config = args.config
    if args.resume and config is None and not args.set:  # the run's own config, as it was saved
        config = Path(args.out or RunSection().out) / "config.yaml"
        if not config.is_file():
            raise FileNotFoundError(
                f"--resume without --config: no run config {config} (pass --out RUN of an earlier run, "
                "or --config with the run's recipe)"
            )
    cfg = load_config(config, overrides)
    if not cfg.data.source:
        raise ValueError(
            "no training data: pass --source MIXTURE_OR_MANIFEST or set data.source in the config"
        )
    result = train(cfg, resume=args.resume)
    summary = LossSummary.of(read_log(result.run_dir))  # the whole run's log, resumes included
    loss = f"{summary.text()}; " if summary else ""
    print(f"train: {result.step} steps; {loss}skipped samples {result.skipped}; run dir {result.run_dir}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from pointdit.evaluate.runner import EvalConfig, run_evaluation

    cfg = EvalConfig(
        checkpoint=args.checkpoint,
        mixture=args.mixture,
        root=args.root,
        resolution=args.resolution,
        steps=tuple(args.steps),
        init=args.init,
        seeds=tuple(args.seeds),
        out=args.out,
        limit=args.limit,
        device=args.device,
        batch_size=args.batch_size,
        use_ema=not args.no_ema,
        progress=not args.quiet,
        encoder_weights=args.encoder_weights,
        baseline=args.baseline,
        bf1_everywhere=args.bf1_everywhere,
        precision=args.precision,
        max_norm=args.max_norm,
    )
    report = run_evaluation(cfg)
    print(report.markdown())
    print(f"eval: report written to {cfg.out}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from pointdit.predict import PredictConfig, run_predict

    cfg = PredictConfig(
        inputs=args.inputs,
        checkpoint=args.checkpoint,
        steps=args.steps,
        resolution=args.resolution,
        out=args.out,
        init=args.init,
        seed=args.seed,
        device=args.device,
        use_ema=not args.no_ema,
        encoder_weights=args.encoder_weights,
    )
    written = run_predict(cfg)
    print(f"predict: {len(written)} images -> {cfg.out}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from pointdit.bench import run_bench

    result = run_bench(
        args.model,
        args.resolution,
        args.batch,
        args.steps,
        args.warmup,
        args.device,
        args.precision,
        args.compile,
    )
    print(result.line())
    return 0


def _cmd_export_checkpoint(args: argparse.Namespace) -> int:
    from pointdit.train.export import export_checkpoint, locate

    where = locate(args.src).where
    out = export_checkpoint(args.src, args.out)
    print(f"export-checkpoint: {where} -> {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pointdit", description="Train, evaluate and run PointDiT.")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train on prepared shards (torchrun for several processes)")
    t.add_argument("--config", default=None, help="YAML recipe (configs/*.yaml)")
    t.add_argument("--source", default=None, help="mixture parquet or a dataset's manifest (data.source)")
    t.add_argument("--out", default=None, help="run directory (run.out)")
    t.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="stop after N steps (run.max_steps; default: the config's)",
    )
    t.add_argument("--resume", action="store_true", help="continue from RUN/checkpoints/last.pt")
    t.add_argument(
        "--set",
        action="append",
        metavar="SECTION.FIELD=VALUE",
        help="config override, repeatable (default: none)",
    )
    t.set_defaults(func=_checked(_cmd_train))

    e = sub.add_parser("eval", help="evaluate a checkpoint on benchmark shards")
    e.add_argument("--checkpoint", required=True, help="checkpoint .pt or a run directory")
    e.add_argument("--mixture", default="manifests/eval.yaml", help="eval spec (YAML) or a mixture/manifest")
    e.add_argument("--root", default=None, help="folder holding one converted dataset per benchmark")
    e.add_argument("--resolution", type=int, default=512, help="working resolution in pixels")
    e.add_argument("--steps", type=int, nargs="+", default=[1], help="Euler step counts, one setting each")
    e.add_argument("--init", choices=["zeros", "noise"], default="zeros", help="what sampling starts from")
    e.add_argument("--seeds", type=int, nargs="+", default=[0], help="noise seeds (with --init noise)")
    e.add_argument("--out", default="report", help="report folder (tables, json/csv, pictures)")
    e.add_argument("--limit", type=int, default=None, help="first N samples per benchmark")
    e.add_argument("--batch-size", type=int, default=4, help="samples per forward pass")
    e.add_argument("--device", default="auto", help="auto (CUDA when visible, else CPU), cpu, cuda or cuda:N")
    e.add_argument(
        "--no-ema",
        action="store_true",
        help="use the raw weights instead of EMA-1 (the average with decay optim.ema_decays[0] of the "
        "checkpoint's config)",
    )
    e.add_argument(
        "--encoder-weights", default=None, help="local DINOv3 directory (default: the checkpoint's)"
    )
    e.add_argument("--baseline", action="store_true", help="also score the fronto-parallel-plane baseline")
    e.add_argument(
        "--bf1-everywhere",
        action="store_true",
        help="BF1 on every benchmark, not only those whose data has the bf1 flag (HAMMER, iBims-1, Booster)",
    )
    e.add_argument("--precision", choices=["bf16", "fp32"], default="bf16", help="autocast dtype on CUDA")
    e.add_argument(
        "--max-norm",
        type=float,
        default=None,
        help="also drop pixels whose predicted normalised norm exceeds this (2.9 = predict's sky filter); "
        "default: none, every GT-valid pixel is scored (MoGe's protocol)",
    )
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=_checked(_cmd_eval))

    pr = sub.add_parser("predict", help="image(s) -> point clouds, depth pictures and .npz")
    pr.add_argument("inputs", nargs="+", help="image files or folders")
    pr.add_argument("--checkpoint", required=True, help="checkpoint .pt or a run directory")
    pr.add_argument("--steps", type=int, default=1, help="Euler steps")
    pr.add_argument("--resolution", type=int, default=None, help="working resolution (default: the model's)")
    pr.add_argument("--out", required=True, help="output folder (PLY, depth PNG, .npz per image)")
    pr.add_argument("--init", choices=["zeros", "noise"], default="zeros", help="what sampling starts from")
    pr.add_argument("--seed", type=int, default=0, help="noise seed (with --init noise)")
    pr.add_argument(
        "--device", default="auto", help="auto (CUDA when visible, else CPU), cpu, cuda or cuda:N"
    )
    pr.add_argument("--no-ema", action="store_true", help="use the raw weights instead of EMA-1")
    pr.add_argument(
        "--encoder-weights", default=None, help="local DINOv3 directory (default: the checkpoint's)"
    )
    pr.set_defaults(func=_checked(_cmd_predict))

    b = sub.add_parser(
        "bench", help="the trainer's step (forward, backward, AdamW, EMAs): samples/s, peak memory, TFLOP/s"
    )
    b.add_argument("--model", default="tiny", choices=config_names(), help="model configuration")
    b.add_argument("--resolution", type=int, default=None, help="pixels (default: the model's)")
    b.add_argument("--batch", type=int, default=8, help="samples per step")
    b.add_argument("--steps", type=int, default=5, help="timed steps")
    b.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    b.add_argument("--device", default="auto", help="auto (CUDA when visible, else CPU), cpu, cuda or cuda:N")
    b.add_argument("--precision", default="bf16", choices=["bf16", "fp32"], help="autocast dtype on CUDA")
    b.add_argument("--compile", action="store_true", help="torch.compile the model")
    b.set_defaults(func=_checked(_cmd_bench))
    x = sub.add_parser(
        "export-checkpoint", help="consolidate a checkpoint (a DCP step dir or a run) into one .pt file"
    )
    x.add_argument("src", metavar="RUN_OR_STEP_DIR", help="a run, checkpoint or step dir (local or s3://)")
    x.add_argument("out", metavar="OUT.pt", help="the single-file checkpoint to write")
    x.set_defaults(func=_cmd_export_checkpoint)
    return show_defaults(p)  # every option's help shows its default (datakit.cli.HelpFormatter)


def main(argv: list[str] | None = None) -> int:
    from datakit import run_cli

    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
