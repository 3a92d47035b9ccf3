"""The data path: procedural shards, and the real trainer (loader workers included) uninterrupted vs half +
resume in its own process with deterministic settings, final weights compared bit for bit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import torch

from pipelines.gpu_check.counters import cuda_sync_counter, trainer_read_counter

ROOT = Path(__file__).resolve().parents[2]  # the checkout: configs/, and the cwd of ``python -m``


def make_shards(root: Path, n: int, size: int, split: str = "train") -> Path:
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    write_raw(root / "raw", SynthConfig(n=n, size=size, seed=3, split=split), progress=False)
    convert(
        ConvertConfig("procedural", root / "raw", root / "out", shard_size=8, use_ray=False, progress=False)
    )
    return root / "out" / "manifest.parquet"


def data_path_child(
    out_json: Path,
    manifest: Path,
    work: Path,
    steps: int,
    workers: int,
    batch: int,
    device: str,
    resolution: int,
) -> None:
    """The real trainer, uninterrupted vs half + resume, on deterministic settings (run as a subprocess)."""
    import pointdit.train.trainer as train_mod
    from pointdit.train import checkpoint as ckpt
    from pointdit.train.config import load_config

    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False
    half = steps // 2

    def cfg(out: Path, max_steps: int):
        return load_config(
            ROOT / "configs" / "tiny.yaml",
            [
                f"data.source={manifest}",
                f"run.out={out}",
                f"run.max_steps={max_steps}",
                f"data.global_batch={batch}",
                f"data.num_workers={workers}",
                f"run.checkpoint_every={half}",
                f"log.every={half}",
                "log.image_every=0",
                "log.tensorboard=false",
                "log.progress=false",
                f"run.device={device}",
                "model.overrides.encoder=dinov3",
                "model.overrides.allow_random_encoder=true",
            ],
        )

    result: dict[str, Any] = {
        "steps": steps,
        "checkpoint_at": half,
        "workers": workers,
        "global_batch": batch,
    }
    nondeterministic: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # uninterrupted, with host reads counted per step (the counter slows it: not timed)
        with trainer_read_counter() as counter, cuda_sync_counter(lambda: counter.step) as syncs:
            train_mod.train(cfg(work / "full", steps))
        log_steps = {half, steps}
        per_step = Counter(s for s, _, _ in counter.reads)
        result["host_reads_at_non_log_steps"] = sum(v for s, v in per_step.items() if s not in log_steps)
        result["host_reads_at_log_steps"] = sum(v for s, v in per_step.items() if s in log_steps)
        result["host_read_sites"] = sorted({w for _, _, w in counter.reads})[:10]
        if torch.cuda.is_available():
            result["cuda_syncs_at_non_log_steps"] = sum(1 for s, _ in syncs if s not in log_steps)
            result["cuda_syncs_at_log_steps"] = sum(1 for s, _ in syncs if s in log_steps)
            result["cuda_sync_sites"] = sorted({m for _, m in syncs})[:10]
        t0 = time.perf_counter()
        train_mod.train(cfg(work / "half", half))
        t1 = time.perf_counter()
        train_mod.train(cfg(work / "half", steps), resume=True)
        t2 = time.perf_counter()
        nondeterministic = sorted(
            {
                str(w.message).splitlines()[0][:160]
                for w in caught
                if "deterministic" in str(w.message).lower()
            }
        )
    a = ckpt.load_checkpoint(work / "full" / "checkpoints" / "last.pt")
    b = ckpt.load_checkpoint(work / "half" / "checkpoints" / "last.pt")
    compared, differing, max_diff = 0, [], 0.0
    for key in ("model", "ema1", "ema2"):
        for name, va in a[key].items():
            vb = b[key][name]
            compared += 1
            if not torch.equal(va, vb):
                differing.append(f"{key}.{name}")
                max_diff = max(max_diff, float((va.float() - vb.float()).abs().max()))
    for pid, st in a["optimizer"]["state"].items():
        for k, va in st.items():
            if isinstance(va, torch.Tensor):
                compared += 1
                if not torch.equal(va, b["optimizer"]["state"][pid][k]):
                    differing.append(f"optimizer.{pid}.{k}")
    result.update(
        device=str(a["config"]["run"]["device"]),
        tensors_compared=compared,
        tensors_differing=len(differing),
        differing_examples=differing[:5],
        max_abs_diff=max_diff,
        bit_exact=not differing and a["step"] == b["step"] == steps,
        loader_state_equal=a["loader"] == b["loader"],
        first_half_s=round(t1 - t0, 2),
        resume_half_s=round(t2 - t1, 2),
        samples_per_s_first_half=round(half * batch / (t1 - t0), 1),
        nondeterministic_op_warnings=nondeterministic,
    )
    out_json.write_text(json.dumps(result, indent=1))


def run_data_path(root: Path, args, timeout: float) -> dict[str, Any]:
    manifest = make_shards(root / "dp", n=16 if args.quick else 256, size=48 if args.quick else 96)
    out = root / "data_path.json"
    env = dict(os.environ, CUBLAS_WORKSPACE_CONFIG=":4096:8", PYTHONHASHSEED="0")
    cmd = [
        sys.executable,
        "-m",
        "pipelines.gpu_check",
        "--data-path-child",
        str(out),
        str(manifest),
        str(root / "dp-runs"),
        str(args.dp_steps),
        str(args.dp_workers),
        str(args.dp_batch),
        "cpu" if args.cpu else "auto",
        str(args.dp_res),
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    if proc.returncode != 0 or not out.exists():
        return {"error": f"exit {proc.returncode}: {proc.stderr[-1500:]}"}
    res = json.loads(out.read_text())
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    res["settings"] = (
        "torch.use_deterministic_algorithms(True, warn_only=True), CUBLAS_WORKSPACE_CONFIG=:4096:8, "
        "cudnn.benchmark off, one process on one device"
    )
    return res
