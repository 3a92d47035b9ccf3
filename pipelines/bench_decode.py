"""Per-sample decode cost of shard format 1 against format 2, side by side in one run, in CPU time.

For each size (256 and 512 by default) the same procedural samples (``datakit.synth`` -> the ``procedural``
converter's loading, as ``pipelines/bench_convert.py`` does) are written twice: as format 2 by ``write_shard``
and as format 1 exactly as its writer made it (``tests.fixtures.shards.write_v1_shard``: bytes + zstd level 3,
float16 points, no chunk checksum). The chunk bytes are read into memory first, so what is timed is the decode
alone, per array (``DirectArray.decode``: checksum + codec), plus the reader's non-finite check on the points; "total" is the sum, "read" is a whole
``ShardReader.read`` from the (page-cached) files. Timings are CPU time (``time.process_time``: the machine is
shared) per sample, the best of ``--rounds`` rounds, the formats interleaved within each round. A third column
times the format-2 encoders (``encode_points`` / ``encode_image``) and the rows also say bytes per sample.

    .venv/bin/python -m pipelines.bench_decode [--n 12] [--sizes 256,512] [--rounds 5] [--points-dtype float16]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _chunks(root: Path, shard: str, group: str) -> list[tuple[object, list[bytes | None]]]:
    """Per array (image, points, mask) of one group: its ``DirectArray`` and every sample's chunk bytes."""
    from datakit.format.shards import ShardReader

    arrays = ShardReader(root).arrays(shard, group)
    out = []
    for a in arrays:
        data = []
        for k in range(len(a)):
            span = a.span(k)
            data.append(None if span is None else a.store.read_range(a.key, *span))
        out.append((a, data))
    return out


def _cpu(fn, reps: int) -> float:
    """CPU seconds per call of ``fn`` over ``reps`` calls."""
    t0 = time.process_time()
    for _ in range(reps):
        fn()
    return (time.process_time() - t0) / reps


def _decode_times(chunks, reader, shard: str, group: str, reps: int) -> dict[str, float]:
    """CPU seconds per sample: image, points, mask decode; the finite check; a whole ``ShardReader.read``."""
    (img_a, img_d), (pts_a, pts_d), (msk_a, msk_d) = chunks
    n = len(img_d)
    first = tuple(a.decode(0, d[0]) for a, d in chunks)

    def each(a, data):
        return lambda: [a.decode(k, data[k]) for k in range(n)]

    t = {
        "image": _cpu(each(img_a, img_d), reps) / n,
        "points": _cpu(each(pts_a, pts_d), reps) / n,
        "mask": _cpu(each(msk_a, msk_d), reps) / n,
        "finite check": _cpu(lambda: reader._checked(shard, group, 0, first), reps * n) / 1,
    }
    t["total"] = sum(t.values())
    t["read"] = _cpu(lambda: [reader.read(shard, group, k) for k in range(n)], reps) / n
    return t


def _encode_times(samples, points_dtype: str, reps: int) -> dict[str, float]:
    from numcodecs import Zstd

    from datakit.format import shards as sh
    from datakit.format.shard_codecs import encode_image, encode_points

    n = len(samples)
    pts = [s.points.astype(points_dtype)[None] for s in samples]
    imgs = [s.image[None] for s in samples]
    return {
        "points": _cpu(lambda: [encode_points(p, sh.ZSTD_LEVEL) for p in pts], reps) / n,
        "image": _cpu(lambda: [encode_image(i) for i in imgs], reps) / n,
        "points f1": _cpu(lambda: [Zstd(sh.ZSTD_LEVEL).encode(p.astype(np.float16)) for p in pts], reps) / n,
        "image f1": _cpu(lambda: [Zstd(sh.ZSTD_LEVEL).encode(i) for i in imgs], reps) / n,
    }


def _stored(root: Path) -> dict[str, int]:
    return {
        name: sum(p.stat().st_size for p in root.glob(f"shards/*.zarr/*/{name}/c/**/*") if p.is_file())
        for name in ("image", "points", "mask")
    }


