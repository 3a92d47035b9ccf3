"""Benchmark evaluation: shorter side to S, centre crop, predict, align (MoGe), score, tabulate (paper Tables 7-9).

For every benchmark of the eval spec and every (init, steps, seed) setting, each sample is predicted from
the same network, aligned to the ground truth (``pointdit.alignment``) and scored (``pointdit.metrics``) at
full working resolution on every GT-valid pixel (``evaluate_sample``: points with scale + xyz shift, depth = z
of the prediction with its own scale + shift). BF1 is computed on the benchmarks that support it (HAMMER,
iBims-1, Booster).
The prediction's sky filter (norm > 2.9) is not applied: like MoGe's, the protocol scores every GT-valid pixel
(``max_norm`` turns the filter on and counts the pixels it drops).

Sampling uses the checkpoint's own flow settings (``loading.flow_config_from_state``). With ``init="noise"``
each sample's starting noise is drawn from a generator seeded by (seed, sample id), so a sample gets the
same noise whatever the batch size, the order or ``limit``; the Euler loop is ``flow.sample``'s, with that
noise passed in (``flow.sample(z0=...)``).

Outputs under ``cfg.out``:

* ``benchmarks/<name>.json``: every sample's scores under every setting, per-setting means, timings and a
  fingerprint of what determines them (checkpoint file, resolution, settings, limit, weights, the benchmark's
  manifest file). A rerun with the same fingerprint reuses the file; anything else recomputes that
  benchmark only. So an interrupted evaluation resumes at the first unfinished benchmark.
* ``report.md``: the paper's layout (the summary of Table 1; Tables 7-9: per-dataset Rel / delta1 for points
  and for depth, BF1 on HAMMER, iBims-1 and Booster, each with the sample-weighted Avg column; timings in ms
  per image per step count; sample counts), all metrics x 100.
* ``summary.json`` / ``summary.csv`` (one row per setting) and ``per_sample.csv``.
* ``<name>_best3_worst3.png``: the three best and three worst samples of each benchmark by Rel^p under the
  first setting (rows: RGB | GT z | aligned predicted z | error, each under a label).

Timing is the median over batches of (wall time of one batched sampler call) / (batch size), encoder
included, after one untimed warm-up call per step count and benchmark, with CUDA synchronised around it.
On CUDA the network runs under bf16 autocast (``precision="bf16"``, as in training); the metrics run in
float64 on the model's device.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointdit.batch import image_to_float
from pointdit.flow import FlowConfig, sample
from pointdit.loading import checkpoint_identity, flow_config_from_state, load_model_from_checkpoint
from pointdit.metrics import evaluate_sample

RESULT_VERSION = 2
METRIC_KEYS = ("rel_p", "delta1_p", "rel_d", "delta1_d")
ALL_METRICS = METRIC_KEYS + ("bf1",)
BF1_BENCHMARKS = ("hammer", "ibims1", "booster")
PAPER_ORDER = ("diode", "kitti", "nyuv2", "eth3d", "hammer", "ibims1", "booster")
DISPLAY_NAMES = {
    "diode": "DIODE",
    "kitti": "KITTI",
    "nyuv2": "NYUv2",
    "eth3d": "ETH3D",
    "hammer": "HAMMER",
    "ibims1": "iBims-1",
    "booster": "Booster",
}
MIN_VALID_PX = 16  # fewer GT-valid pixels than this after the crop: counted, not scored
BASELINE_LABEL = "baseline: fronto-parallel plane"
# Device types on which precision="bf16" autocasts the network (CPU bf16 matmuls are slow; tests add "cpu").
BF16_AUTOCAST_DEVICES: tuple[str, ...] = ("cuda",)


@dataclass
class EvalConfig:
    checkpoint: str
    mixture: str = "manifests/eval.yaml"  # eval spec YAML, mixture parquet, or one benchmark's manifest/dir
    root: str | None = None  # folder with one converted dataset per benchmark name (for a YAML spec)
    resolution: int = 512
    steps: tuple[int, ...] = (1,)
    init: str = "zeros"  # zeros | noise
    seeds: tuple[int, ...] = (0,)  # noise seeds (ignored for zeros)
    out: str = "report"
    limit: int | None = None  # first N samples per benchmark
    device: str = "auto"
    batch_size: int = 4
    use_ema: bool = True
    progress: bool = True
    encoder_weights: str | None = None
    baseline: bool = False  # also score the trivial fronto-parallel plane (see plane_baseline)
    bf1_everywhere: bool = False  # BF1 on every benchmark, not only HAMMER / iBims-1 / Booster
    precision: str = "bf16"  # bf16 autocast on CUDA | fp32; the CPU always runs fp32
    # None (default, MoGe's protocol): score every GT-valid pixel. A number: also drop the pixels whose predicted
    # normalised point has a norm above it (2.9 = predict's sky filter), counted per sample as "filtered_px".
    max_norm: float | None = None

    def validate(self) -> None:
        if self.init not in ("zeros", "noise"):
            raise ValueError(f"init must be 'zeros' or 'noise', got {self.init!r}")
        if not self.steps or any(int(k) < 1 for k in self.steps):
            raise ValueError(f"steps must be integers >= 1, got {self.steps}")
        if self.init == "noise" and not self.seeds:
            raise ValueError("init 'noise' needs at least one seed")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.precision not in ("bf16", "fp32"):
            raise ValueError(f"precision must be 'bf16' or 'fp32', got {self.precision!r}")
        if self.limit is not None and self.limit < 1:
            raise ValueError(f"limit must be >= 1 or None, got {self.limit}")
        if self.max_norm is not None and not self.max_norm > 0:
            raise ValueError(f"max_norm must be > 0 or None, got {self.max_norm}")

    def settings(self) -> list[Setting]:
        seeds = tuple(dict.fromkeys(int(s) for s in self.seeds)) if self.init == "noise" else (0,)
        out = [Setting(self.init, int(k), s) for k in dict.fromkeys(self.steps) for s in seeds]
        return out + ([Setting("plane", 0, 0)] if self.baseline else [])


@dataclass(frozen=True)
class Setting:
    init: str  # zeros | noise | plane (the baseline)
    steps: int
    seed: int

    @property
    def name(self) -> str:
        if self.init == "plane":
            return "baseline-plane"
        return f"{self.init}-{self.steps}step" + (f"-seed{self.seed}" if self.init == "noise" else "")

    @property
    def label(self) -> str:
        if self.init == "plane":
            return BASELINE_LABEL
        steps = f"{self.steps} step{'s' if self.steps > 1 else ''}"
        return f"noise seed {self.seed}, {steps}" if self.init == "noise" else f"{self.init}, {steps}"


@dataclass
class Benchmark:
    name: str
    manifest: Path
    bf1: bool
    component: str | None = None  # rows of this component only (a benchmark inside a mixture parquet)

    @property
    def display(self) -> str:
        return DISPLAY_NAMES.get(self.name, self.name)


# --------------------------------------------------------------------------------------------------------------
# Benchmarks and their samples
# --------------------------------------------------------------------------------------------------------------


def resolve_benchmarks(mixture: str, root: str | None) -> list[Benchmark]:
    """Benchmarks named by an eval spec (YAML, each resolved under ``root``), the components of a mixture
    parquet (``datakit mix``), or a single converted dataset (its manifest or output directory)."""
    p = Path(mixture)
    if p.suffix in (".yaml", ".yml"):
        from datakit import load_spec

        spec = load_spec(p)
        if root is None:
            raise ValueError(
                f"the eval spec {p} needs --root, the folder with one converted dataset per benchmark"
            )
        out, missing = [], []
        for entry in spec.datasets:
            manifest = Path(root) / entry.directory / "manifest.parquet"
            if not manifest.exists():
                missing.append(f"{entry.name}: no manifest at {manifest}")
            out.append(Benchmark(entry.name, manifest, entry.name in BF1_BENCHMARKS))
        if missing:
            raise FileNotFoundError(
                f"eval spec {p}: {len(missing)} of {len(out)} benchmarks are not converted under {root}:\n  "
                + "\n  ".join(missing)
                + f"\n(convert each with `datakit convert NAME --src RAW --out {Path(root)}/NAME`)"
            )
        return out
    manifest = p / "manifest.parquet" if p.is_dir() else p
    if not manifest.exists():
        raise FileNotFoundError(f"no manifest at {manifest}")
    import pyarrow.parquet as pq

    from datakit import manifest_metadata, read_parquet_schema

    schema = read_parquet_schema(manifest)  # names and describes a file that is not parquet
    lacking = sorted({"id", "shard", "group", "index", "height", "width", "dataset"} - set(schema.names))
    if lacking:
        raise ValueError(f"{manifest}: a parquet file but not a manifest or mixture (lacks columns {lacking})")
    if "component" in schema.names:  # a mixture: one benchmark per component, in order of appearance
        comps = pq.read_table(manifest, columns=["component"]).column("component").to_pylist()
        return [Benchmark(c, manifest, c in BF1_BENCHMARKS, component=c) for c in dict.fromkeys(comps)]
    name = manifest_metadata(manifest).get("dataset") or manifest.parent.name
    return [Benchmark(name, manifest, name in BF1_BENCHMARKS)]


def iter_benchmark(
    bench: Benchmark, limit: int | None = None, rows: set[int] | None = None
) -> Iterator[tuple[int, Any]]:
    """(row index in the manifest, Sample) for the benchmark's rows in manifest order (first ``limit``;
    only ``rows`` if given). Each shard store is opened once."""
    from datakit import ShardReader, read_manifest, sample_from_row

    table = read_manifest(bench.manifest)
    base = str(Path(bench.manifest).parent)
    readers: dict[str, ShardReader] = {}
    taken = 0
    for i, row in enumerate(table.to_pylist()):
        if bench.component is not None and row.get("component") != bench.component:
            continue
        if limit is not None and taken >= limit:
            return
        taken += 1
        if rows is not None and i not in rows:
            continue
        root = row.get("root") or base
        reader = readers.setdefault(root, ShardReader(root))
        yield i, sample_from_row(reader, row)


def benchmark_size(bench: Benchmark, limit: int | None = None) -> int:
    from datakit import read_manifest

    table = read_manifest(bench.manifest)
    n = table.num_rows
    if bench.component is not None:
        n = sum(1 for c in table.column("component").to_pylist() if c == bench.component)
    return n if limit is None else min(n, limit)


def eval_inputs(sample_obj, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image uint8 SxSx3, points SxSx3 float32, valid SxS): the loader's evaluation transform (shorter side
    to S, centre crop, nearest neighbour for points and masks, no randomness)."""
    from datakit import AugmentConfig, augment_sample, decode_mask, encode_mask

    mask = encode_mask(sample_obj.valid, sample_obj.sky)
    image, points, mask, _ = augment_sample(
        sample_obj.image, sample_obj.points, mask, resolution, AugmentConfig.none(), rng=None
    )
    valid, _sky = decode_mask(mask)
    return image, points.astype(np.float32), valid


