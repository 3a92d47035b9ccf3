"""The run: every part in priority order behind the budget, into one report; its notes and printed table."""

from __future__ import annotations

import json
import platform
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from pipelines.gpu_check.attention import check_attention
from pipelines.gpu_check.budget import Budget, free_memory, peak_tflops
from pipelines.gpu_check.data_path import make_shards, run_data_path
from pipelines.gpu_check.device_augment import bench_device_augment
from pipelines.gpu_check.eval_predict import bench_eval, bench_predict
from pipelines.gpu_check.latency import bench_latency
from pipelines.gpu_check.train_step import bench_train, build

RANDOM_WEIGHTS_NOTE = (
    "every model has random weights; the DINOv3 encoders are built from randomly initialised transformers "
    "configs of the released sizes (no network; timing does not depend on the weights)"
)


def environment(dev: torch.device) -> dict[str, Any]:
    info: dict[str, Any] = {
        "device": torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else f"CPU ({platform.processor() or platform.machine()})",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "python": platform.python_version(),
        "cudnn": torch.backends.cudnn.version() if dev.type == "cuda" else None,
        "cpu_threads": torch.get_num_threads(),
    }
    if dev.type == "cuda":
        p = torch.cuda.get_device_properties(dev)
        info.update(gpu_memory_gib=round(p.total_memory / 2**30, 1), capability=f"{p.major}.{p.minor}")
    return info


def run(args) -> dict[str, Any]:
    dev = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    if dev.type == "cpu":
        torch.set_flush_denormal(True)
    budget = Budget(args.budget)
    env = environment(dev)
    label, args.peak = peak_tflops(env["device"]) if dev.type == "cuda" else (None, None)
    report: dict[str, Any] = {
        **env,
        "quick": args.quick,
        "budget_s": args.budget,
        "peak_bf16_tflops": args.peak,
        "peak_table_entry": label,
        "encoder_weights": RANDOM_WEIGHTS_NOTE,
        "flop_count": "pointdit.model.network.flops_breakdown: 2 x MAC of matmuls and attention; train = 3 x trunk + encoder",
        "attention": {},  # per model
        "train": [],
        "latency": [],
        "data_path": None,
        "device_augment": None,
        "eval": None,
        "predict": None,
        "notes": [],
        "skipped": budget.skipped,
    }
    names = ["tiny"] if args.quick else ["B", "L", "H"]
    resolutions = (32, 64) if args.quick else (256, 512)
    # bf16 autocast where the trainer uses it (CUDA); the attention check runs it on the CPU too (the CUDA
    # path's dtypes), the timed CPU parts run fp32 as the trainer and evaluator do there (CPU bf16 is slow)
    bf16 = dev.type == "cuda"
    work = Path(tempfile.mkdtemp(prefix="gpu-check-"))
    torch.manual_seed(0)

    def part(title: str, need_s: float, fn: Callable[..., Any], *a: Any, **k: Any) -> Any:
        if not budget.allows(title, need_s):
            return None
        try:
            return fn(*a, **k)
        except Exception as exc:  # one failing part is reported, the others still run
            report["notes"].append(f"{title}: failed: {type(exc).__name__}: {str(exc)[:300]}")
            traceback.print_exc()
            free_memory()
            return None

    # 1-3: per model, attention + dtypes, training at both resolutions, latency at the larger
    for name in names:
        share = budget.left() * (0.3 if args.quick else {"B": 0.2, "L": 0.22, "H": 0.3}[name])
        deadline = budget.deadline(share)
        model = part(f"build {name}", 5, build, name, resolutions[0], dev)
        if model is None:
            continue
        att = part(f"attention check {name}", 5, check_attention, model, dev, resolutions[-1], True)
        if att:
            report["attention"][name] = att
        for res in resolutions:
            left = deadline - time.monotonic()
            per = left / (len(resolutions) - resolutions.index(res) + 0.5)
            row = part(
                f"train {name}@{res}", 3, bench_train, model, name, res, dev, args, time.monotonic() + per
            )
            if row:
                report["train"].append(row)
        lat = part(
            f"latency {name}@{resolutions[-1]}",
            3 if args.quick else 8,
            bench_latency,
            model,
            name,
            resolutions[-1],
            dev,
            bf16,
            args.latency_runs,
        )
        report["latency"].extend(lat or [])
        del model
        free_memory()

    # 3b: the photometric ops on the device (data.photometric_on_device), CUDA only
    report["device_augment"] = part(
        "device augment", 3 if args.quick else 10, bench_device_augment, dev, 3 if args.quick else 10
    )
    # 4: the data path (subprocess, deterministic)
    report["data_path"] = part(
        "data path",
        25 if args.quick else 70,
        run_data_path,
        work,
        args,
        timeout=max(30.0, budget.left() - 5),
    )
    # 5: eval + predict on the smallest paper model at the larger resolution (tiny with --quick)
    ev_name, ev_res = ("tiny", resolutions[-1]) if args.quick else ("B", 512)
    if budget.allows("eval + predict", 8 if args.quick else 40):
        model = part(f"build {ev_name}", 5, build, ev_name, ev_res, dev)
        if model is not None:
            manifest = part(
                "eval shards",
                5,
                make_shards,
                work / "ev",
                n=args.eval_images,
                size=ev_res,
                split="test",
            )
            if manifest is not None:
                report["eval"] = part(
                    "eval",
                    5,
                    bench_eval,
                    model,
                    ev_name,
                    ev_res,
                    dev,
                    manifest,
                    args.eval_images,
                    bf16,
                )
            img = (96, 128) if args.quick else (768, 1024)
            report["predict"] = part("predict", 5, bench_predict, model, ev_name, ev_res, dev, work, img)
            del model
            free_memory()
    # 6: torch.compile of B (tiny with --quick), eager batch reused
    if not args.no_compile:
        cname = "tiny" if args.quick else "B"
        for res in resolutions:
            eager = next(
                (
                    r
                    for r in report["train"]
                    if r["config"] == cname and r["resolution"] == res and r.get("batch")
                ),
                None,
            )
            if eager is None or not budget.allows(f"compile {cname}@{res}", args.compile_need):
                continue
            model = part(f"build {cname}", 5, build, cname, res, dev)
            if model is None:
                continue
            row = part(
                f"train {cname}@{res} compiled",
                5,
                bench_train,
                model,
                cname,
                res,
                dev,
                args,
                budget.deadline(args.compile_need * 1.5),
                compile=True,
                batch=eager["batch"],
            )
            if row:
                row["speedup_vs_eager"] = (
                    round(row["samples_per_s"] / eager["samples_per_s"], 3)
                    if row.get("samples_per_s") and eager.get("samples_per_s")
                    else None
                )
                report["train"].append(row)
            del model
            free_memory()
            torch._dynamo.reset()
    report["elapsed_s"] = round(args.budget - budget.left(), 1)
    report["notes"] += notes(report, dev)
    return report


