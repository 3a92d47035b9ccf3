"""Loader throughput on procedural shards: can a node's CPUs feed the GPUs, and what does the batch contract cost?

For each working resolution (256 from 240x320 sources like SceneNet-RGBD, 512 from 720x1280 sources like
OmniWorld-Game / Synscapes) it times, side by side in one run:

* per process (this process = one DataLoader worker, one thread; CPU time of this process, so other load
  on a shared machine costs less accuracy than wall time would):
  - floor: bare shard reads (image, points, mask of the same rows, every pixel decoded: ``ShardCache.read``);
    the loader decodes only what each sample's window keeps (``datakit.load.windowed``), so its rows may
    beat this floor;
  - for reference, the same reads through zarr's API (``ShardCache(direct=False)``);
  - no augmentation: ``PointMapStream`` with the evaluation transform (shorter side to S, centre crop) and
    batch assembly in the contract's layout (uint8 image, float16 points);
  - full augmentation: the paper's stage-1 (256) / stage-2 (512) geometric and photometric augmentation;
  - with ``--photometric-on-device``, also the CPU part of the same with ``photometric_on_device=True``:
    geometry, the draws and the JPEG samples (whole) stay on the CPU, the rest of the photometry goes to the
    device (``pointdit.train.device_augment``, timed on a GPU by ``pipelines.gpu_check``);
  - full augmentation, float32 contract: the same, then the image widened to float32 / 255 and the points
    to float32 on the worker (what the loader sent before the uint8 / float16 contract);
* through a ``DataLoader`` with ``--loader-workers`` processes (wall time of the consuming process, so it
  includes the transfer of every batch to it): the float32 contract, the uint8 / float16 contract with
  batches copied into shared memory at send time (torch's default), and the contract as the loader sends it
  (batches allocated in shared memory by the worker, ``PointMapStream.share_batches``); with the bytes per
  sample that cross the process boundary.

Then the CPU cores per GPU that PointDiT-B needs at 40 % of an H100 (about 1,700 samples/s at 256 and 360 at
512, docs/model.md) = target / (full-augmentation samples/s per process), both ways with
``--photometric-on-device`` (``cores_per_gpu`` in the JSON is then the device way's; both are there too). Every
timing is the best of
``--repeats`` passes over the same rows after a warm-up pass (shards open, files in the page cache), so it
measures CPU cost, not disk or network.

    python -m pipelines.bench_loader [--out DIR] [--n 16] [--samples 128] [--repeats 3] [--loader-workers 2]
        [--photometric-on-device]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from datakit import PointMapStream, ShardCache

# PointDiT-B training samples/s per H100 at 40 % MFU (docs/model.md)
TARGETS = {256: 1700.0, 512: 360.0}
BATCH_KEYS = ("image", "points", "valid", "sky")


@dataclass
class Result:
    resolution: int
    source_hw: str
    mode: str
    samples_per_s: float
    ms_per_sample: float
    x_floor: float | None  # samples/s against the floor's (per-process rows only)
    ipc_bytes_per_sample: int | None = None  # tensor bytes per sample crossing the process boundary


class Float32ContractStream(PointMapStream):
    """The float32 contract, for comparison: image / 255 and points widened to float32 on the worker, and the
    batch left for torch to copy into shared memory when it is sent (as the loader did before)."""

    share_batches = False

    def make_batch(self, step: int, worker: int = 0) -> dict[str, Any]:
        batch = super().make_batch(step, worker)
        batch["image"] = batch["image"].float().div_(255.0)
        batch["points"] = batch["points"].float()
        return batch


class CopiedAtSendStream(PointMapStream):
    """The uint8 / float16 contract with batches in private memory: torch copies them at send time."""

    share_batches = False


def _parse_hw(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def prepare(out: Path, hw: tuple[int, int], n: int, seed: int = 0) -> Path:
    """Render ``n`` procedural scenes at ``hw`` and convert them (reused when already there)."""
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    ds = out / f"procedural_{hw[0]}x{hw[1]}_n{n}"
    if (ds / "manifest.parquet").exists():
        return ds
    raw = out / f"raw_{hw[0]}x{hw[1]}_n{n}"
    t = time.perf_counter()
    write_raw(raw, SynthConfig(n=n, size=hw, seed=seed, workers=min(4, os.cpu_count() or 1)), progress=False)
    convert(ConvertConfig(source="procedural", src=raw, out=ds, use_ray=False, progress=False))
    print(f"prepared {n} procedural scenes at {hw[0]}x{hw[1]} in {time.perf_counter() - t:.1f} s -> {ds}")
    return ds


def _best(fn: Callable[[], None], repeats: int, clock: Callable[[], float] = time.process_time) -> float:
    fn()  # warm-up: open shards, fill the page cache, start nothing new in the timed passes
    times = []
    for _ in range(repeats):
        t = clock()
        fn()
        times.append(clock() - t)
    return min(times)


DEVICE_MODE = "  full, photometric on device (CPU part)"


def batch_draw_bytes(s: PointMapStream) -> int:
    """Bytes a sample's shipped photometric draws add to what crosses the process boundary."""
    return s.make_batch(0)["photometric"][0].numel() * 8


