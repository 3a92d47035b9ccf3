"""One checkpoint save of PointDiT's full train state on 2 gloo ranks under FSDP: the file format against DCP.

For each mode a fresh pair of processes (so one mode's freed memory cannot hide the next one's peak) builds
the trainer's state exactly as ``pointdit.train.trainer.build_state`` does (the model under ``fully_shard``,
AdamW with both moments filled by one step, two fp32 EMAs), then saves it once through the trainer's own
code:

* ``file``: ``TrainState.save``: every tensor gathered to rank 0's CPU, one ``torch.save`` there;
* ``dcp``: ``DcpCheckpointer.save``: each rank writes its own shards (``torch.distributed.checkpoint``);
* ``dcp-async``: the same with ``dcp.async_save``: ``blocked_s`` is how long the training loop waits (the
  state is staged to CPU memory), ``total_s`` until the files and the metadata are written.

It reports, per mode, the wall time of the save and rank 0's peak resident memory above what it held before
the save (sampled every 2 ms from /proc), and rank 1's. The model is PointDiT-B (what matters is its parameter
count; the linear image embedding stands in for DINOv3, whose frozen weights are in no checkpoint) at a tiny
resolution (the state does not depend on it).

    python -m pipelines.bench_checkpoint [--model B] [--resolution 32] [--out DIR] [--modes file dcp dcp-async]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import torch

MODES = ("file", "dcp", "dcp-async")


class _Position:
    """The stream's place in a checkpoint (a few ints); the benchmark reads no data."""

    def state_dict(self, step: int | None = None) -> dict[str, Any]:
        return {"step": int(step or 0), "batch_size": 1, "world_size": 2}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        pass


class PeakRss:
    """Peak resident set size of this process while the block runs, sampled from /proc/self/statm."""

    def __init__(self, every_s: float = 0.002) -> None:
        self.every_s, self.peak, self.base = every_s, 0, 0
        self._stop = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE")

    def rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self._page

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss())
            time.sleep(self.every_s)

    def __enter__(self) -> PeakRss:
        self.base = self.peak = self.rss()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss())


def _build_state(model_name: str, resolution: int):
    from pointdit.model.configs import get_config
    from pointdit.model.flow import FlowConfig
    from pointdit.model.network import build_model
    from pointdit.train.distributed import DistInfo, wrap_model
    from pointdit.train.ema import EMA
    from pointdit.train.state import ModelPart, OptimizerPart, TrainState
    from pointdit.train.trainer import FlowLoss, build_optimizer

    rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
    info = DistInfo(rank=rank, world_size=world)
    model = build_model(get_config(model_name, resolution=resolution, encoder="linear"))
    loss = FlowLoss(model, FlowConfig())
    wrap_model(loss, info, "fsdp")
    named = model.trainable_named_parameters()
    params = [p for _, p in named]
    opt = build_optimizer(params, (0.9, 0.95), 0.0, lr=1e-4)
    for p in params:
        p.grad = torch.full_like(p, 1e-3)
    opt.step()  # both Adam moments exist, as in a checkpoint of a running job
    opt.zero_grad(set_to_none=True)
    state = TrainState(
        model=ModelPart(model, loss, FlowLoss.PREFIX),
        optimizer=OptimizerPart(opt, loss, tuple(FlowLoss.PREFIX + n for n, _ in named)),
        ema1=EMA(named, 0.9999),
        ema2=EMA(named, 0.9996),
        stream=_Position(),
        params=params,
        info=info,
        meta={"config": {}, "model_config": model.config.to_dict()},
        step=1,
    )
    trainable = sum(p.numel() for p in model.trainable_parameters())
    return state, info, trainable


def _worker(rank: int, port: int, mode: str, model_name: str, resolution: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2")
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=2)
    state, info, trainable = _build_state(model_name, resolution)
    run = Path(out) / mode
    from pointdit.train.dcp import DcpCheckpointer

    saver = None
    if mode != "file":
        saver = DcpCheckpointer(state, str(run / "checkpoints"), keep=0, use_async=mode == "dcp-async")
    torch.distributed.barrier()
    result: dict[str, Any] = {"mode": mode, "rank": rank, "trainable": trainable}
    with PeakRss() as mem:
        start = time.perf_counter()
        if saver is None:
            state.save(run, keep=0)
        else:
            saver.save()
            result["blocked_s"] = time.perf_counter() - start
            saver.close()  # awaits the asynchronous write
        result["total_s"] = time.perf_counter() - start
    result["peak_rss_delta_gb"] = (mem.peak - mem.base) / 1e9
    result["rss_before_gb"] = mem.base / 1e9
    files = {f.stat().st_ino: f.stat().st_size for f in run.rglob("*") if f.is_file()}  # last.pt: a link
    result["bytes_written_gb"] = sum(files.values()) / 1e9
    Path(out, f"{mode}-rank{rank}.json").write_text(json.dumps(result))
    torch.distributed.destroy_process_group()


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(model_name: str, resolution: int, out: Path, modes: tuple[str, ...]) -> list[dict[str, Any]]:
    import torch.multiprocessing as mp

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for mode in modes:
        mp.spawn(_worker, args=(_port(), mode, model_name, resolution, str(out)), nprocs=2, join=True)
        r0, r1 = (json.loads((out / f"{mode}-rank{r}.json").read_text()) for r in (0, 1))
        rows.append(
            {**r0, "rank1_peak_rss_delta_gb": r1["peak_rss_delta_gb"], "rank1_total_s": r1["total_s"]}
        )
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        f"PointDiT model: {rows[0]['trainable'] / 1e6:.1f} M trainable parameters, 2 gloo ranks, FSDP",
        "| mode | save wall s (rank 0) | loop blocked s | rank-0 peak RSS +GB | rank-1 peak RSS +GB | written GB |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        blocked = r.get("blocked_s", r["total_s"])
        lines.append(
            f"| {r['mode']} | {r['total_s']:.2f} | {blocked:.2f} | {r['peak_rss_delta_gb']:.2f} | "
            f"{r['rank1_peak_rss_delta_gb']:.2f} | {r['bytes_written_gb']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="B", help="B, L, H or tiny (pointdit.model.configs)")
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--out", default=None, help="where the checkpoints go (default: a temporary folder)")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-ckpt-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        rows = run(args.model, args.resolution, out, tuple(args.modes))
        print(table(rows))
        (out / "bench_checkpoint.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
