"""What an evaluation runs over: its config, its settings, the benchmarks and which of their rows are read.

``EvalConfig`` names the checkpoint, the benchmarks (an eval spec, a mixture parquet or one converted dataset),
the resolution and the (init, steps, seed) settings. ``resolve_benchmarks`` turns the benchmark source into
``Benchmark``s; whether a benchmark gets boundary F1 is read from its data (every benchmark converter writes
``bf1`` into each sample's meta, so the manifest's ``meta_json`` column carries it), never from a list of
names kept here: a benchmark is the data it was converted as, under whatever name a spec gives it.
``benchmark_rows`` gives the manifest rows an evaluation reads, which ``eval_stream`` hands to the loader
(``PointMapStream(train=False)``), so evaluation sees the pixels training's loader would produce.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datakit import check_dataclass, checked

RESULT_VERSION = 2
METRIC_KEYS = ("rel_p", "delta1_p", "rel_d", "delta1_d")
ALL_METRICS = METRIC_KEYS + ("bf1",)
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
MANIFEST_COLUMNS = {"id", "shard", "group", "index", "height", "width", "dataset"}


@dataclass
class EvalConfig:
    checkpoint: str
    mixture: str = "manifests/eval.yaml"  # eval spec YAML, mixture parquet, or one benchmark's manifest/dir
    root: str | None = None  # folder with one converted dataset per benchmark name (for a YAML spec)
    resolution: int = 512
    steps: tuple[int, ...] = checked((1,), ge=1)
    init: str = checked("zeros", choices=("zeros", "noise"))
    seeds: tuple[int, ...] = (0,)  # noise seeds (ignored for zeros)
    out: str = "report"
    limit: int | None = checked(None, ge=1)  # first N samples per benchmark
    device: str = "auto"
    batch_size: int = checked(4, ge=1)
    use_ema: bool = True
    progress: bool = True
    encoder_weights: str | None = None
    baseline: bool = False  # also score the trivial fronto-parallel plane (see plane_baseline)
    bf1_everywhere: bool = False  # BF1 on every benchmark, not only those whose data has the bf1 flag
    precision: str = checked("bf16", choices=("bf16", "fp32"))  # bf16 autocast on CUDA; the CPU runs fp32
    # None (default, MoGe's protocol): score every GT-valid pixel. A number: also drop the pixels whose predicted
    # normalised point has a norm above it (2.9 = predict's sky filter), counted per sample as "filtered_px".
    max_norm: float | None = checked(None, gt=0, finite=False)  # inf: filter nothing

    def validate(self) -> None:
        """Every field's type and rule (``datakit.fields``), then what no single field can say."""
        check_dataclass(self)
        if not self.steps:
            raise ValueError(f"steps={self.steps!r}: expected at least one number of steps")
        if self.init == "noise" and not self.seeds:
            raise ValueError(f"seeds={self.seeds!r}: expected at least one seed for init 'noise'")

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
# Benchmarks, their rows and their BF1 flag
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
        found, missing = [], []
        for entry in spec.datasets:
            manifest = Path(root) / entry.directory / "manifest.parquet"
            if not manifest.exists():
                missing.append(f"{entry.name}: no manifest at {manifest}")
            found.append((entry.name, manifest))
        if missing:
            raise FileNotFoundError(
                f"eval spec {p}: {len(missing)} of {len(found)} benchmarks are not converted under {root}:\n  "
                + "\n  ".join(missing)
                + f"\n(convert each with `datakit convert NAME --src RAW --out {Path(root)}/NAME`)"
            )
        return [Benchmark(name, m, data_bf1(m)) for name, m in found]
    manifest = p / "manifest.parquet" if p.is_dir() else p
    if not manifest.exists():
        raise FileNotFoundError(f"no manifest at {manifest}")
    from datakit import manifest_metadata, read_parquet_schema

    schema = read_parquet_schema(manifest)  # names and describes a file that is not parquet
    lacking = sorted(MANIFEST_COLUMNS - set(schema.names))
    if lacking:
        raise ValueError(
            f"{manifest}: a parquet file but not a manifest or mixture (lacks columns {lacking})"
        )
    if "component" in schema.names:  # a mixture: one benchmark per component, in order of appearance
        comps = _columns(manifest, ["component"])["component"]
        return [Benchmark(c, manifest, data_bf1(manifest, c), component=c) for c in dict.fromkeys(comps)]
    name = manifest_metadata(manifest).get("dataset") or manifest.parent.name
    return [Benchmark(name, manifest, data_bf1(manifest))]


