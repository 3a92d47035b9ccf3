"""The shard format beside its peers, in one run: bytes per sample and single-threaded sequential read speed.

The same procedural samples (``datakit.synth`` -> the ``procedural`` converter, as ``pipelines/bench_decode.py``)
are written as format-2 shards (``write_shard``, float16 points, lossless image), read back, and those decoded
arrays -- image uint8 HxWx3, points float16 HxWx3, mask uint8 HxW -- are written into each peer:

* ``mds``: mosaicml-streaming's MDSWriter, ``ndarray`` columns, ``compression="zstd"``; each pass decompresses
  the shard (as MDS does when it fetches one) and reads it with ``LocalDataset``;
* ``litdata``: ``litdata.optimize`` with ``compression="zstd", compression_level="sample"`` (one zstd frame a
  sample); read with ``StreamingDataset``;
* ``wds``: webdataset tar, image and mask as PNG (cv2), points as ``.npy``; read with ``WebDataset``.

Each reader's output is checked bit for bit against the project's decoded arrays before anything is timed.
Then every format is read sequentially, one sample after another in this one process, ``--rounds`` times,
interleaved; the figures are the best round: samples/s of wall time and CPU ms a sample (``process_time``,
all of the process's threads: litdata decodes in a thread of its own). "x raw" is bytes against the raw
files the samples came from.

The peers are the optional ``bench`` extra; install it in a venv of its own (mosaicml-streaming caps numpy and
transformers below this project's; docs/decisions.md)::

    python3.11 -m venv .venv-bench && .venv-bench/bin/pip install -c constraints/torch-cpu.txt -e '.[bench]'
    .venv-bench/bin/python -m pipelines.bench_peers [--n 64] [--size 512] [--rounds 3] [--json out.json]

``import streaming`` imports its vision datasets, which import a torchvision built for another torch; this
process therefore registers empty ``streaming.vision`` / ``streaming.multimodal`` modules before importing it
(``_import_streaming``): the MDS writer and reader never touch them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

Arrays = tuple[np.ndarray, np.ndarray, np.ndarray]  # image, points, mask
KEYS = ("image", "points", "mask")


def _import_streaming():
    """mosaicml-streaming without its torchvision-backed vision and multimodal datasets (see the docstring)."""
    for name in ("streaming.vision", "streaming.multimodal"):
        sys.modules.setdefault(name, types.ModuleType(name))
    import streaming

    return streaming


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


# --- writers: the decoded samples into each format ---------------------------------------------------------


def write_mds(out: Path, samples: list[Arrays]) -> None:
    streaming = _import_streaming()
    cols = dict.fromkeys(KEYS, "ndarray")
    with streaming.MDSWriter(out=str(out), columns=cols, compression="zstd") as w:
        for s in samples:
            w.write(dict(zip(KEYS, s)))


def _identity(item):
    return item


def write_litdata(out: Path, samples: list[Arrays]) -> None:
    import litdata

    items = [dict(zip(KEYS, s)) for s in samples]
    litdata.optimize(
        fn=_identity,
        inputs=items,
        output_dir=str(out),
        chunk_bytes="64MB",
        compression="zstd",
        compression_level="sample",
        num_workers=1,
    )


def write_wds(out: Path, samples: list[Arrays]) -> None:
    import cv2
    import webdataset as wds

    out.mkdir(parents=True)
    with wds.TarWriter(str(out / "shard-000000.tar")) as w:
        for k, (image, points, mask) in enumerate(samples):
            w.write(
                {
                    "__key__": f"{k:06d}",
                    "image.png": cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))[1].tobytes(),
                    "mask.png": cv2.imencode(".png", mask)[1].tobytes(),
                    "points.npy": points,
                }
            )


# --- readers: a sequential pass over each format -----------------------------------------------------------


def read_project(root: Path, n: int, group: str) -> Iterator[Arrays]:
    from datakit.format.shards import ShardReader

    reader = ShardReader(root)
    try:
        for k in range(n):
            yield reader.read("shards/s.zarr", group, k)
    finally:
        reader.close()


def read_mds(root: Path) -> Iterator[Arrays]:
    """Each pass decompresses the zstd shards first (what MDS does when it fetches a shard; its readers read
    the decompressed file), so a pass costs what reading the stored bytes costs, as for the other formats."""
    streaming = _import_streaming()
    from streaming.base.compression import decompress

    raws = []
    for shard in json.loads((root / "index.json").read_text())["shards"]:
        zinfo, raw = shard["zip_data"], root / shard["raw_data"]["basename"]
        raw.write_bytes(decompress(shard["compression"], (root / zinfo["basename"]).read_bytes()))
        raws.append(raw)
    try:
        ds = streaming.LocalDataset(local=str(root))
        for i in range(len(ds)):
            d = ds[i]
            yield d["image"], d["points"], d["mask"]
    finally:
        for raw in raws:
            raw.unlink()


def read_litdata(root: Path) -> Iterator[Arrays]:
    import litdata

    ds = litdata.StreamingDataset(str(root))
    for i in range(len(ds)):
        d = ds[i]
        yield d["image"], d["points"], d["mask"]


def _png(key: str, data: bytes):
    if not key.endswith(".png"):
        return None
    import cv2

    a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(a[..., ::-1]) if a.ndim == 3 else a


def read_wds(root: Path) -> Iterator[Arrays]:
    import webdataset as wds

    ds = wds.WebDataset(str(root / "shard-000000.tar"), shardshuffle=False).decode(_png)
    for d in ds:
        yield d["image.png"], d["points.npy"], d["mask.png"]


# --- the run -----------------------------------------------------------------------------------------------


def check_exact(name: str, got: Iterator[Arrays], want: list[Arrays]) -> None:
    n = 0
    for k, (arrs, ref) in enumerate(zip(got, want, strict=True)):
        for key, a, b in zip(KEYS, arrs, ref):
            a = np.asarray(a)
            if (
                a.dtype != b.dtype
                or a.shape != b.shape
                or not np.array_equal(a.view(np.uint8), b.view(np.uint8))
            ):
                raise SystemExit(
                    f"bench_peers: {name} sample {k} {key}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
                )
        n += 1
    if n != len(want):
        raise SystemExit(f"bench_peers: {name} read {n} samples, wrote {len(want)}")


def time_pass(read: Callable[[], Iterator[Arrays]]) -> tuple[float, float, int]:
    """(wall s, CPU s, samples) of one sequential pass."""
    t0, c0 = time.perf_counter(), time.process_time()
    n = sum(1 for _ in read())
    return time.perf_counter() - t0, time.process_time() - c0, n


def run(n: int, size: int, rounds: int, tmp: Path) -> dict:
    from datakit.format.shards import ShardReader, group_name, write_shard
    from datakit.sources import get_source
    from datakit.synth import SynthConfig, write_raw

    raw = tmp / "raw"
    write_raw(raw, SynthConfig(n=n, size=size, seed=0), progress=False)
    source = get_source("procedural")(raw)
    stored = [source.load(r).validate().cleaned() for r in source.discover().refs]
    group = group_name(size, size)
    write_shard(tmp / "project", "s", stored, points_dtype="float16")
    reader = ShardReader(tmp / "project")
    samples = [tuple(np.array(a) for a in reader.read("shards/s.zarr", group, k)) for k in range(n)]
    reader.close()

    roots = {"project": tmp / "project"}
    for name, write in (("mds", write_mds), ("litdata", write_litdata), ("wds", write_wds)):
        roots[name] = tmp / name
        write(roots[name], samples)
    readers: dict[str, Callable[[], Iterator[Arrays]]] = {
        "project": lambda: read_project(roots["project"], n, group),
        "mds": lambda: read_mds(roots["mds"]),
        "litdata": lambda: read_litdata(roots["litdata"]),
        "wds": lambda: read_wds(roots["wds"]),
    }
    for name, read in readers.items():  # exactness first; this pass also warms caches and decompressions
        check_exact(name, read(), samples)
    best: dict[str, tuple[float, float]] = {}
    for _ in range(rounds):
        for name, read in readers.items():
            wall, cpu, m = time_pass(read)
            w0, c0 = best.get(name, (float("inf"), float("inf")))
            best[name] = (min(w0, wall / m), min(c0, cpu / m))
    raw_bytes = _dir_bytes(raw)
    rows = {}
    for name, (wall, cpu) in best.items():
        b = _dir_bytes(roots[name]) if name != "project" else _dir_bytes(roots[name] / "shards")
        rows[name] = {
            "bytes_per_sample": b / n,
            "x_raw": b / raw_bytes,
            "samples_per_s": 1 / wall,
            "cpu_ms_per_sample": cpu * 1e3,
        }
    return {"n": n, "size": size, "rounds": rounds, "raw_bytes_per_sample": raw_bytes / n, "formats": rows}


def print_table(res: dict) -> None:
    rows = res["formats"]
    p = rows["project"]
    print(
        f"procedural {res['size']}x{res['size']}, {res['n']} samples (raw {res['raw_bytes_per_sample'] / 1e6:.2f} "
        f"MB a sample), single-threaded sequential read, best of {res['rounds']}"
    )
    print(
        f"  {'format':9s} {'MB/sample':>9s} {'x raw':>6s} {'samples/s':>10s} {'CPU ms':>7s} {'project speed x':>16s}"
    )
    for name, r in rows.items():
        print(
            f"  {name:9s} {r['bytes_per_sample'] / 1e6:9.3f} {r['x_raw']:6.2f} {r['samples_per_s']:10.1f} "
            f"{r['cpu_ms_per_sample']:7.3f} {p['samples_per_s'] / r['samples_per_s']:15.2f}x"
        )


def single_threaded() -> None:
    """One compute thread for every reader, as in a loader worker (``datakit.load.stream``): OpenCV's and
    torch's pools would otherwise spread one reader's decode over both cores and flatter its wall time."""
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64, help="samples (one shard / chunk / tar)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds; each figure is the best")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    for flag, v in (("--n", args.n), ("--size", args.size), ("--rounds", args.rounds)):
        if v < 1:
            raise SystemExit(f"bench_peers: {flag}={v}: expected an integer >= 1")
    single_threaded()
    tmp = Path(tempfile.mkdtemp(prefix="bench_peers_"))
    try:
        res = run(args.n, args.size, args.rounds, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print_table(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