def bench_size(tmp: Path, size: int, n: int, rounds: int, points_dtype: str) -> None:
    from datakit.format.shards import ShardReader, group_name, write_shard
    from datakit.sources import get_source
    from datakit.synth import SynthConfig, write_raw
    from tests.fixtures.shards import write_v1_shard  # format 1 is no longer written by datakit

    raw = tmp / f"raw{size}"
    write_raw(raw, SynthConfig(n=n, size=size, seed=0), progress=False)
    source = get_source("procedural")(raw)
    samples = [source.load(r).validate().cleaned() for r in source.discover().refs]
    group = group_name(size, size)
    shard = "shards/s.zarr"
    roots = {1: tmp / f"f1_{size}", 2: tmp / f"f2_{size}"}
    write_v1_shard(roots[1], "s", samples)
    write_shard(roots[2], "s", samples, points_dtype=points_dtype)
    chunks = {v: _chunks(r, shard, group) for v, r in roots.items()}
    readers = {v: ShardReader(r) for v, r in roots.items()}
    for v in (1, 2):  # both formats decode to the same samples (points: float16 in format 1)
        for k, s in enumerate(samples):
            img, pts, _ = readers[v].read(shard, group, k)
            assert np.array_equal(img, s.image), f"format {v} sample {k}: image differs"
            want = s.points.astype(np.float16 if v == 1 else points_dtype)
            assert np.array_equal(pts.view(np.uint8), want.view(np.uint8)), f"format {v} sample {k}: points"

    reps = max(1, 48 // n)
    best: dict[int, dict[str, float]] = {1: {}, 2: {}}
    for _ in range(rounds):  # interleaved: drift on a shared machine hits both formats alike
        for v in (1, 2):
            t = _decode_times(chunks[v], readers[v], shard, group, reps)
            best[v] = {k: min(t[k], best[v].get(k, float("inf"))) for k in t}
    enc: dict[str, float] = {}
    for _ in range(max(1, rounds // 2)):
        t = _encode_times(samples, points_dtype, max(1, reps // 2))
        enc = {k: min(t[k], enc.get(k, float("inf"))) for k in t}
    sizes = {v: _stored(r) for v, r in roots.items()}

    print(
        f"procedural {size}x{size}, {n} samples, format 2 points {points_dtype}, image lossless; CPU ms/sample"
    )
    print(f"  {'':14s} {'format 1':>9s} {'format 2':>9s} {'f2 / f1':>8s}   {'f1 kB':>7s} {'f2 kB':>7s}")
    for key in ("points", "image", "mask", "finite check", "total", "read"):
        a, b = best[1][key] * 1e3, best[2][key] * 1e3
        kb = (
            f"   {sizes[1][key] / n / 1e3:7.1f} {sizes[2][key] / n / 1e3:7.1f}"
            if key in sizes[1]
            else (
                f"   {sum(sizes[1].values()) / n / 1e3:7.1f} {sum(sizes[2].values()) / n / 1e3:7.1f}"
                if key == "total"
                else ""
            )
        )
        print(f"  {key:14s} {a:9.3f} {b:9.3f} {b / a:7.2f}x{kb}")
    print(
        f"  reads/s per process (1 / read): format 1 {1 / best[1]['read']:.0f}, format 2 {1 / best[2]['read']:.0f}"
    )
    print(
        "  encode (format 2 codec / format 1 zstd): "
        + ", ".join(
            f"{k} {enc[k] * 1e3:.2f} / {enc[k + ' f1'] * 1e3:.2f} ms ({enc[k] / enc[k + ' f1']:.2f}x)"
            for k in ("points", "image")
        )
    )
    for r in readers.values():
        r.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=12, help="samples per size (one shard)")
    ap.add_argument("--sizes", default="256,512")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds; each figure is the best")
    ap.add_argument("--points-dtype", default="float16", choices=("float16", "float32"))
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_decode_"))
    try:
        for size in (int(s) for s in args.sizes.split(",")):
            bench_size(tmp, size, args.n, args.rounds, args.points_dtype)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
