"""Loader throughput per worker process, on procedural shards: can a node's CPUs feed the GPUs?

For each working resolution (256 from 240x320 sources like SceneNet-RGBD, 512 from 720x1280 sources like
OmniWorld-Game / Synscapes) it times, in this one process (= one DataLoader worker):

* floor: bare shard reads (image, points, mask byte of the same rows, zarr decode only);
* no augmentation: the same rows through ``PointMapStream`` with the evaluation transform (shorter side to S,
  centre crop) and batch assembly into the float32 tensors of the batch contract;
* full augmentation: the paper's stage-1 (256) / stage-2 (512) geometric and photometric augmentation;
* for reference, the same reads through zarr's API (``ShardReader(direct=False)``), which the loader's
  direct shard reader replaces, and optionally (``--loader-workers N``) the full pipeline through a
  ``DataLoader`` with N worker processes (reported per process, IPC included).

Then the CPU cores per GPU that PointDiT-B needs at 40 % of an H100 (``docs/model.md`` section 4: about
1,700 samples/s at 256 and 360 at 512) = target / (full-augmentation samples/s per process). Every timing is
the best of ``--repeats`` passes over the same rows after a warm-up pass (shards open, files in the page
cache), so it measures CPU cost, not disk or network.

    python -m pipelines.bench_loader [--out DIR] [--n 16] [--samples 128] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from datakit.shards import ShardReader
from datakit.stream import PointMapStream, ShardCache

# PointDiT-B training samples/s per H100 at 40 % MFU (docs/model.md, section 4)
TARGETS = {256: 1700.0, 512: 360.0}


@dataclass
class Result:
    resolution: int
    source_hw: str
    mode: str
    samples_per_s: float
    ms_per_sample: float
    x_floor: float


def _parse_hw(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def prepare(out: Path, hw: tuple[int, int], n: int, seed: int = 0) -> Path:
    """Render ``n`` procedural scenes at ``hw`` and convert them (reused when already there)."""
    from datakit.convert import ConvertConfig, convert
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


def _best(fn, repeats: int) -> float:
    fn()  # warm-up: open shards, fill the page cache
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_resolution(
    ds: Path, size: int, hw: tuple[int, int], samples: int, batch: int, repeats: int, workers: int = 0
) -> list[Result]:
    steps = max(1, samples // batch)
    n = steps * batch
    preset = "stage1" if size <= 256 else "stage2"

    def stream(augment: str) -> PointMapStream:
        return PointMapStream(ds, size, seed=0, augment=augment, batch_size=batch, steps=steps)

    ref = stream(preset)
    seq = ref.sequence()
    rows = [int(r) for s in range(steps) for r in seq.rows_at(*ref.batch_positions(s))]
    r = ref.rows

    def floor() -> None:
        cache = ShardCache()
        for row in rows:
            cache.read(
                r.roots[r.root_code[row]],
                r.shards[r.shard_code[row]],
                r.groups[r.group_code[row]],
                int(r.index[row]),
            )

    def run(augment: str):
        def go() -> None:
            for _ in stream(augment):
                pass

        return go

    def zarr_reads() -> None:
        reader = ShardReader(r.roots[0], direct=False)  # zarr's own API: the reference
        for row in rows:
            reader.read_arrays(r.shards[r.shard_code[row]], r.groups[r.group_code[row]], int(r.index[row]))

    t_floor = _best(floor, repeats)
    timings = [
        ("floor (bare shard reads)", t_floor),
        ("  for reference: zarr API reads", _best(zarr_reads, repeats)),
        ("no augmentation", _best(run("none"), repeats)),
        (f"full augmentation ({preset})", _best(run(preset), repeats)),
    ]
    if workers:

        def loader() -> None:
            s = PointMapStream(ds, size, seed=0, augment=preset, batch_size=batch, steps=steps * workers)
            for _ in s.loader(num_workers=workers):
                pass

        t = _best(loader, repeats)
        timings.append((f"full, DataLoader x{workers} workers", t / workers))
    src = f"{hw[0]}x{hw[1]}"
    return [Result(size, src, mode, n / t, 1e3 * t / n, t / t_floor) for mode, t in timings]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=None, help="where the procedural shards go (default: a temporary dir)")
    p.add_argument("--n", type=int, default=16, help="procedural scenes per resolution")
    p.add_argument("--samples", type=int, default=128, help="samples timed per mode")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--src256", default="240x320", help="source HxW for the 256 runs")
    p.add_argument("--src512", default="720x1280", help="source HxW for the 512 runs")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument(
        "--loader-workers",
        type=int,
        default=0,
        help="also time a DataLoader with this many workers (per-process rate = total / workers)",
    )
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)  # one worker process = one core
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_loader_")
        out = Path(tmp.name)
    else:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)

    results: list[Result] = []
    for size, src in ((256, args.src256), (512, args.src512)):
        hw = _parse_hw(src)
        ds = prepare(out, hw, args.n)
        results.extend(
            bench_resolution(ds, size, hw, args.samples, args.batch, args.repeats, args.loader_workers)
        )

    print(
        f"\nloader throughput per worker process (1 thread, best of {args.repeats}, {args.samples} samples, "
        f"batch {args.batch}, {os.cpu_count()} CPUs visible)"
    )
    head = f"{'S':>4} {'source':>9}  {'mode':<30} {'samples/s':>10} {'ms/sample':>10} {'x floor':>8}"
    print(head)
    print("-" * len(head))
    for r in results:
        print(
            f"{r.resolution:>4} {r.source_hw:>9}  {r.mode:<30} {r.samples_per_s:>10.1f} {r.ms_per_sample:>10.2f} "
            f"{r.x_floor:>8.2f}"
        )
    print()
    needs = {}
    for size, target in TARGETS.items():
        full = next(r for r in results if r.resolution == size and r.mode.startswith("full"))
        floor = next(r for r in results if r.resolution == size and r.mode.startswith("floor"))
        needs[size] = target / full.samples_per_s
        print(
            f"PointDiT-B at {size}: {target:,.0f} samples/s per GPU needs {needs[size]:.1f} loader cores per GPU "
            f"with full augmentation ({target / floor.samples_per_s:.1f} for the bare reads alone)"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"results": [asdict(r) for r in results], "cores_per_gpu": needs}, indent=2)
        )
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