def notes(report: dict[str, Any], dev: torch.device) -> list[str]:
    out = [RANDOM_WEIGHTS_NOTE]
    if dev.type != "cuda":
        out.append(
            "CPU run (--quick or no GPU): code paths only, no GPU figure; the attention check ran bf16 autocast on the "
            "CPU (the CUDA path's dtypes), the timed parts fp32 as the trainer and evaluator run there"
        )
    if report["peak_bf16_tflops"] is None and dev.type == "cuda":
        out.append(f"{report['device']} is not in the peak table: MFU n/a")
    dp = report.get("data_path") or {}
    if "bit_exact" in dp:
        out.append(
            f"data path on {dp['device']}: resumed run {'IS' if dp['bit_exact'] else 'is NOT'} bit-exact with the "
            f"uninterrupted one ({dp['tensors_differing']} of {dp['tensors_compared']} tensors differ). Expected "
            "bit-exact on one device with these settings: the same kernels on the same shapes, the loader position, "
            "the per-sample (seed, step, id) noise, fp32 weights / optimizer / EMAs restored exactly. Not bit-exact "
            "across GPU models, driver / CUDA / cuBLAS / torch versions, batch or world sizes (other GEMM tilings and "
            "reduction orders), eager vs compiled, or with deterministic algorithms off (atomic-add backward kernels, "
            "cuBLAS split-K workspaces); CPU and CUDA draw different noise (each device's own generator)."
        )
    for name, att in (report.get("attention") or {}).items():
        if not att.get("all_layers_fused"):
            out.append(
                f"attention {name}: not every layer reached a fused SDPA kernel: {att.get('backends')}"
            )
    return out


def print_table(r: dict[str, Any]) -> None:
    def f(v, fmt="{:.1f}"):
        return "n/a" if v is None else fmt.format(v)

    print(f"\n== gpu_check on {r['device']} (torch {r['torch']}, CUDA {r['cuda']}), {r['elapsed_s']} s ==")
    print(f"   {r['encoder_weights']}")
    for name, att in (r.get("attention") or {}).items():
        print(
            f"attention {name}@{att['resolution']}: SDPA {att['backends']}, {att['sdpa_forward_calls']}/"
            f"{att['attention_layers']} layers fused, queries {att['sdpa_query_dtypes']}, dtypes {att['dtypes']}"
        )
    print(
        f"\n{'train':<18}{'batch':>7}{'samples/s':>11}{'TFLOP/s':>9}{'MFU':>7}{'mem GiB':>9}{'reads/step':>11}  how"
    )
    for t in r["train"]:
        tag = f"{t['config']}@{t['resolution']}{' compiled' if t['compile'] else ''}"
        print(
            f"{tag:<18}{t.get('batch', 0):>7}{f(t.get('samples_per_s')):>11}{f(t.get('tflops'), '{:.3g}'):>9}"
            f"{f(t.get('mfu'), '{:.1%}'):>7}{f(t.get('peak_mem_gib')):>9}{f(t.get('host_reads_per_step')):>11}  "
            f"{t.get('batch_search', t.get('note', ''))}"
        )
    print(f"\n{'latency (batch 1)':<22}{'steps':>6}{'median ms':>11}{'p90 ms':>9}{'paper':>7}{'goal':>7}")
    for row in r["latency"]:
        print(
            f"{row['config'] + '@' + str(row['resolution']):<22}{row['steps']:>6}{row['median_ms']:>11.2f}"
            f"{row['p90_ms']:>9.2f}{f(row['paper_ms'], '{:.0f}'):>7}{f(row['goal_ms']):>7}"
        )
    dp = r.get("data_path")
    if dp:
        print(
            f"\ndata path: {json.dumps({k: dp.get(k) for k in ('device', 'steps', 'bit_exact', 'tensors_differing', 'host_reads_at_non_log_steps', 'samples_per_s_first_half', 'error') if k in dp})}"
        )
    for row in r.get("device_augment") or []:
        print(f"device augment: {json.dumps(row)}")
    for key in ("eval", "predict"):
        if r.get(key):
            print(f"{key}: {json.dumps(r[key])}")
    for s in r["skipped"]:
        print(f"SKIPPED {s}")
    for n in r["notes"]:
        print(f"note: {n}")