def plane_baseline(gt_points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The trivial baseline: a fronto-parallel plane z = 1 seen through the true pixel rays (oracle focal).

    Aligned and scored like a prediction, it measures what the metrics give for knowing the camera but
    nothing of the scene; a model that does not beat it has learned no geometry. A scene that *is* a
    fronto-parallel plane scores perfectly (Rel 0)."""
    z = np.where(valid, gt_points[..., 2], 1.0)
    plane = gt_points / np.maximum(z, 1e-9)[..., None]
    return np.where(valid[..., None], plane, 0.0).astype(np.float32)


# --------------------------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------------------------


def sample_noise_for(sample_id: str, seed: int, size: int, noise_scale: float = 1.0) -> torch.Tensor:
    """(3, S, S) starting noise of one sample: a function of (seed, sample id) only (CPU generator)."""
    key = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(sample_id.encode("utf-8"))])
    gen = torch.Generator().manual_seed(int(key.generate_state(1, np.uint64)[0] & 0x7FFFFFFFFFFFFFFF))
    return noise_scale * torch.randn(3, size, size, generator=gen)


def sample_from(model, image: torch.Tensor, z0: torch.Tensor, steps: int, cfg: FlowConfig) -> torch.Tensor:
    """``flow.sample`` from a given start z0 (B, 3, H, W) (zeros = ``init="zeros"``)."""
    return sample(model, image, steps=steps, cfg=cfg, z0=z0)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _predict_batch(
    model,
    images: torch.Tensor,
    ids: list[str],
    setting: Setting,
    cfg: EvalConfig,
    flow_cfg: FlowConfig,
    device: torch.device,
) -> torch.Tensor:
    """(B, 3, S, S) float32 predictions of one setting for a batch of images in [0, 1]."""
    b, _, h, w = images.shape
    if setting.init == "noise":
        z0 = torch.stack([sample_noise_for(i, setting.seed, h, flow_cfg.noise_scale) for i in ids]).to(device)
    else:
        z0 = torch.zeros(b, 3, h, w, device=device)
    use_bf16 = device.type in BF16_AUTOCAST_DEVICES and cfg.precision == "bf16"
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_bf16):
        return sample_from(model, images, z0, setting.steps, flow_cfg).float()


# --------------------------------------------------------------------------------------------------------------
# One benchmark
# --------------------------------------------------------------------------------------------------------------


def evaluate_benchmark(
    model, bench: Benchmark, cfg: EvalConfig, device: torch.device, flow_cfg: FlowConfig | None = None
) -> dict[str, Any]:
    """Scores of every sample of one benchmark under every setting, per-setting means and timings."""
    from tqdm.auto import tqdm

    flow_cfg = flow_cfg or FlowConfig()
    settings = cfg.settings()
    per_sample: list[dict[str, Any]] = []
    times: dict[int, list[float]] = {s.steps: [] for s in settings if s.init != "plane"}
    warmed: set[int] = set()
    batch: list[tuple[int, str, np.ndarray, np.ndarray, np.ndarray]] = []
    bar = tqdm(
        total=benchmark_size(bench, cfg.limit),
        desc=f"eval {bench.name}",
        unit="img",
        disable=not cfg.progress,
    )

    def flush() -> None:
        if not batch:
            return
        ids = [b[1] for b in batch]
        images = image_to_float(
            torch.from_numpy(np.stack([b[2] for b in batch])).to(device).permute(0, 3, 1, 2)
        )
        preds: dict[str, torch.Tensor] = {}
        for s in settings:
            if s.init == "plane":
                preds[s.name] = torch.from_numpy(np.stack([plane_baseline(b[3], b[4]) for b in batch])).to(
                    device
                )
                continue
            if s.steps not in warmed:  # first call pays for kernel selection / allocation: not timed
                _predict_batch(model, images, ids, s, cfg, flow_cfg, device)
                warmed.add(s.steps)
            _sync(device)
            t0 = time.perf_counter()
            x = _predict_batch(model, images, ids, s, cfg, flow_cfg, device)
            _sync(device)
            times[s.steps].append((time.perf_counter() - t0) * 1e3 / len(batch))
            preds[s.name] = x.permute(0, 2, 3, 1)
        for j, (row_index, sid, _img, gt, valid) in enumerate(batch):
            n_valid = int(valid.sum())
            rec: dict[str, Any] = {"row": row_index, "id": sid, "valid_px": n_valid}
            gt_t = torch.from_numpy(gt).to(device)
            valid_t = torch.from_numpy(valid).to(device)
            for s in settings:
                scored = valid_t
                if cfg.max_norm is not None and s.init != "plane":
                    scored = valid_t & (preds[s.name][j].norm(dim=-1) <= cfg.max_norm)
                    rec.setdefault("filtered_px", {})[s.name] = n_valid - int(scored.sum())
                if int(scored.sum()) < MIN_VALID_PX:
                    rec[s.name] = None  # too few GT pixels to align: counted, not scored
                    continue
                m = evaluate_sample(preds[s.name][j], gt_t, scored, compute_bf1=bench.bf1, sample_id=sid)
                rec[s.name] = {k: float(v) for k, v in m.items()}
            per_sample.append(rec)
        bar.update(len(batch))
        batch.clear()

    for row_index, s in iter_benchmark(bench, cfg.limit):
        image, points, valid = eval_inputs(s, cfg.resolution)
        batch.append((row_index, s.sample_id, image, points, valid))
        if len(batch) == cfg.batch_size:
            flush()
    flush()
    bar.close()
    first = settings[0].name
    return {
        "version": RESULT_VERSION,
        "benchmark": bench.name,
        "display": bench.display,
        "manifest": str(bench.manifest),
        "component": bench.component,
        "bf1": bench.bf1,
        "resolution": cfg.resolution,
        "n": len(per_sample),
        "skipped_too_few_valid": sum(1 for r in per_sample if r.get(first) is None),
        "settings": [s.name for s in settings],
        "ms_per_image": {str(k): (float(np.median(v)) if v else None) for k, v in times.items()},
        "timing": {"device": str(device), "batch_size": cfg.batch_size, "precision": cfg.precision},
        "summary": summarize(per_sample, settings, bench.bf1),
        "per_sample": per_sample,
    }


def summarize(per_sample: list[dict], settings: list[Setting], bf1: bool) -> dict[str, dict[str, Any]]:
    """Per setting: the mean of each metric over the scored samples (NaN skipped) and how many were averaged."""
    keys = METRIC_KEYS + (("bf1",) if bf1 else ())
    out: dict[str, dict[str, Any]] = {}
    for s in settings:
        scored = [r[s.name] for r in per_sample if r.get(s.name)]
        entry: dict[str, Any] = {"n": len(scored), "counts": {}}
        for k in keys:
            vals = [v[k] for v in scored if k in v and math.isfinite(v[k])]
            entry[k] = float(np.mean(vals)) if vals else float("nan")
            entry["counts"][k] = len(vals)
        out[s.name] = entry
    return out


# --------------------------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------------------------


def _bench_order(results: list[dict]) -> list[dict]:
    return sorted(
        results, key=lambda r: PAPER_ORDER.index(r["benchmark"]) if r["benchmark"] in PAPER_ORDER else 99
    )


@dataclass
class EvalReport:
    cfg: EvalConfig
    results: list[dict[str, Any]] = field(default_factory=list)

    def benchmarks(self) -> list[dict[str, Any]]:
        """The results in the paper's column order (then any other benchmark in the order evaluated)."""
        return _bench_order(self.results)

    def rows(self) -> list[dict[str, Any]]:
        """One row per setting: per-benchmark means (``<bench>/<metric>``, ``<bench>/n``), the sample-weighted
        average over benchmarks (``avg/<metric>`` = mean over all scored samples of all benchmarks; BF1 over
        the BF1 benchmarks only) and ``ms_per_image``. With several noise seeds, a mean-over-seeds row per
        step count follows the seeds' rows."""
        settings = self.cfg.settings()
        table = [self._row(s.label, s, [s.name]) for s in settings]
        if self.cfg.init == "noise" and len({s.seed for s in settings if s.init == "noise"}) > 1:
            out = []
            for k in dict.fromkeys(s.steps for s in settings if s.init == "noise"):
                group = [s for s in settings if s.init == "noise" and s.steps == k]
                out += [r for r in table if r["id"] in {s.name for s in group}]
                label = f"noise mean of seeds {', '.join(str(s.seed) for s in group)}, {k} step{'s' if k > 1 else ''}"
                out.append(self._row(label, group[0], [s.name for s in group], mean_id=f"noise-{k}step-mean"))
            table = out + [r for r in table if r["id"] == "baseline-plane"]
        return table

    def _row(self, label: str, s: Setting, names: list[str], mean_id: str | None = None) -> dict[str, Any]:
        row: dict[str, Any] = {
            "setting": label,
            "id": mean_id or s.name,
            "init": s.init,
            "steps": s.steps,
            "seed": None if mean_id or s.init != "noise" else s.seed,
        }
        pooled = {m: [0.0, 0] for m in ALL_METRICS}
        ms_sum, ms_n = 0.0, 0
        for res in self.benchmarks():
            b = res["benchmark"]
            sums = [res["summary"][n] for n in names if n in res["summary"]]
            if not sums:
                continue
            row[f"{b}/n"] = sums[0]["n"]
            for m in ALL_METRICS:
                vals = [(v[m], v["counts"][m]) for v in sums if m in v.get("counts", {}) and v["counts"][m]]
                if not vals:
                    continue
                value = float(np.mean([x for x, _ in vals]))
                count = vals[0][1]
                row[f"{b}/{m}"] = value
                pooled[m][0] += value * count
                pooled[m][1] += count
            ms = res.get("ms_per_image", {}).get(str(s.steps)) if s.init != "plane" else None
            if ms is not None:
                ms_sum += ms * sums[0]["n"]
                ms_n += sums[0]["n"]
        for m, (total, n) in pooled.items():
            if n:
                row[f"avg/{m}"] = total / n
        row["avg/n"] = sum(row.get(f"{r['benchmark']}/n", 0) for r in self.results)
        row["ms_per_image"] = ms_sum / ms_n if ms_n else None
        return row

    def markdown(self) -> str:
        rows = self.rows()
        benches = self.benchmarks()
        cfg = self.cfg
        total = sum(r["n"] for r in benches)
        lines = [
            "# PointDiT evaluation",
            "",
            f"Checkpoint `{cfg.checkpoint}` ({'EMA-1' if cfg.use_ema else 'raw'} weights) at "
            f"{cfg.resolution}x{cfg.resolution} (shorter side to {cfg.resolution}, centre crop); MoGe affine "
            f"alignment; metrics x100 (Rel lower is better, delta1 / BF1 higher is better); Avg = sample-weighted "
            f"mean over the {total} samples{f' (first {cfg.limit} per benchmark)' if cfg.limit else ''}.",
            "",
            "## Summary (Table 1 layout)",
            "",
        ]
        head = ["Method", "Rel^p ↓", "δ1^p ↑", "Rel^d ↓", "δ1^d ↑", "BF1 ↑", "ms/img"]
        lines += [_md_row(head), _md_row(["---"] * len(head))]
        for r in rows:
            cells = (
                [r["setting"]] + [_pct(r.get(f"avg/{m}")) for m in ALL_METRICS] + [_ms(r.get("ms_per_image"))]
            )
            lines.append(_md_row(cells))
        lines.append("")
        for title, (a, b), sup in (
            ("Per-dataset point map results (Table 7 layout)", ("rel_p", "delta1_p"), "p"),
            ("Per-dataset depth map results (Table 8 layout)", ("rel_d", "delta1_d"), "d"),
        ):
            head = ["Method"]
            for name in [r["display"] for r in benches] + ["Avg"]:
                head += [f"{name} Rel^{sup} ↓", f"{name} δ1^{sup} ↑"]
            lines += [f"## {title}", "", _md_row(head), _md_row(["---"] * len(head))]
            for r in rows:
                cells = [r["setting"]]
                for key in [res["benchmark"] for res in benches] + ["avg"]:
                    cells += [_pct(r.get(f"{key}/{a}")), _pct(r.get(f"{key}/{b}"))]
                lines.append(_md_row(cells))
            lines.append("")
        bf = [res for res in benches if res["bf1"]]
        if bf:
            head = ["Method"] + [res["display"] for res in bf] + ["Avg"]
            lines += [
                "## Per-dataset boundary sharpness, BF1 ↑ (Table 9 layout)",
                "",
                _md_row(head),
                _md_row(["---"] * len(head)),
            ]
            for r in rows:
                cells = [r["setting"]] + [_pct(r.get(f"{res['benchmark']}/bf1")) for res in bf]
                lines.append(_md_row(cells + [_pct(r.get("avg/bf1"))]))
            lines.append("")
        timing = {res.get("timing", {}).get("device") for res in benches} - {None}
        head = ["Sampling steps"] + [res["display"] for res in benches] + ["all"]
        lines += [
            f"## Timing (ms per image; batch {cfg.batch_size}; {', '.join(sorted(timing)) or cfg.device}; "
            "median over batches, encoder included; all = sample-weighted)",
            "",
            _md_row(head),
            _md_row(["---"] * len(head)),
        ]
        for k in dict.fromkeys(r["steps"] for r in rows if r["init"] != "plane"):
            per = [_ms(res.get("ms_per_image", {}).get(str(k))) for res in benches]
            overall = next(r.get("ms_per_image") for r in rows if r["steps"] == k and r["init"] != "plane")
            lines.append(_md_row([str(k)] + per + [_ms(overall)]))
        lines += [
            "",
            "## Samples (Table 6 layout)",
            "",
            _md_row(["Dataset", "#Samples", "scored", "Boundary"]),
            _md_row(["---"] * 4),
        ]
        first = cfg.settings()[0].name
        for res in benches:
            scored = res["summary"].get(first, {}).get("n", 0)
            lines.append(_md_row([res["display"], str(res["n"]), str(scored), "✓" if res["bf1"] else ""]))
        lines.append(
            _md_row(
                [
                    "**Total**",
                    str(total),
                    str(sum(res["summary"].get(first, {}).get("n", 0) for res in benches)),
                    "",
                ]
            )
        )
        return "\n".join(lines)


def _pct(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.2f}"


def _ms(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.1f}"


def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


# --------------------------------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------------------------------


def best_worst_picture(
    model,
    bench: Benchmark,
    result: dict,
    cfg: EvalConfig,
    device: torch.device,
    flow_cfg: FlowConfig,
    k: int = 3,
) -> np.ndarray | None:
    """Rows (best k by Rel^p first, then the worst k, worst first) of RGB | GT z | aligned predicted z | error
    under the first setting, each under a label with its rank, Rel^p and id. None if nothing was scored."""
    from datakit import label_band
    from pointdit.alignment import align_points_affine
    from pointdit.visualize import prediction_grid

    setting = cfg.settings()[0]
    scored = sorted(
        (r[setting.name]["rel_p"], r["row"], r["id"]) for r in result["per_sample"] if r.get(setting.name)
    )
    if not scored:
        return None
    best = scored[:k]
    worst = [x for x in scored[::-1][:k] if x not in best]
    chosen = [("best", i + 1, x) for i, x in enumerate(best)] + [
        ("worst", i + 1, x) for i, x in enumerate(worst)
    ]
    picked = {
        i: eval_inputs(s, cfg.resolution)
        for i, s in iter_benchmark(bench, cfg.limit, rows={x[1] for _, _, x in chosen})
    }
    tiles = []
    for kind, rank, (rel, row, sid) in chosen:
        image, gt, valid = picked[row]
        img_t = image_to_float(torch.from_numpy(image).to(device).permute(2, 0, 1)[None])
        if setting.init == "plane":
            pred = plane_baseline(gt, valid)
        else:
            pred = _predict_batch(model, img_t, [sid], setting, cfg, flow_cfg, device)[0]
            pred = pred.permute(1, 2, 0).cpu().numpy()
        scale, shift = align_points_affine(pred, gt, valid, sample_id=sid)
        aligned = (pred * scale + shift).astype(np.float32)
        grid = prediction_grid(
            img_t.cpu(),
            torch.from_numpy(gt).permute(2, 0, 1)[None],
            torch.from_numpy(aligned).permute(2, 0, 1)[None],
            torch.from_numpy(valid)[None],
        )
        tiles += [label_band(f"{kind} {rank}: Rel^p {100 * rel:.2f}  {sid}", grid.shape[1]), grid]
    return np.concatenate(tiles, axis=0)


# --------------------------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------------------------


def benchmark_fingerprint(cfg: EvalConfig, bench: Benchmark, ckpt: dict[str, Any]) -> str:
    """Hash of everything that determines a benchmark's scores; not out, progress, device or batch size."""
    st = Path(bench.manifest).stat()
    keep = {
        "version": RESULT_VERSION,
        "checkpoint": ckpt,
        "resolution": cfg.resolution,
        "settings": [s.name for s in cfg.settings()],
        "limit": cfg.limit,
        "use_ema": cfg.use_ema,
        "encoder_weights": cfg.encoder_weights,
        "precision": cfg.precision,
        "bf1": bench.bf1,
        "manifest": {
            "file": str(Path(bench.manifest).resolve()),
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns,
        },
        "component": bench.component,
    }
    if cfg.max_norm is not None:  # only when set, so that earlier results keep their fingerprint
        keep["max_norm"] = cfg.max_norm
    return hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _cached(path: Path, fingerprint: str) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # a damaged file is recomputed
    return cached if cached.get("fingerprint") == fingerprint else None


def run_evaluation(cfg: EvalConfig) -> EvalReport:
    """Evaluate every benchmark (reusing finished ones with the same fingerprint) and write the report."""
    from pointdit.loading import resolve_device
    from pointdit.visualize import save_png

    cfg.validate()
    benches = resolve_benchmarks(cfg.mixture, cfg.root)
    empty = [f"{b.name} ({b.manifest})" for b in benches if benchmark_size(b, cfg.limit) == 0]
    if not benches or empty:  # a report over 0 samples would read as a result
        raise ValueError(
            f"nothing to evaluate in {cfg.mixture}: "
            + (f"benchmarks with 0 samples: {', '.join(empty)}" if empty else "it names no benchmarks")
        )
    ckpt = checkpoint_identity(cfg.checkpoint)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is an existing file, not a directory: name a folder for the report")
    (out / "benchmarks").mkdir(parents=True, exist_ok=True)
    report = EvalReport(cfg)
    model = flow_cfg = device = None
    for bench in benches:
        bench.bf1 = bench.bf1 or cfg.bf1_everywhere
        path = out / "benchmarks" / f"{bench.name}.json"
        fp = benchmark_fingerprint(cfg, bench, ckpt)
        cached = _cached(path, fp)
        if cached is not None:
            report.results.append(cached)
            if cfg.progress:
                print(f"eval {bench.name}: reusing the finished result {path}")
            continue
        if model is None:
            device = resolve_device(cfg.device)
            model, state = load_model_from_checkpoint(
                cfg.checkpoint,
                cfg.resolution,
                device,
                use_ema=cfg.use_ema,
                encoder_weights=cfg.encoder_weights,
            )
            flow_cfg = flow_config_from_state(state)
        result = evaluate_benchmark(model, bench, cfg, device, flow_cfg)
        result["fingerprint"] = fp
        tmp = path.with_name(f".tmp-{path.name}")
        tmp.write_text(json.dumps(result))
        tmp.replace(path)
        pic = best_worst_picture(model, bench, result, cfg, device, flow_cfg)
        if pic is not None:
            save_png(out / f"{bench.name}_best3_worst3.png", pic)
        report.results.append(result)
    write_tables(report, out)
    return report


def write_tables(report: EvalReport, out: Path) -> None:
    """report.md, summary.json, summary.csv (one row per setting) and per_sample.csv."""
    rows = report.rows()
    (out / "report.md").write_text(report.markdown() + "\n")
    benches = {
        r["benchmark"]: {
            k: r.get(k)
            for k in (
                "display",
                "manifest",
                "component",
                "bf1",
                "n",
                "skipped_too_few_valid",
                "ms_per_image",
                "timing",
            )
        }
        for r in report.benchmarks()
    }
    (out / "summary.json").write_text(
        json.dumps({"config": asdict(report.cfg), "benchmarks": benches, "rows": rows}, indent=2, default=str)
    )
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    with open(out / "per_sample.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["benchmark", "row", "id", "valid_px", "setting", *ALL_METRICS])
        for res in report.benchmarks():
            for rec in res["per_sample"]:
                for name in res["settings"]:
                    m = rec.get(name) or {}
                    w.writerow(
                        [
                            res["benchmark"],
                            rec["row"],
                            rec["id"],
                            rec["valid_px"],
                            name,
                            *[m.get(k, "") for k in ALL_METRICS],
                        ]
                    )
