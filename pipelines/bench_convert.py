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
import shutil
import tempfile
import time
from pathlib import Path


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _array_bytes(shards: Path, name: str) -> int:
    """Bytes of one array (image, points or mask) over every shard and group: data file plus zarr.json."""
    return sum(_dir_bytes(d) for d in shards.glob(f"*.zarr/*/{name}") if d.is_dir())


def _point_error(source, refs, out: Path) -> tuple[float, bool, bool]:
    """Max over samples of (|stored - converted| / |converted|) over valid points; masks and images exact?"""
    import numpy as np

    from datakit.shards import read_manifest_sample

    worst, masks_exact, images_exact = 0.0, True, True
    for i, ref in enumerate(refs):
        want = source.load(ref).validate().cleaned()
        got = read_manifest_sample(out / "manifest.parquet", i)
        v = want.valid
        err = np.linalg.norm(got.points[v].astype(np.float64) - want.points[v], axis=-1)
        norm = np.linalg.norm(want.points[v].astype(np.float64), axis=-1)
        worst = max(worst, float((err / np.maximum(norm, 1e-30)).max(initial=0.0)))
        masks_exact &= bool(np.array_equal(got.valid, want.valid) and np.array_equal(got.sky, want.sky))
        images_exact &= bool(np.array_equal(got.image, want.image))
    return worst, masks_exact, images_exact


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=48)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--shard-size", type=int, default=8)
    ap.add_argument("--points-dtype", default="float16", choices=("float16", "float32"))
    ap.add_argument("--image-codec", default="lossless", help="lossless (default) or jpeg:Q")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = ap.parse_args(argv)

    import ray

    from datakit.convert import ConvertConfig, convert, plan_shards
    from datakit.shards import write_shard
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

        rates = {}
        for workers in (1, 2):
            out = tmp / f"out_w{workers}"
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
            try:
                # warm the workers so Ray's start-up is not billed to the conversion
                ray.get([ray.remote(lambda: None).remote() for _ in range(workers)])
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
                rates[workers] = report.converted / (time.perf_counter() - t0)
            finally:
                ray.shutdown()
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
        print(f"  speed-up 2 vs 1 workers:                    {rates[2] / rates[1]:.2f}x")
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
