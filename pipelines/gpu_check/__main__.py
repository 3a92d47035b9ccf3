"""``python -m pipelines.gpu_check [--quick] [--out FILE]``: the options, and the data path's child process."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch

import pipelines.gpu_check as package
from pipelines.gpu_check.data_path import data_path_child
from pipelines.gpu_check.report import print_table, run


def parse_args(argv: list[str] | None = None):
    p = argparse.ArgumentParser(
        prog="python -m pipelines.gpu_check", description=package.__doc__.splitlines()[0]
    )
    p.add_argument("--quick", action="store_true", help="CPU, tiny model, the same code paths, < 3 minutes")
    p.add_argument("--cpu", action="store_true", help="run on the CPU even if CUDA is present")
    p.add_argument("--out", default="gpu-check.json")
    p.add_argument("--budget", type=float, default=None, help="seconds (default 450; --quick 150)")
    p.add_argument("--no-compile", action="store_true")
    p.add_argument(
        "--compile", action="store_true", help="with --quick: also torch.compile on the CPU (slow)"
    )
    p.add_argument("--data-path-child", nargs=8, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    q = args.quick
    args.budget = args.budget or (165.0 if q else 450.0)
    args.batch_start = 1 if q else 8
    args.batch_cap = 2 if q else 2048
    args.min_steps = 1 if q else 3
    args.time_s = 0.5 if q else 2.0
    args.latency_runs = 3 if q else 20  # --quick: the code path, not a figure
    args.dp_steps, args.dp_workers, args.dp_batch, args.dp_res = (4, 1, 2, 32) if q else (200, 4, 16, 64)
    args.eval_images = 2 if q else 32
    args.compile_need = 25.0 if q else 90.0  # compiling cannot be interrupted: ask for room up front
    if q:
        args.cpu = True
        args.no_compile = args.no_compile or not args.compile
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.data_path_child:
        out, manifest, work, steps, workers, batch, device, res = args.data_path_child
        data_path_child(
            Path(out), Path(manifest), Path(work), int(steps), int(workers), int(batch), device, int(res)
        )
        return 0
    if args.quick:
        torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    report = run(args)
    Path(args.out).write_text(json.dumps(report, indent=1, default=str))
    print_table(report)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
