"""pipelines.gpu_check: the pure parts (peak table, MFU arithmetic, the batch search, the budget, the host-read
counter) fast; the whole script with --quick (CPU, tiny model) slow."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipelines.gpu_check import (
    Budget,
    HostReadCounter,
    achieved_tflops,
    find_max_batch,
    mfu,
    oom_guard,
    peak_tflops,
)
from pointdit.model.configs import get_config
from pointdit.model.network import flops_breakdown

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize(
    ("name", "label", "peak"),
    [
        ("NVIDIA H100 80GB HBM3", "H100 SXM", 989.0),  # what the SXM part calls itself
        ("NVIDIA H100 SXM5 80GB", "H100 SXM", 989.0),
        ("NVIDIA H200", "H200", 989.0),
        ("NVIDIA A100-SXM4-80GB", "A100", 312.0),
        ("NVIDIA A100-PCIE-40GB", "A100", 312.0),
        ("NVIDIA H100 PCIe", None, None),  # lower clocks: not the SXM peak, and not guessed
        ("NVIDIA H100 NVL", None, None),
        ("NVIDIA H200 NVL", None, None),
        ("NVIDIA GeForce RTX 4090", None, None),
        ("", None, None),
    ],
)
def test_peak_table_lookup(name: str, label: str | None, peak: float | None) -> None:
    assert peak_tflops(name) == (label, peak)


def test_mfu_arithmetic_against_the_compute_anchor() -> None:
    """docs/model.md: B at 256 costs ~191 GFLOP per training sample, so 1,670 samples/s is ~319 TFLOP/s."""
    flops = flops_breakdown(get_config("B", resolution=256), 256)["train"]
    assert flops == pytest.approx(191e9, rel=0.02)
    tf = achieved_tflops(1670.0, flops)
    assert tf == pytest.approx(1670.0 * flops / 1e12)
    assert mfu(tf, 989.0) == pytest.approx(tf / 989.0)
    assert 0.31 < mfu(tf, 989.0) < 0.33
    assert mfu(494.5, 989.0) == pytest.approx(0.5)
    assert mfu(100.0, None) is None  # unknown device: n/a, not a guess
    assert mfu(100.0, 0.0) is None


def _fake_device(capacity: int, calls: list[int]):
    """A step that runs out of memory above ``capacity`` samples, as the CUDA allocator would."""

    def step(batch: int) -> None:
        calls.append(batch)
        if batch > capacity:
            raise torch.OutOfMemoryError(f"CUDA out of memory: tried batch {batch}")

    return step


@pytest.mark.parametrize("capacity", [1, 5, 8, 37, 100, 333, 1000])
def test_batch_search_finds_the_largest_fitting_batch(capacity: int) -> None:
    calls: list[int] = []
    found = find_max_batch(oom_guard(_fake_device(capacity, calls)), start=1, limit=4096)
    assert found.batch <= capacity  # never reports a batch that failed
    assert found.batch >= capacity - max(1, capacity // 8)  # within 1/8 of the true largest
    assert max(calls) <= 2 * capacity  # doubling stops at the first OOM
    assert found.tried == [(b, b <= capacity) for b in calls]
    assert "bisection" in found.how or capacity == 1
    assert len(calls) <= 2 * max(1, capacity).bit_length() + 2  # doubling + bisection, not a linear scan


def test_batch_search_edges() -> None:
    calls: list[int] = []
    assert find_max_batch(oom_guard(_fake_device(5, calls)), start=8).batch == 0  # nothing fits
    capped = find_max_batch(oom_guard(_fake_device(10**6, [])), start=1, limit=64)
    assert capped.batch == 64 and "cap" in capped.how
    # other errors are not OOM: they propagate instead of being mistaken for "does not fit"

    def broken(batch: int) -> None:
        raise ValueError("shape mismatch")

    with pytest.raises(ValueError):
        find_max_batch(oom_guard(broken))


def test_batch_search_stops_at_the_deadline() -> None:
    now = [0.0]

    def slow_step(batch: int) -> None:
        now[0] += 10.0  # every try costs 10 s
        if batch > 1000:
            raise torch.OutOfMemoryError("oom")

    found = find_max_batch(oom_guard(slow_step), start=1, limit=4096, deadline=35.0, clock=lambda: now[0])
    assert found.batch == 8 and "time guard" in found.how  # tries at 1, 2, 4, 8, then out of time
    assert [b for b, _ in found.tried] == [1, 2, 4, 8]


def test_budget_skips_with_a_note() -> None:
    now = [0.0]
    budget = Budget(100.0, clock=lambda: now[0])
    assert budget.allows("train B@256", 60)
    now[0] = 70.0
    assert not budget.allows("compile B@512", 60)
    assert budget.skipped == ["compile B@512: skipped, needs ~60 s and 30 s were left"]
    assert budget.deadline(100.0) == pytest.approx(100.0)  # never past the end of the budget


def test_host_read_counter_counts_reads_of_device_tensors_only() -> None:
    device_t, host_t = torch.ones(3), torch.ones(3)
    counter = HostReadCounter()
    counter.track(device_t)
    with counter:
        derived = (device_t * 2).sum()  # computed from a device tensor: on the device too
        float(host_t.sum())  # a host tensor (e.g. the loader's counters): not a sync
        host_t.tolist()
        counter.step = 1
        derived.item()
        counter.step = 2
        (device_t + 1).tolist()
        device_t.cpu()
        float(derived)
        torch.empty(3).copy_(device_t)  # a device -> host copy
    assert [(s, what) for s, what, _ in counter.reads] == [
        (1, "scalar read (item, float, int, bool)"),
        (2, ".tolist()"),
        (2, ".cpu()"),
        (2, "scalar read (item, float, int, bool)"),
        (2, "copy to a host tensor"),
    ]
    assert all("test_gpu_check.py" in where for _, _, where in counter.reads)
    assert torch.Tensor.tolist is not None and "gpu_check" not in repr(torch.Tensor.tolist)  # unpatched after


@pytest.mark.slow
def test_quick_run_writes_every_figure(tmp_path: Path) -> None:
    out = tmp_path / "gpu-check.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pipelines.gpu_check", "--quick", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["quick"] and r["device"].startswith("CPU") and r["torch"] == torch.__version__
    assert "cuda" in r and r["peak_bf16_tflops"] is None
    assert "random" in r["encoder_weights"] and any("random weights" in n for n in r["notes"])
    assert not r["skipped"], r["skipped"]
    assert not [n for n in r["notes"] if "failed" in n], r["notes"]
    train = {(t["config"], t["resolution"]): t for t in r["train"] if not t["compile"]}
    assert set(train) == {("tiny", 32), ("tiny", 64)}
    for row in train.values():
        assert row["batch"] >= 1 and row["samples_per_s"] > 0 and row["tflops"] > 0
        assert (
            row["train_flops_per_sample"]
            == flops_breakdown(
                get_config("tiny", encoder="dinov3", resolution=row["resolution"]), row["resolution"]
            )["train"]
        )
        assert row["mfu"] is None and row["host_reads_per_step"] == 0
        assert row["batch_search"]
    assert {(x["steps"], x["runs"]) for x in r["latency"]} == {(1, 3), (4, 3)}
    assert all(x["median_ms"] > 0 for x in r["latency"])
    att = r["attention"]["tiny"]
    assert att["all_layers_fused"] and att["sdpa_query_dtypes"] == {"bfloat16": att["attention_layers"]}
    assert att["dtypes"]["trunk_block0_qkv_out"] == att["dtypes"]["encoder_block0_mlp_out"] == "bfloat16"
    dp = r["data_path"]
    assert dp["bit_exact"] and dp["tensors_differing"] == 0 and dp["tensors_compared"] > 50
    assert dp["host_reads_at_non_log_steps"] == 0 and dp["host_reads_at_log_steps"] > 0
    assert r["eval"]["images"] == 2 and r["eval"]["images_per_s"] > 0
    assert r["predict"]["exit_code"] == 0 and "photo.ply" in r["predict"]["outputs"]
    assert r["elapsed_s"] < 180
