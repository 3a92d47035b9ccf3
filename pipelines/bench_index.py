"""The row index at the paper's size: what a rank and each DataLoader worker pay to hold a mixture's index.

Builds a mixture parquet of the paper's stage-2 shape (Table 5: 6,217,678 rows over 11 datasets, ids like
``tartanground/scene_01234/frame_0001234/left``, 32 samples a shard, roots on ``s3://``), or ``--rows N``
spread over the same datasets in the same proportions. The manifests are written in
``datakit.format.manifest``'s schema and joined by ``datakit.load.mixture.build_mixture`` (what ``datakit mix``
runs), then the roots are pointed at ``s3://`` (nothing is read from there: the index is all this measures).

Each figure comes from a FRESH interpreter (``--probe``), so one measurement's allocations never inflate the
next: the baseline (the stream's imports, no index), ``load_rows`` (time, VmRSS, VmHWM; and VmRSS after
dropping the index and loading it again: memory the allocator kept), ``PointMapStream`` (time, VmRSS, VmHWM,
then the index work of one batch: position -> row, location, id, dataset, size), and a DataLoader worker,
forked and spawned (time to its first batch; its RSS and its private memory, USS = Private_Clean +
Private_Dirty of /proc/self/smaps_rollup), each against the same worker over a 1,000-row mixture, so "adds"
is what the index costs a worker and not what torch costs. ``digest`` hashes the rows, ids and locations of
the first batches: equal digests before and after a change to the index mean the same rows at the same
positions.

    python -m pipelines.bench_index [--rows N] [--out DIR] [--batches 200] [--batch-size 32] [--json FILE]
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from datakit import PointMapStream

# the paper's Table 5 (manifests/stage2.yaml): name -> (samples, height, width, cameras)
STAGE2: dict[str, tuple[int, int, int, tuple[str, ...]]] = {
    "hypersim": (70_647, 768, 1024, ("cam_00",)),
    "vkitti2": (42_520, 375, 1242, ("Camera_0", "Camera_1")),
    "urbansyn": (7_539, 1024, 2048, ("rgb",)),
    "synscapes": (25_000, 720, 1440, ("rgb",)),
    "tartanair": (306_637, 480, 640, ("left", "right")),
    "omniworld_game": (1_024_252, 720, 1280, ("rgb",)),
    "eden": (368_663, 480, 640, ("L", "R")),
    "irs": (39_342, 540, 960, ("l",)),
    "dynamic_replica": (150_900, 720, 1280, ("left", "right")),
    "mvs_synth": (12_000, 1080, 1920, ("rgb",)),
    "tartanground": (4_170_178, 640, 640, ("left", "right")),
}
PAPER_ROWS = sum(v[0] for v in STAGE2.values())  # 6,217,678
SHARD_SIZE = 32
FRAMES_PER_SCENE = 1000
BUCKET = "s3://pointdit-data/stage2"
TINY_ROWS = 1000
BLOCK_NAME = "memfd:datakit-row-index"  # the shared index block's mapping (datakit.load.row_index)


def counts_for(rows: int | None) -> dict[str, int]:
    """Per dataset sample counts: the paper's, or ``rows`` split in the paper's proportions (each at least 1)."""
    if rows is None:
        return {k: v[0] for k, v in STAGE2.items()}
    if rows < len(STAGE2):
        raise ValueError(f"--rows={rows}: expected at least {len(STAGE2)} (one row per dataset)")
    share = {k: max(1, round(rows * v[0] / PAPER_ROWS)) for k, v in STAGE2.items()}
    share["tartanground"] += rows - sum(share.values())  # the largest absorbs the rounding
    return share


def _padded(prefix: str, values: np.ndarray, width: int):
    import pyarrow as pa
    import pyarrow.compute as pc

    digits = pc.utf8_lpad(pc.cast(pa.array(values), pa.string()), width, "0")
    return pc.binary_join_element_wise(prefix, digits, "")


def manifest_table(name: str, n: int):
    """``n`` manifest rows of dataset ``name`` in ``MANIFEST_SCHEMA``: scenes of 1,000 frames per camera,
    shards of 32 samples in discovery order (as ``datakit convert`` writes them)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from datakit.format.manifest import MANIFEST_SCHEMA

    _, h, w, cams = STAGE2[name]
    k = np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(len(name))
    cam = pa.array(np.asarray(cams, dtype=object)[k % len(cams)], pa.string())
    frame = _padded("frame_", (k // len(cams)) % FRAMES_PER_SCENE, 7)
    scene = _padded("scene_", k // (len(cams) * FRAMES_PER_SCENE), 5)
    dataset = pa.repeat(pa.scalar(name), n)
    # statistics on 16 levels: a parquet of about the size a real one compresses to (random floats would not)
    f32 = lambda lo, hi: pa.array((lo + (hi - lo) * rng.integers(0, 16, n) / 16).astype(np.float32))  # noqa: E731
    cols = {
        "id": pc.binary_join_element_wise(dataset, scene, frame, cam, "/"),
        "dataset": dataset,
        "scene": scene,
        "frame": frame,
        "camera": cam,
        "shard": pc.binary_join_element_wise(_padded("shards/shard_", k // SHARD_SIZE, 5), ".zarr", ""),
        "group": pa.repeat(pa.scalar(f"r{h}x{w}"), n),
        "index": pa.array((k % SHARD_SIZE).astype(np.int32)),
        "height": pa.repeat(pa.scalar(h, pa.int32()), n),
        "width": pa.repeat(pa.scalar(w, pa.int32()), n),
        "fx": pa.repeat(pa.scalar(0.8 * w), n),
        "fy": pa.repeat(pa.scalar(0.8 * w), n),
        "cx": pa.repeat(pa.scalar(w / 2.0), n),
        "cy": pa.repeat(pa.scalar(h / 2.0), n),
        "valid_frac": f32(0.5, 1.0),
        "sky_frac": f32(0.0, 0.3),
        "depth_min": f32(0.1, 1.0),
        "depth_p01": f32(1.0, 2.0),
        "depth_p50": f32(2.0, 10.0),
        "depth_p99": f32(10.0, 80.0),
        "depth_max": f32(80.0, 100.0),
        "points_dtype": pa.repeat(pa.scalar("float16"), n),
        "source": pc.binary_join_element_wise(scene, "/", frame, "_", cam, ".png", ""),
        "meta_json": pa.repeat(pa.scalar("{}"), n),
    }
    return pa.Table.from_arrays(
        [pa.array(cols[f.name]).cast(f.type) for f in MANIFEST_SCHEMA], schema=MANIFEST_SCHEMA
    )


def build_index_mixture(out: Path, rows: int | None) -> Path:
    """The stage-2 mixture parquet (``rows``: None for the paper's counts) at ``out/stage2-<rows>.parquet``."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from datakit.format.manifest import MANIFEST_FILE, read_table_at, write_table_at
    from datakit.load.mixture import build_mixture, load_spec

    counts = counts_for(rows)
    total = sum(counts.values())
    path = out / f"stage2-{total}.parquet"
    if path.exists():
        return path
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        for name, n in counts.items():
            (Path(tmp) / name).mkdir()
            write_table_at(Path(tmp) / name / MANIFEST_FILE, manifest_table(name, n))
        spec = Path(__file__).resolve().parent.parent / "manifests" / "stage2.yaml"
        local = build_mixture(load_spec(spec), tmp, Path(tmp) / "mix.parquet")
        table = read_table_at(local)
        # the roots as a cluster has them: one s3:// prefix per dataset (build_mixture wrote the local ones)
        prefix = str(Path(tmp).resolve())
        roots = pc.replace_substring(table.column("root"), prefix, BUCKET)
        table = table.set_column(table.schema.get_field_index("root"), pa.field("root", pa.string()), roots)
        write_table_at(path, table)
    return path


# --- probes (each run in a fresh interpreter) -------------------------------------------------------------------


def memory() -> dict[str, float]:
    """This process's memory in MB: VmRSS, VmHWM (peak), RssAnon, RssShmem; ``own``: its private pages outside
    the shared index block (USS less the block's mappings: what the process adds to the machine), ``block``:
    the pages of the block it has mapped (shared with every process that maps them)."""
    out: dict[str, float] = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile", "RssShmem"):
            out[key] = int(rest.split()[0]) / 1024
    own = block = 0
    in_block = False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split(maxsplit=1)[0]
        if "-" in head and not head.endswith(":"):  # a mapping's first line: address range ... path
            in_block = BLOCK_NAME in line
        elif head in ("Private_Clean:", "Private_Dirty:") and not in_block:
            own += int(line.split()[1])
        elif head == "Rss:" and in_block:
            block += int(line.split()[1])
    out["own"], out["block"] = own / 1024, block / 1024
    return {k: round(v, 1) for k, v in out.items()}


def batch_lookups(stream: Any, step: int) -> tuple[float, str]:
    """The index work of per-rank batch ``step`` (everything but reading shards): (seconds, digest)."""
    t0 = time.perf_counter()
    start, n = stream.batch_positions(step)
    rows = stream.sequence().rows_at(start, n)
    items = []
    for row in rows.tolist():
        rows_ = stream.rows
        items.append(
            (
                row,
                rows_.sample_id(row),
                rows_.location(row),
                rows_.comps[rows_.comp_code[row]],
                int(rows_.height[row]),
                int(rows_.width[row]),
            )
        )
    dt = time.perf_counter() - t0
    return dt, hashlib.sha1(repr(items).encode()).hexdigest()


class IndexOnlyStream(PointMapStream):
    """A stream whose batches are the index work of a batch and the worker's memory (no shard reads)."""

    def make_batch(self, step: int, worker: int = 0) -> dict[str, Any]:
        dt, digest = batch_lookups(self, step)
        mem = memory() if step in (0, (self.steps or 1) - 1) else {}
        return {"step": step, "lookup_s": dt, "digest": digest, "mem": mem, "pid": os.getpid()}


def probe(kind: str, mixture: str, batches: int, batch_size: int) -> dict[str, Any]:
    before = memory()
    out: dict[str, Any] = {"probe": kind, "before": before}
    if kind == "baseline":
        return out
    from datakit.load.row_index import load_rows

    if kind == "load_rows":
        t0 = time.perf_counter()
        rows = load_rows(mixture)
        out["seconds"] = time.perf_counter() - t0
        out["after"] = memory()
        out["rows"], out["block_mb"] = len(rows), getattr(rows, "nbytes", 0) / 2**20
        del rows
        gc.collect()
        load_rows(mixture)
        out["after_second_load"] = memory()
        return out
    if kind == "stream":
        t0 = time.perf_counter()
        stream = IndexOnlyStream(mixture, resolution=512, batch_size=batch_size)
        out["seconds"] = time.perf_counter() - t0
        out["after"] = memory()
        out["block_mb"] = getattr(stream.rows, "nbytes", 0) / 2**20
        times, digest = [], hashlib.sha1()
        for s in range(batches):
            dt, d = batch_lookups(stream, s)
            times.append(dt)
            digest.update(d.encode())
        out["lookup_ms_per_batch"] = 1e3 * float(np.median(times))
        out["batch_size"] = batch_size
        out["digest"] = digest.hexdigest()[:16]
        out["after_lookups"] = memory()
        return out
    if kind in ("worker-fork", "worker-spawn"):
        from torch.utils.data import DataLoader

        stream = IndexOnlyStream(mixture, resolution=512, batch_size=batch_size, steps=batches)
        out["parent_after_stream"] = memory()
        ctx = kind.split("-")[1]
        t0 = time.perf_counter()
        got, digest = [], hashlib.sha1()
        for b in DataLoader(stream, batch_size=None, num_workers=1, multiprocessing_context=ctx):
            if not got:
                out["first_batch_s"] = time.perf_counter() - t0
            digest.update(b["digest"].encode())
            got.append(b)
        out["worker_first"], out["worker_last"] = got[0]["mem"], got[-1]["mem"]
        out["lookup_ms_per_batch"] = 1e3 * float(np.median([float(b["lookup_s"]) for b in got]))
        out["digest"] = digest.hexdigest()[:16]
        return out
    raise ValueError(f"--probe={kind}: expected baseline, load_rows, stream, worker-fork or worker-spawn")


def run_probe(kind: str, mixture: Path, batches: int, batch_size: int) -> dict[str, Any]:
    """One probe in a fresh interpreter; its JSON is the last line it prints (bounded: 600 s)."""
    cmd = [sys.executable, "-m", "pipelines.bench_index", "--probe", kind, "--mixture", str(mixture)]
    cmd += ["--batches", str(batches), "--batch-size", str(batch_size)]
    root = Path(__file__).resolve().parent.parent
    res = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    if res.returncode != 0:
        raise RuntimeError(f"probe {kind} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def rank_mb(probe_out: dict[str, Any], key: str = "after") -> float:
    """A rank's resident memory including the whole index block (pages it has not mapped yet are resident
    all the same: they were written): VmRSS - block pages mapped + block size."""
    mem = probe_out[key]
    return mem["VmRSS"] - mem["block"] + probe_out.get("block_mb", 0.0)


def report(big: dict[str, dict], tiny: dict[str, dict], rows: int, size_mb: float) -> list[str]:
    """The figures as lines: the rank's cost and each worker's, against the baseline and the tiny mixture."""
    base = big["baseline"]["before"]["VmRSS"]
    ld, st = big["load_rows"], big["stream"]
    lines = [
        f"mixture: {rows:,} rows, {size_mb:.1f} MB parquet; a process with the stream's imports (torch, "
        f"datakit.load.stream): VmRSS {base:.0f} MB",
        f"load_rows:      {ld['seconds']:.2f} s; resident {rank_mb(ld):.0f} MB (+{rank_mb(ld) - base:.0f}; "
        f"shared index block {ld['block_mb']:.0f} MB of it), VmHWM {ld['after']['VmHWM']:.0f} MB; "
        f"dropped and loaded again: {rank_mb(ld, 'after_second_load'):.0f} MB",
        f"PointMapStream: {st['seconds']:.2f} s; resident {rank_mb(st):.0f} MB (+{rank_mb(st) - base:.0f}), "
        f"VmHWM {st['after']['VmHWM']:.0f} MB; index work per batch of {st['batch_size']} "
        f"{st['lookup_ms_per_batch']:.3f} ms; digest {st['digest']}",
    ]
    for kind in ("worker-fork", "worker-spawn"):
        w, t = big[kind], tiny[kind]
        wl, tl = w["worker_last"], t["worker_last"]
        lines.append(
            f"{kind + ':':<14}  first batch {w['first_batch_s']:.2f} s ({t['first_batch_s']:.2f} s over "
            f"{TINY_ROWS:,} rows); worker's own memory {wl['own']:.0f} MB ({tl['own']:.0f} over {TINY_ROWS:,} "
            f"rows): adds {wl['own'] - tl['own']:+.0f} MB; VmRSS {wl['VmRSS']:.0f} MB ({tl['VmRSS']:.0f}), of it "
            f"{wl['block']:.0f} MB shared index pages; per batch {w['lookup_ms_per_batch']:.3f} ms; "
            f"digest {w['digest']}"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=None, help="total rows (default: the paper's 6,217,678)")
    ap.add_argument(
        "--out", type=Path, default=None, help="where the mixtures are kept (default: a temp dir)"
    )
    ap.add_argument("--batches", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--json", type=Path, default=None, help="also write every probe's figures here")
    ap.add_argument("--probe", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mixture", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.probe:
        print(json.dumps(probe(a.probe, a.mixture, a.batches, a.batch_size)))
        return 0
    for name, value in (("--batches", a.batches), ("--batch-size", a.batch_size)):
        if value <= 0:
            print(f"bench_index: {name}={value}: expected a positive integer", file=sys.stderr)
            return 2
    if a.rows is not None and a.rows < len(STAGE2):
        print(f"bench_index: --rows={a.rows}: expected at least {len(STAGE2)}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        mix, tiny_mix = build_index_mixture(out, a.rows), build_index_mixture(out, TINY_ROWS)
        n = sum(counts_for(a.rows).values())
        print(f"mixtures built in {time.perf_counter() - t0:.1f} s: {mix}", flush=True)
        big = {
            k: run_probe(k, mix, a.batches, a.batch_size)
            for k in ("baseline", "load_rows", "stream", "worker-fork", "worker-spawn")
        }
        tiny = {k: run_probe(k, tiny_mix, a.batches, a.batch_size) for k in ("worker-fork", "worker-spawn")}
        for line in report(big, tiny, n, mix.stat().st_size / 1e6):
            print(line)
        if a.json:
            a.json.write_text(json.dumps({"rows": n, "probes": big, "tiny": tiny}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
