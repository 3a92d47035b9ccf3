"""Which S3 client datakit uses: obstore against fsspec + s3fs, measured side by side in one run.

Against the local moto server (``tests/s3server.py``, started here), for each client: the median latency
of one ranged GET of a sample-sized range (what the loader does per array), the throughput of ranged GETs
issued by a pool of threads (what read-ahead does), and the same from a forked child process (a DataLoader
worker), where a client must be re-created after the fork. The server is local, so these figures measure
the client's own overhead per request, which is what separates the two (network latency adds equally to
both). Usage: ``python -m pipelines.bench_object_store [--size-kb 200] [--requests 200]``.

``--cache`` measures the node-local shard cache instead (``datakit.store.cache``): training epochs 1 and 2
from the S3 server with the cache (unbounded, and limited below the data) against local disk and against
no cache, and the bytes each epoch fetched: ``python -m pipelines.bench_object_store --cache [--n 64]
[--src 240x320] [--resolution 256] [--batch 16] [--workers 2] [--limit-fraction 0.5] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import statistics
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np


@contextmanager
def s3_server_env() -> Iterator[Any]:
    """A local S3 server (bucket ``bench``) whose AWS_* environment holds inside the block, restored after."""
    from tests.s3server import S3Server

    with S3Server(bucket="bench") as server, server.environment():
        yield server


def _obstore_reader(endpoint: str, bucket: str):
    from obstore import get_range
    from obstore.store import S3Store

    store = S3Store(bucket, endpoint=endpoint, client_options={"allow_http": True})
    return lambda key, start, n: bytes(get_range(store, key, start=start, length=n))


def _s3fs_reader(endpoint: str, bucket: str):
    import s3fs

    fs = s3fs.S3FileSystem(endpoint_url=endpoint, skip_instance_cache=True)
    return lambda key, start, n: fs.cat_file(f"{bucket}/{key}", start=start, end=start + n)


CLIENTS = {"obstore": _obstore_reader, "s3fs": _s3fs_reader}


def measure(client: str, endpoint: str, bucket: str, key: str, obj_size: int, n: int, size: int) -> dict:
    read = CLIENTS[client](endpoint, bucket)
    rng = np.random.default_rng(0)
    starts = rng.integers(0, obj_size - size, n).tolist()
    read(key, 0, size)  # connect
    lat = []
    for s in starts[: n // 2]:
        t = time.perf_counter()
        data = read(key, s, size)
        lat.append(time.perf_counter() - t)
        assert len(data) == size
    t = time.perf_counter()
    with ThreadPoolExecutor(8) as pool:
        total = sum(len(b) for b in pool.map(lambda s: read(key, s, size), starts))
    dt = time.perf_counter() - t
    return {"latency_ms": 1e3 * statistics.median(lat), "req_s": n / dt, "MB_s": total / dt / 1e6}


def _child(q, *args) -> None:
    try:
        q.put(measure(*args))
    except Exception as exc:  # noqa: BLE001 - reported by the parent
        q.put({"error": f"{type(exc).__name__}: {exc}"})


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size-kb", type=int, default=200, help="bytes per ranged GET (a compressed 512 array)")
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--child-timeout", type=float, default=30.0)
    args = ap.parse_args(argv)

    from tests.s3server import S3Server

    with S3Server(bucket="bench") as server:
        os.environ.update(server.env())
        obj_size = 16 * 2**20
        server.client().put_object(Bucket="bench", Key="blob", Body=os.urandom(obj_size))
        size = args.size_kb * 1024
        print(f"ranged GETs of {args.size_kb} KiB from a {obj_size >> 20} MiB object, moto on 127.0.0.1")
        print(f"{'client':<8} {'process':<12} {'median ms':>10} {'req/s (8 thr)':>14} {'MB/s':>8}")
        results = {}
        ctx = mp.get_context("fork")
        for client in CLIENTS:
            for where in ("main", "forked child"):
                a = (client, server.endpoint, "bench", "blob", obj_size, args.requests, size)
                if where == "main":
                    r = measure(*a)
                else:
                    q = ctx.Queue()
                    p = ctx.Process(target=_child, args=(q, *a))
                    p.start()
                    try:
                        r = q.get(timeout=args.child_timeout)
                    except queue.Empty:
                        r = {"error": f"no answer in {args.child_timeout:.0f} s (hung after fork)"}
                        p.kill()
                    p.join()
                results[(client, where)] = r
                if "error" in r:
                    print(f"{client:<8} {where:<12} ERROR {r['error']}")
                else:
                    print(
                        f"{client:<8} {where:<12} {r['latency_ms']:>10.2f} {r['req_s']:>14.0f} {r['MB_s']:>8.0f}"
                    )
        for where in ("main", "forked child"):
            a, b = results[("obstore", where)], results[("s3fs", where)]
            if "error" not in a and "error" not in b:
                print(
                    f"obstore / s3fs ({where}): latency {a['latency_ms'] / b['latency_ms']:.2f}x, "
                    f"throughput {a['req_s'] / b['req_s']:.2f}x"
                )


# --- the loader from the S3 server against local disk (``bench_loader --source s3``) ----------------------


def loader_s3_vs_local(
    datasets: dict[int, Any], samples: int, batch: int, repeats: int, workers: int, prefetch: int = 2
) -> list[dict]:
    """Loader samples/s (full augmentation, wall time of the consumer) from local disk and from the local S3
    server (the same shards uploaded), side by side: without read-ahead and with ``prefetch`` batches.

    ``datasets``: resolution -> a converted dataset directory. Starts and stops the server itself."""
    from datakit import PointMapStream, open_store, publish_shard

    out: list[dict] = []
    with s3_server_env():
        for size, ds in datasets.items():
            url = f"s3://bench/{ds.name}"
            publish_shard(open_store(url), ds, "")
            preset = "stage1" if size <= 256 else "stage2"
            w = max(1, workers)
            steps = max(1, samples // batch) * w

            def run(src: str, p: int, size: int = size, preset: str = preset, steps: int = steps) -> float:
                stream = PointMapStream(src, size, augment=preset, batch_size=batch, steps=steps, prefetch=p)
                t = time.perf_counter()
                for _ in stream.loader(num_workers=workers):
                    pass
                return time.perf_counter() - t

            n = steps * batch
            cases = [("local disk", str(ds), 0), ("S3, no read-ahead", url, 0)]
            cases.append((f"S3, read-ahead {prefetch} batches", url, prefetch))
            cases.append((f"local disk, read-ahead {prefetch}", str(ds), prefetch))
            best = {}
            for label, src, p in cases:
                run(src, p)  # warm-up (page cache, server)
                best[label] = min(run(src, p) for _ in range(repeats))
            local = best["local disk"]
            for label, _, _ in cases:
                out.append(
                    {
                        "resolution": size,
                        "mode": label,
                        "samples_per_s": n / best[label],
                        "x_local": local / best[label],
                    }
                )
    return out


def print_s3_vs_local(results: list[dict], workers: int, batch: int) -> None:
    print(
        f"\nloader from the local S3 server (moto on 127.0.0.1, started here) against local disk, same run; "
        f"full augmentation, DataLoader x{workers}, batch {batch}, wall time, best pass"
    )
    head = f"{'S':>4}  {'source':<30} {'samples/s':>10} {'x local':>8}"
    print(head)
    print("-" * len(head))
    for r in results:
        print(f"{r['resolution']:>4}  {r['mode']:<30} {r['samples_per_s']:>10.1f} {r['x_local']:>8.2f}")


# --- the node-local shard cache: epoch 1 and epoch 2 from the S3 server against local disk (``--cache``) ------


def cache_epochs(
    ds: Any, resolution: int, batch: int, workers: int, limit_fraction: float, cache_root: Any
) -> list[dict]:
    """Samples/s of training epochs 1 and 2 (full augmentation, ``workers`` DataLoader workers, one loader
    for both, as the trainer streams them) from local disk, from the local S3 server without a cache, with an unbounded node-local cache
    and with one limited to ``limit_fraction`` of the shard bytes; and the bytes each epoch fetched into
    the cache (its ledger: every process's whole-object fetches). ``ds``: a converted dataset directory."""
    from pathlib import Path

    from datakit import PointMapStream, open_store, publish_shard
    from datakit.store.cache import NodeCache

    ds, cache_root = Path(ds), Path(cache_root)
    shard_bytes = sum(p.stat().st_size for p in (ds / "shards").rglob("*") if p.is_file())
    preset = "stage1" if resolution <= 256 else "stage2"
    out: list[dict] = []
    with s3_server_env():
        url = f"s3://bench/{ds.name}"
        publish_shard(open_store(url), ds, "")

        def two_epochs(src: str, node: Any, **kw: Any) -> list[tuple[float, int]]:
            """Epochs 1 and 2 through ONE loader, as the trainer streams them: (samples/s, bytes fetched) each.
            Epoch 1 counts from the loader's start (its workers' start-up included); epoch 2 from the arrival of
            its first batch, so the workers' read-ahead into it (a batch or two) is counted in epoch 1."""
            probe = PointMapStream(src, resolution, augment=preset, batch_size=batch, **kw)
            spe = probe.steps_per_epoch
            stream = PointMapStream(src, resolution, augment=preset, batch_size=batch, steps=2 * spe, **kw)
            fetched = (lambda: node.usage().fetched_bytes) if node is not None else (lambda: 0)
            f0, n = fetched(), [0, 0]
            t0 = time.perf_counter()
            t1 = f1 = None
            for b in stream.loader(num_workers=workers):
                if int(b["step"]) >= spe and t1 is None:
                    t1, f1 = time.perf_counter(), fetched()
                    continue  # the first epoch-2 batch only starts epoch 2's clock
                n[0 if t1 is None else 1] += len(b["id"])
            t2 = time.perf_counter()
            assert t1 is not None and f1 is not None, "the stream ended inside epoch 1"
            return [(n[0] / (t1 - t0), f1 - f0), (n[1] / (t2 - t1), fetched() - f1)]

        two_epochs(str(ds), None)  # warm-up: the page cache holds the local shards, as it will the cache's
        limit = max(1, int(shard_bytes * limit_fraction))
        cases: list[tuple[str, str, dict]] = [
            ("local disk", str(ds), {}),
            ("S3, no cache", url, {}),
            ("S3 + cache", url, {"cache_dir": cache_root / "unbounded"}),
            (
                f"S3 + cache, limit {limit_fraction:g}x data",
                url,
                {"cache_dir": cache_root / "limited", "cache_limit": limit},
            ),
        ]
        local: list[float] = []
        for label, src, kw in cases:
            node = NodeCache(kw["cache_dir"]) if "cache_dir" in kw else None
            for e, (rate, nbytes) in enumerate(two_epochs(src, node, **kw)):
                if label == "local disk":
                    local.append(rate)
                row = {"mode": label, "epoch": e + 1, "samples_per_s": rate, "x_local": rate / local[e]}
                if node is not None:
                    row.update(fetched_bytes=nbytes, cached_bytes=node.usage().used)
                out.append({**row, "resolution": resolution, "shard_bytes": shard_bytes})
    return out


def print_cache_epochs(results: list[dict], workers: int, batch: int) -> None:
    r0 = results[0]
    print(
        f"\nnode-local shard cache: S={r0['resolution']}, {r0['shard_bytes'] / 1e6:.1f} MB of shards on the local "
        f"S3 server (moto on 127.0.0.1, started here); full augmentation, DataLoader x{workers}, batch {batch}, "
        "one loader for both epochs (as the trainer streams them), wall time"
    )
    head = (
        f"{'source':<32} {'epoch':>5} {'samples/s':>10} {'x local':>8} {'MB fetched':>11} {'MB cached':>10}"
    )
    print(head)
    print("-" * len(head))
    for r in results:
        fetched = f"{r['fetched_bytes'] / 1e6:>11.2f}" if "fetched_bytes" in r else f"{'-':>11}"
        cached = f"{r['cached_bytes'] / 1e6:>10.2f}" if "cached_bytes" in r else f"{'-':>10}"
        print(
            f"{r['mode']:<32} {r['epoch']:>5} {r['samples_per_s']:>10.1f} {r['x_local']:>8.2f} {fetched} {cached}"
        )


def cache_main(argv: list[str]) -> None:
    """``python -m pipelines.bench_object_store --cache [--n 64] [--src 240x320] [--resolution 256] ...``"""
    import dataclasses
    import json
    import tempfile
    from pathlib import Path

    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw
    from pipelines.bench_loader import _parse_hw

    ap = argparse.ArgumentParser(description="the node-local shard cache: epoch 1 and 2 against local disk")
    ap.add_argument("--cache", action="store_true")
    ap.add_argument("--out", default=None, help="where the procedural shards go (default: a temporary dir)")
    ap.add_argument("--n", type=int, default=64, help="procedural scenes (one epoch)")
    ap.add_argument("--src", default="240x320", help="source HxW")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--limit-fraction", type=float, default=0.5, help="the limited cache's size / the shards'"
    )
    ap.add_argument(
        "--shard-size", type=int, default=8, help="samples per shard (a shard file is a cache entry)"
    )
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out, hw = Path(args.out) if args.out else Path(tmp), _parse_hw(args.src)
        ds = out / f"procedural_{hw[0]}x{hw[1]}_n{args.n}_s{args.shard_size}"
        if not (ds / "manifest.parquet").exists():
            raw = out / f"raw_{hw[0]}x{hw[1]}_n{args.n}"
            write_raw(
                raw,
                SynthConfig(n=args.n, size=hw, seed=0, workers=min(4, os.cpu_count() or 1)),
                progress=False,
            )
            cfg = ConvertConfig(source="procedural", src=raw, out=ds, use_ray=False, progress=False)
            convert(dataclasses.replace(cfg, shard_size=args.shard_size))
        results = cache_epochs(
            ds, args.resolution, args.batch, args.workers, args.limit_fraction, Path(tmp) / "cache"
        )
    print_cache_epochs(results, args.workers, args.batch)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    import sys

    cache_main(sys.argv[1:]) if "--cache" in sys.argv[1:] else main()