def _columns(manifest: Path, names: list[str]) -> dict[str, list]:
    """Some columns of a manifest or mixture as Python lists (a column the file lacks is absent), read
    against the file's checksums as every other reader of it does."""
    from datakit import read_parquet_schema, read_table_at

    present = [n for n in names if n in read_parquet_schema(manifest).names]
    table = read_table_at(manifest, columns=present)
    return {n: table.column(n).to_pylist() for n in present}


def data_bf1(manifest: Path, component: str | None = None) -> bool:
    """Whether the benchmark's data asks for boundary F1: the ``bf1`` flag in its rows' ``meta_json``.

    The benchmark converters (``datakit.sources._benchmarks.bench_meta``) write it on every sample, True on the
    dense-ground-truth benchmarks. Rows without the flag (a training set, a synthetic one) mean False; rows of
    one benchmark that disagree are an error, since the BF1 column would then average a subset silently."""
    cols = _columns(manifest, ["meta_json", "component"])
    metas = cols.get("meta_json", [])
    if component is not None:
        metas = [m for m, c in zip(metas, cols["component"]) if c == component]
    flags: dict[bool, int] = {}
    for m in metas:
        try:
            value = json.loads(m).get("bf1", False) if m else False
        except (ValueError, AttributeError) as exc:
            raise ValueError(
                f"{manifest}: a row's meta_json is not a JSON object ({m!r:.80}): {exc}"
            ) from None
        if not isinstance(value, bool):
            raise ValueError(f"{manifest}: meta_json 'bf1' must be true or false, got {value!r}")
        flags[value] = flags.get(value, 0) + 1
    if len(flags) > 1:
        where = f"{manifest}" + (f" component {component!r}" if component is not None else "")
        raise ValueError(
            f"{where}: {flags[True]} rows have meta bf1 = true and {flags[False]} do not; one benchmark is "
            "either scored with BF1 or not (reconvert it, or pass bf1_everywhere / --bf1-everywhere)"
        )
    return bool(flags.get(True))


def benchmark_rows(bench: Benchmark, limit: int | None = None) -> np.ndarray:
    """Manifest row numbers the benchmark's evaluation reads, in manifest order (the first ``limit``)."""
    if bench.component is None:
        import pyarrow.parquet as pq

        rows = np.arange(pq.ParquetFile(bench.manifest).metadata.num_rows, dtype=np.int64)
    else:
        comps = _columns(bench.manifest, ["component"])["component"]
        rows = np.flatnonzero(np.asarray(comps, dtype=object) == bench.component).astype(np.int64)
    return rows if limit is None else rows[:limit]


def benchmark_size(bench: Benchmark, limit: int | None = None) -> int:
    return len(benchmark_rows(bench, limit))


def benchmark_ids(bench: Benchmark, rows: np.ndarray) -> list[str]:
    """The sample ids of the given manifest rows (what the loader's batches name their samples by)."""
    ids = _columns(bench.manifest, ["id"])["id"]
    return [ids[int(r)] for r in rows]


def eval_stream(bench: Benchmark, resolution: int, batch_size: int, rows: np.ndarray):
    """The loader's evaluation pass over ``rows`` of the benchmark: shorter side to S, centre crop, nearest
    neighbour for points and masks, in the given order; batches of the uint8 / float16 contract."""
    from datakit import PointMapStream

    return PointMapStream(bench.manifest, resolution, train=False, batch_size=batch_size, rows=rows)


__all__ = [
    "ALL_METRICS",
    "BASELINE_LABEL",
    "Benchmark",
    "DISPLAY_NAMES",
    "EvalConfig",
    "METRIC_KEYS",
    "MIN_VALID_PX",
    "PAPER_ORDER",
    "RESULT_VERSION",
    "Setting",
    "benchmark_ids",
    "benchmark_rows",
    "benchmark_size",
    "data_bf1",
    "eval_stream",
    "resolve_benchmarks",
]
