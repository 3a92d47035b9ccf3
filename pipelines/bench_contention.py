"""The demo trainer quiet and beside CPU hogs: does training keep a fair share of the machine under contention?

On a 2-core machine at load 10-13 the demo once trained at 3-4 samples/s against 85 quiet (issue 20, item 5):
a trainer whose threads wait for each other in lock-step (an OpenMP parallel region ends when its slowest
thread does) loses far more than its share when another process takes a core. This runs the demo's training
configuration (``configs/tiny.yaml`` with the demo's resolution and batch, procedural shards built once in a
temporary folder, or ``--data`` to reuse a converted dataset) for ``--steps`` timed steps after ``--warmup``
steps, first alone, then beside ``--hogs`` single-threaded CPU hogs (pure-Python busy loops, each bounded in
time and killed at the end), each run in a fresh process. It prints one JSON line: samples/s of both runs, the
ratio (goal >= 0.4: a fair share of 2 cores among 4 busy threads is 0.5) and the thread settings the trainer
ran with.

    .venv/bin/python -m pipelines.bench_contention [--steps 150] [--warmup 10] [--hogs 2] [--data DIR]
    .venv/bin/python -m pipelines.bench_contention --quick     # a few steps: the code path, not a figure

Figures from a machine with other work on it say little: run it on a quiet one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
GOAL = 0.4
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")
# a hog: one thread, busy in pure Python until its deadline (so a crashed benchmark leaves none behind for long)
HOG = (
    "import sys, time\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end:\n    pass\n"
)


@dataclass
class BenchConfig:
    steps: int = 150  # timed steps
    warmup: int = 10  # untimed steps first (allocations, page cache)
    hogs: int = 2
    resolution: int = 64  # the demo's (pipelines.demo.DemoConfig)
    batch: int = 16
    n_train: int = 64  # procedural scenes built when --data is not given
    render_size: int = 96
    data: str | None = None
    child_timeout_s: float = 600.0

    @classmethod
    def quick(cls) -> BenchConfig:
        return cls(
            steps=6, warmup=2, n_train=16, render_size=48, resolution=32, batch=4, child_timeout_s=120.0
        )


def build_data(root: Path, n: int, size: int) -> Path:
    """Procedural shards (synth + in-process convert), as the demo trains on; returns the output folder."""
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    write_raw(root / "raw", SynthConfig(n=n, size=size, seed=0), progress=False)
    convert(
        ConvertConfig("procedural", root / "raw", root / "out", shard_size=32, use_ray=False, progress=False)
    )
    return root / "out"


def start_hogs(n: int, seconds: float) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", HOG, str(seconds)]) for _ in range(n)]


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait()


def train_child(cfg: BenchConfig, data: str, out: Path) -> dict[str, Any]:
    """One trainer run in this process (the child): samples/s over the steps after the warm-up, from the run's
    own log (the log step at the end of the warm-up to the last step: no set-up, no checkpoint), and the thread
    settings it ran with."""
    import cv2
    import torch

    import pointdit.train.trainer as trainer
    from pointdit.train.config import load_config

    total = cfg.warmup + cfg.steps
    overrides = [
        f"data.source={data}",
        f"run.out={out}",
        f"run.max_steps={total}",
        f"model.resolution={cfg.resolution}",
        f"data.global_batch={cfg.batch}",
        f"log.every={cfg.warmup}",
        "log.image_every=0",
        "log.tensorboard=false",
        "log.progress=false",
        f"run.checkpoint_every={total}",
    ]
    tcfg = load_config(ROOT / "configs" / "tiny.yaml", overrides)
    inner, during = trainer._train, {}

    def observed(*a: Any, **k: Any) -> Any:  # the settings inside the run (train() gives its own back after)
        during.update(torch_intra_op=torch.get_num_threads(), cv2=cv2.getNumThreads())
        return inner(*a, **k)

    trainer._train = observed
    try:
        trainer.train(tcfg)
    finally:
        trainer._train = inner
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    first = next(r for r in records if r["step"] == cfg.warmup)
    last = records[-1]
    if last["step"] != total:
        raise RuntimeError(f"{out / 'log.jsonl'}: last logged step {last['step']}, expected {total}")
    seconds = last["time"] - first["time"]
    return {
        "samples_per_s": (total - cfg.warmup) * cfg.batch / seconds,
        "seconds": seconds,
        "threads": {
            **during,
            "torch_interop": torch.get_num_interop_threads(),
            "loader_workers": tcfg.data.num_workers,
            "cpu_count": os.cpu_count(),
            **{k: os.environ.get(k) for k in THREAD_ENV},
        },
    }


def run_child(cfg: BenchConfig, data: str, work: Path, tag: str) -> dict[str, Any]:
    """The trainer in a fresh process (its own thread pools), so the quiet and contended runs start alike."""
    result = work / f"{tag}.json"
    cmd = [sys.executable, "-m", "pipelines.bench_contention", "--child", json.dumps(asdict(cfg)), data]
    cmd += [str(work / f"run-{tag}"), str(result)]
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=cfg.child_timeout_s)
    except subprocess.TimeoutExpired as exc:
        raise SystemExit(f"bench_contention: the {tag} run took over {cfg.child_timeout_s:.0f} s") from exc
    if proc.returncode != 0 or not result.exists():
        raise SystemExit(
            f"bench_contention: the {tag} run failed (exit {proc.returncode}): {proc.stderr[-2000:]}"
        )
    return json.loads(result.read_text())


def bench(cfg: BenchConfig, work: Path) -> dict[str, Any]:
    data = cfg.data or str(build_data(work / "data", cfg.n_train, cfg.render_size))
    quiet = run_child(cfg, data, work, "quiet")
    # the hogs outlive a contended run that takes 5x the quiet one's time, and the child's own limit
    hog_s = min(cfg.child_timeout_s, 5 * quiet["seconds"] + 60)
    hogs = start_hogs(cfg.hogs, hog_s)
    try:
        busy = run_child(cfg, data, work, "contended")
    finally:
        stop(hogs)
    ratio = busy["samples_per_s"] / quiet["samples_per_s"]
    return {
        "bench": "contention",
        "steps": cfg.steps,
        "warmup": cfg.warmup,
        "batch": cfg.batch,
        "resolution": cfg.resolution,
        "hogs": cfg.hogs,
        "quiet_samples_per_s": round(quiet["samples_per_s"], 2),
        "contended_samples_per_s": round(busy["samples_per_s"], 2),
        "ratio": round(ratio, 3),
        "goal": GOAL,
        "meets_goal": ratio >= GOAL,
        "threads": busy["threads"],
        "load_before": round(os.getloadavg()[0], 2),
    }


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m pipelines.bench_contention", description=__doc__.splitlines()[0]
    )
    d = BenchConfig()
    ap.add_argument("--steps", type=int, default=None, help=f"timed steps (default {d.steps})")
    ap.add_argument("--warmup", type=int, default=None, help=f"untimed steps first (default {d.warmup})")
    ap.add_argument(
        "--hogs", type=int, default=None, help=f"CPU hog processes beside the trainer (default {d.hogs})"
    )
    ap.add_argument(
        "--data", default=None, help="a converted dataset (output folder or manifest) to train on"
    )
    ap.add_argument("--quick", action="store_true", help="a few steps at 32 px: proves the code path only")
    ap.add_argument("--child", nargs=4, default=None, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.child:
        cfg_json, data, out, result = args.child
        res = train_child(BenchConfig(**json.loads(cfg_json)), data, Path(out))
        Path(result).write_text(json.dumps(res))
        return 0
    cfg = BenchConfig.quick() if args.quick else BenchConfig()
    for name in ("steps", "warmup", "hogs"):
        value = getattr(args, name)
        if value is not None:
            low = 0 if name == "hogs" else 1
            if value < low:
                print(f"bench_contention: --{name}={value}: expected an integer >= {low}", file=sys.stderr)
                return 2
            setattr(cfg, name, value)
    cfg.data = args.data
    with tempfile.TemporaryDirectory(prefix="bench-contention-") as tmp:
        t0 = time.perf_counter()
        report = bench(cfg, Path(tmp))
        report["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