def ipc_bytes(batch: dict[str, Any]) -> int:
    """Tensor bytes of one batch (what a worker hands over; the id strings are noise beside them)."""
    return sum(batch[k].numel() * batch[k].element_size() for k in BATCH_KEYS)


def bench_resolution(
    ds: Path,
    size: int,
    hw: tuple[int, int],
    samples: int,
    batch: int,
    repeats: int,
    workers: int,
    photometric_on_device: bool = False,
) -> list[Result]:
    steps = max(1, samples // batch)
    n = steps * batch
    preset = "stage1" if size <= 256 else "stage2"

    def stream(
        augment: str, cls: type[PointMapStream] = PointMapStream, k: int = 1, on_device: bool = False
    ) -> PointMapStream:
        return cls(
            ds,
            size,
            seed=0,
            augment=augment,
            batch_size=batch,
            steps=steps * k,
            photometric_on_device=on_device,
        )

    ref = stream(preset)
    seq = ref.sequence()
    rows = [int(r) for s in range(steps) for r in seq.rows_at(*ref.batch_positions(s))]
    r = ref.rows

    def reads(direct: bool) -> Callable[[], None]:
        def go() -> None:
            cache = ShardCache(direct=direct)
            for row in rows:
                cache.read(
                    r.roots[r.root_code[row]],
                    r.shards[r.shard_code[row]],
                    r.groups[r.group_code[row]],
                    int(r.index[row]),
                )

        return go

    def run(
        augment: str, cls: type[PointMapStream] = PointMapStream, on_device: bool = False
    ) -> Callable[[], None]:
        def go() -> None:
            for _ in stream(augment, cls, on_device=on_device):
                pass

        return go

    # one batch of each contract, for the bytes that cross the process boundary
    new_bytes = ipc_bytes(stream(preset).make_batch(0)) // batch
    old_bytes = ipc_bytes(stream(preset, Float32ContractStream).make_batch(0)) // batch

    t_floor = _best(reads(True), repeats)
    per_process = [
        ("floor (bare shard reads)", t_floor, None),
        ("  for reference: zarr API reads", _best(reads(False), repeats), None),
        ("no augmentation", _best(run("none"), repeats), new_bytes),
        (f"full augmentation ({preset})", _best(run(preset), repeats), new_bytes),
        ("  full, float32 contract", _best(run(preset, Float32ContractStream), repeats), old_bytes),
    ]
    if photometric_on_device:
        t = _best(run(preset, on_device=True), repeats)
        per_process.append((DEVICE_MODE, t, new_bytes + batch_draw_bytes(stream(preset, on_device=True))))
    src = f"{hw[0]}x{hw[1]}"
    out = [Result(size, src, mode, n / t, 1e3 * t / n, t_floor / t, b) for mode, t, b in per_process]
    if workers:
        for label, cls, b in (
            ("float32 contract", Float32ContractStream, old_bytes),
            ("uint8/f16, copied at send", CopiedAtSendStream, new_bytes),
            ("uint8/f16, shared by worker", PointMapStream, new_bytes),
        ):

            def loader(cls: type[PointMapStream] = cls) -> None:
                for _ in stream(preset, cls, k=workers).loader(num_workers=workers):
                    pass

            t = _best(loader, repeats, clock=time.perf_counter)
            m = n * workers
            out.append(Result(size, src, f"DataLoader x{workers}: {label}", m / t, 1e3 * t / m, None, b))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=None, help="where the procedural shards go (default: a temporary dir)")
    p.add_argument("--n", type=int, default=16, help="procedural scenes per resolution")
    p.add_argument("--samples", type=int, default=128, help="samples timed per mode (and per loader worker)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--src256", default="240x320", help="source HxW for the 256 runs")
    p.add_argument("--src512", default="720x1280", help="source HxW for the 512 runs")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument(
        "--loader-workers",
        type=int,
        default=2,
        help="also time DataLoaders with this many workers, both contracts (0: skip)",
    )
    p.add_argument(
        "--photometric-on-device",
        action="store_true",
        help="also time the loader's CPU part with the photometric ops on the device; cores_per_gpu counts that",
    )
    p.add_argument(
        "--source",
        choices=("local", "s3"),
        default="local",
        help="s3: also stream the same shards from a local S3 server (moto, started here) against local disk",
    )
    args = p.parse_args(argv)

    torch.set_num_threads(1)  # one worker process = one core
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_loader_")
        out = Path(tmp.name)
    else:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)

    results: list[Result] = []
    prepared: dict[int, Path] = {}
    for size, src in ((256, args.src256), (512, args.src512)):
        hw = _parse_hw(src)
        ds = prepared[size] = prepare(out, hw, args.n)
        results.extend(
            bench_resolution(
                ds,
                size,
                hw,
                args.samples,
                args.batch,
                args.repeats,
                args.loader_workers,
                args.photometric_on_device,
            )
        )

    print(
        f"\nloader throughput (best of {args.repeats}, {args.samples} samples, batch {args.batch}, "
        f"{os.cpu_count()} CPUs visible; per-process rows: CPU time of one single-threaded process; "
        "DataLoader rows: wall time of the consumer, all workers together)"
    )
    head = f"{'S':>4} {'source':>9}  {'mode':<40} {'samples/s':>10} {'ms/sample':>10} {'x floor':>8} {'IPC KB':>8}"
    print(head)
    print("-" * len(head))
    for r in results:
        xf = f"{r.x_floor:.2f}" if r.x_floor is not None else ""
        kb = f"{r.ipc_bytes_per_sample / 1024:.0f}" if r.ipc_bytes_per_sample else ""
        print(
            f"{r.resolution:>4} {r.source_hw:>9}  {r.mode:<40} {r.samples_per_s:>10.1f} "
            f"{r.ms_per_sample:>10.2f} {xf:>8} {kb:>8}"
        )
    print()
    needs, needs_dev = {}, {}
    for size, target in TARGETS.items():
        full = next(r for r in results if r.resolution == size and r.mode.startswith("full"))
        floor = next(r for r in results if r.resolution == size and r.mode.startswith("floor"))
        needs[size] = target / full.samples_per_s
        print(
            f"PointDiT-B at {size}: {target:,.0f} samples/s per GPU needs {needs[size]:.1f} loader cores per GPU "
            f"with full augmentation ({target / floor.samples_per_s:.1f} for the bare reads alone)"
        )
        dev = next((r for r in results if r.resolution == size and r.mode == DEVICE_MODE), None)
        if dev is not None:
            needs_dev[size] = target / dev.samples_per_s
            print(
                f"  with the photometric ops on the device: {needs_dev[size]:.1f} loader cores per GPU "
                f"(JPEG samples and the geometry stay on the CPU)"
            )
        dl = {
            r.mode.split(": ", 1)[1]: r
            for r in results
            if r.resolution == size and r.mode.startswith("DataLoader")
        }
        if dl:
            old, new = dl["float32 contract"], dl["uint8/f16, shared by worker"]
            print(
                f"  batch contract at {size}: {old.ipc_bytes_per_sample / new.ipc_bytes_per_sample:.2f}x fewer "
                f"bytes across the process boundary, {new.samples_per_s / old.samples_per_s:.2f}x the samples/s "
                f"of the float32 contract through the DataLoader"
            )
    s3 = []
    if args.source == "s3":  # pipelines.bench_object_store: the S3 server, the upload, the side-by-side rows
        from pipelines.bench_object_store import loader_s3_vs_local, print_s3_vs_local

        w = max(1, args.loader_workers)
        s3 = loader_s3_vs_local(prepared, args.samples, args.batch, args.repeats, w)
        print_s3_vs_local(s3, w, args.batch)
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "results": [asdict(r) for r in results],
                    "cores_per_gpu": needs_dev or needs,
                    "cores_per_gpu_photometric_on_cpu": needs,
                    "cores_per_gpu_photometric_on_device": needs_dev or None,
                    "s3": s3,
                },
                indent=2,
            )
        )
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
