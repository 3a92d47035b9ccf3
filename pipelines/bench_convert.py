"""Conversion throughput on the procedural source at 512x512, measured side by side in one run.

Prints samples/s of ``datakit convert`` with 1 and 2 Ray workers and the speed-up; the floor (the same
samples' raw decode plus shard encode, in-process, no Ray and no manifest work) and the ratio of converter
throughput to that floor; and the bytes per stored sample: points, image and mask separately (each array's
shard file plus its metadata), their total and the raw files' bytes, with the point error actually measured
against the float32 points the converter produced (bound: 2^-11 of the norm for float16).

    .venv/bin/python -m pipelines.bench_convert [--n 48] [--size 512] [--points-dtype float32] [--image-codec jpeg:95]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _array_bytes(shards: Path, name: str) -> int:
    """Bytes of one array (image, points or mask) over every shard and group: data file plus zarr.json."""
    return sum(_dir_bytes(d) for d in shards.glob(f"*.zarr/*/{name}") if d.is_dir())


def _point_error(source, refs, out: Path) -> tuple[float, bool, bool]:
    """Max over samples of (|stored - converted| / |converted|) over valid points; masks and images exact?"""
    import numpy as np

    from datakit import read_sample

    worst, masks_exact, images_exact = 0.0, True, True
    for i, ref in enumerate(refs):
        want = source.load(ref).validate().cleaned()
        got = read_sample(out / "manifest.parquet", i)
        v = want.valid
        err = np.linalg.norm(got.points[v].astype(np.float64) - want.points[v], axis=-1)
        norm = np.linalg.norm(want.points[v].astype(np.float64), axis=-1)
        worst = max(worst, float((err / np.maximum(norm, 1e-30)).max(initial=0.0)))
        masks_exact &= bool(np.array_equal(got.valid, want.valid) and np.array_equal(got.sky, want.sky))
        images_exact &= bool(np.array_equal(got.image, want.image))
    return worst, masks_exact, images_exact


def _warm(ray, workers: int) -> None:
    """Start-up is not conversion: wait until `workers` distinct worker processes have each imported the
    conversion modules. (A lambda per worker is not enough: two may land on one process while the other is
    still starting, and the first shard on each worker pays ~1 s of imports; either billed the speed-up a
    random 1.6-1.9x on 48 samples.)"""

    @ray.remote(num_cpus=1)
    def ready() -> int:
        import os

        import zarr  # noqa: F401

        import datakit.convert.engine  # noqa: F401
        import datakit.sources.procedural  # noqa: F401

        time.sleep(0.2)  # hold the CPU so the next call lands on another worker
        return os.getpid()

    seen: set[int] = set()
    deadline = time.time() + 120
    while len(seen) < workers and time.time() < deadline:
        seen.update(ray.get([ready.remote() for _ in range(workers)]))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=48)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--shard-size", type=int, default=8)
    ap.add_argument("--points-dtype", default="float16", choices=("float16", "float32"))
    ap.add_argument("--image-codec", default="lossless", help="lossless (default) or jpeg:Q")
    ap.add_argument("--repeat", type=int, default=1, help="interleaved 1/2-worker pairs; rates are medians")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = ap.parse_args(argv)

    import ray

    from datakit.convert.engine import ConvertConfig, convert, plan_shards
    from datakit.convert.ray_local import init_local, shutdown_local
    from datakit.format.shards import write_shard
    from datakit.sources import get_source
    from datakit.synth import SynthConfig, write_raw

    tmp = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    try:
        raw = tmp / "raw"
        write_raw(raw, SynthConfig(n=args.n, size=args.size, seed=0), progress=False)

        # floor: decode + validate + shard encode in this process, no Ray, no manifest
        source = get_source("procedural")(raw)
        refs = source.discover().refs
        t0 = time.perf_counter()
        for plan in plan_shards(refs, args.shard_size):
            samples = [source.load(r).validate().cleaned() for r in plan.refs]
            write_shard(
                tmp / "floor",
                plan.name,
                samples,
                points_dtype=args.points_dtype,
                image_codec=args.image_codec,
            )
        floor = len(refs) / (time.perf_counter() - t0)

        all_rates: dict[int, list[float]] = {1: [], 2: []}
        splits: list[str] = []
        for rep, workers in enumerate([1, 2] * args.repeat):  # interleaved: drift hits both alike
            out = tmp / f"out_w{workers}" if rep < 2 else tmp / f"rep{rep}"
            init_local(num_cpus=workers)
            try:
                _warm(ray, workers)  # every worker process up, conversion modules imported: not billed
                t0 = time.perf_counter()
                report = convert(
                    ConvertConfig(
                        "procedural",
                        raw,
                        out,
                        shard_size=args.shard_size,
                        progress=False,
                        use_ray=True,
                        points_dtype=args.points_dtype,
                        image_codec=args.image_codec,
                    )
                )
                all_rates[workers].append(report.converted / (time.perf_counter() - t0))
                if workers == 2:  # shards per worker process: 3/3 scales, 4/2 caps the speed-up at 1.5x
                    pids = [json.loads(p.read_text())["pid"] for p in (out / "parts").glob("*.json")]
                    splits.append("/".join(str(c) for c in sorted(Counter(pids).values(), reverse=True)))
            finally:
                shutdown_local()
        rates = {w: statistics.median(r) for w, r in all_rates.items()}
        ratios = [b / a for a, b in zip(all_rates[1], all_rates[2])]
        n = len(refs)
        shards = tmp / "out_w1" / "shards"
        stored = _dir_bytes(shards) / n
        per_array = {name: _array_bytes(shards, name) / n for name in ("points", "image", "mask")}
        raw_bytes = _dir_bytes(raw / "scenes") / n
        raw_files = {
            name: sum(p.stat().st_size for p in (raw / "scenes").glob(f"*/{name}")) / n
            for name in ("depth.png", "rgb.png", "sky.png")
        }
        worst, masks_exact, images_exact = _point_error(source, refs, tmp / "out_w1")

        print(f"procedural {args.size}x{args.size}, {len(refs)} samples, shard size {args.shard_size}")
        print(f"  floor (decode + shard encode, in-process):  {floor:7.1f} samples/s")
        print(
            f"  datakit convert, 1 Ray worker:              {rates[1]:7.1f} samples/s  ({rates[1] / floor:.2f}x floor)"
        )
        print(
            f"  datakit convert, 2 Ray workers:             {rates[2]:7.1f} samples/s  ({rates[2] / floor:.2f}x floor)"
        )
        print(
            f"  speed-up 2 vs 1 workers:                    {rates[2] / rates[1]:.2f}x"
            + (
                f"  (median of {len(ratios)} pairs; each: {', '.join(f'{r:.2f}' for r in ratios)})"
                if args.repeat > 1
                else ""
            )
        )
        print(f"  shards per worker with 2 workers:           {', '.join(splits)}")
        print(f"  storage: points {args.points_dtype}, image {args.image_codec}")
        print(
            "  bytes per stored sample:  "
            + ", ".join(f"{k} {v / 1e3:.1f} kB" for k, v in per_array.items())
            + f", total {stored / 1e3:.1f} kB (with group metadata)"
        )
        print(
            "  raw files per sample:     "
            + ", ".join(f"{k} {v / 1e3:.1f} kB" for k, v in raw_files.items())
            + f", total {raw_bytes / 1e3:.1f} kB (with json)"
        )
        print(f"  stored / raw:             {stored / raw_bytes:.2f}x")
        print(
            f"  max point error {worst:.3g} of the norm (float16 bound 2^-11 = {2.0**-11:.3g}); "
            f"masks exact: {masks_exact}; images exact: {images_exact}"
        )
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
