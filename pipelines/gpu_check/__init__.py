"""One GPU check, at most 8 minutes on one H100 / H200: what the trainer, sampler, evaluator and predictor do there.

    python -m pipelines.gpu_check                 # on the GPU machine: gpu-check.json + a table
    python -m pipelines.gpu_check --quick         # the same code paths on CPU, tiny model, < 3 minutes

Parts, in priority order, each behind a time guard (a part that does not fit the budget left is skipped with
a note, never cut short silently):

1. attention + precision: which SDPA kernels one bf16 training step hits (flash / efficient / cudnn / math),
   the dtypes inside the frozen encoder and the trunk, and host syncs per step (``HostReadCounter`` on any
   device, plus ``torch.cuda.set_sync_debug_mode`` on CUDA).
2. training step (the trainer's loop body: batch to device, normalise, per-sample noise, forward + backward
   with the frozen encoder, clip, AdamW, two EMAs) for B / L / H at 256 and 512 at the largest batch that fits
   (doubling, then bisection on OOM: ``find_max_batch``): samples/s, achieved TFLOP/s from the model's own count
   (``flops_breakdown``), MFU against the device's dense bf16 peak (``PEAK_BF16_TFLOPS``), peak memory.
3. inference latency at 512, batch 1, 1 and 4 Euler steps: median of 20 after warm-up, synchronised; then the
   photometric ops on the device (``data.photometric_on_device``) at 256 and 512, ms per batch, CUDA only.
4. the data path: the real trainer (tiny model, procedural shards, loader workers) for N steps uninterrupted
   and as N/2 + resume, final weights compared bit for bit (in a subprocess with deterministic settings).
5. evaluation throughput (``evaluate_benchmark`` at 512, 1 step, metrics with BF1 included) and
   ``pointdit predict`` on one image.
6. ``torch.compile`` of B's training step at 256, then 512, as far as the budget allows.

The DINOv3 encoders are built from randomly initialised ``transformers`` configs of the released sizes: no
network, and timing does not depend on the weights; every model here has random weights.

The parts (none imports a later one): ``budget`` (peaks, MFU, batch search, time budget), ``counters`` (host
reads, CUDA syncs), ``train_step``, ``attention``, ``latency``, ``device_augment``, ``data_path``, ``eval_predict``, ``report`` (the
run, its notes and table) and ``__main__`` (the options).
"""

from pipelines.gpu_check.attention import OpRecorder, check_attention
from pipelines.gpu_check.budget import (
    PEAK_BF16_TFLOPS,
    BatchSearch,
    Budget,
    achieved_tflops,
    find_max_batch,
    free_memory,
    mfu,
    oom_guard,
    peak_tflops,
)
from pipelines.gpu_check.counters import HostReadCounter, cuda_sync_counter, trainer_read_counter
from pipelines.gpu_check.data_path import data_path_child, make_shards, run_data_path
from pipelines.gpu_check.device_augment import bench_device_augment
from pipelines.gpu_check.eval_predict import bench_eval, bench_predict
from pipelines.gpu_check.latency import PAPER_LATENCY_MS, bench_latency
from pipelines.gpu_check.report import RANDOM_WEIGHTS_NOTE, environment, notes, print_table, run
from pipelines.gpu_check.train_step import TrainStep, bench_train, build, host_batch, time_steps

__all__ = [
    "PAPER_LATENCY_MS",
    "PEAK_BF16_TFLOPS",
    "RANDOM_WEIGHTS_NOTE",
    "BatchSearch",
    "Budget",
    "HostReadCounter",
    "OpRecorder",
    "TrainStep",
    "achieved_tflops",
    "bench_device_augment",
    "bench_eval",
    "bench_latency",
    "bench_predict",
    "bench_train",
    "build",
    "check_attention",
    "cuda_sync_counter",
    "data_path_child",
    "environment",
    "find_max_batch",
    "free_memory",
    "host_batch",
    "make_shards",
    "mfu",
    "notes",
    "oom_guard",
    "peak_tflops",
    "print_table",
    "run",
    "run_data_path",
    "time_steps",
    "trainer_read_counter",
]
