"""Mixture specs (``manifests/*.yaml``) and mixture parquets: which converted datasets a stage trains on, and how often.

A weight w_d is the probability that one draw comes from dataset d (appendix A.1): every sample of d is drawn
with probability w_d / N_d, N_d its converted sample count, so the mixture is decoupled from the corpus
sizes (TartanGround's 4.2M samples get 15 % of the draws, Synscapes' 25k get 9 %). Weights sum to 1.

``build_mixture`` concatenates the datasets' manifests in spec order and adds per row: ``root`` (the
absolute path or URL of the dataset's output directory, which the row's ``shard`` is relative to),
``component`` (the spec's dataset name), ``weight`` (w_d, renormalised if datasets were dropped), ``prob``
(w_d / N_d) and ``paper_samples`` (the paper's count, for reference). The spec and what happened to it
(missing datasets, renormalisation) are kept in the parquet's schema metadata under ``mixture``.

Locations. ``--root`` and ``--out`` may be local paths or object-store URLs (``s3://bucket/prefix``); both
are read and written through ``datakit.store.core``. ``build_mixture`` writes every ``root`` absolute: a local
root as its resolved path, an object-store root as its full URL, so a mixture over ``s3://`` datasets reads
the same on any machine that has the bucket's credentials, wherever the mixture file itself is kept. A
reader also accepts a *relative* ``root`` (written by hand or by another tool) and resolves it against the
folder or URL prefix that holds the mixture (``resolve_root``), for a mixture moved together with its
datasets.

An *epoch* of a mixture is ``epoch_size`` draws when the spec sets it, else the total number of samples
sum_d N_d; "expected draws per epoch" of dataset d is then w_d * epoch_size. The trainer converts epochs to
steps with the same number (``epoch_size_of``).
"""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datakit.fields import FieldError, Rule, check_value
from datakit.format.manifest import (
    MANIFEST_FILE,
    PARQUET_EXPECTED,
    StoreFile,
    location_parent,
    read_manifest,
    read_schema_at,
    read_table_at,
    write_table_at,
)
from datakit.store.core import is_url, join_location, open_store, split_location

MIXTURE_FORMAT_VERSION = "1"
MIXTURE_META_KEY = b"mixture"
WEIGHT_TOLERANCE = 1e-6
WEIGHTINGS = ("explicit", "proportional")
MIXTURE_COLUMNS = ("root", "component", "weight", "prob", "paper_samples")

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")
_SPEC_KEYS = {"name", "description", "weight_meaning", "resolution", "weighting", "epoch_size", "datasets"}
_DATASET_KEYS = {"name", "dir", "weight", "paper_samples", "domain", "note"}


class SpecError(ValueError):
    """A mixture spec that does not validate; the message names the file and the entry."""


@dataclass(frozen=True)
class DatasetSpec:
    name: str  # the component's name; also the default directory under --root
    weight: float | None  # probability that a draw comes from this dataset (None: proportional weighting)
    paper_samples: int | None = None  # the paper's sample count (Table 5 / Table 6), for reference
    domain: str = ""
    dir: str | None = None  # directory under --root holding manifest.parquet + shards/ (default: name)
    note: str = ""

    @property
    def directory(self) -> str:
        return self.dir or self.name


@dataclass(frozen=True)
class MixtureSpec:
    name: str
    datasets: tuple[DatasetSpec, ...]
    weighting: str = "explicit"  # "explicit": weights given; "proportional": w_d = N_d / sum N (uniform)
    resolution: int | None = None  # the working resolution S this mixture is meant for (informational)
    epoch_size: int | None = None  # draws per epoch; None: sum of the converted sample counts
    description: str = ""
    weight_meaning: str = ""
    path: str = ""

    def weights(self) -> dict[str, float | None]:
        return {d.name: d.weight for d in self.datasets}


def _fail(path: str, where: str, msg: str) -> None:
    raise SpecError(f"{path}: {where}: {msg}")


_NAME_RULE = "a name of letters, digits, '_', '-', '.'"
# (type, rule) of each key, checked by the one field coercer (datakit.fields), strictly: a YAML value must
# already be of the type (an integer is a number); the spec is data, not a string to parse.
_SPEC_FIELDS: dict[str, tuple[Any, Rule | None]] = {
    "name": (str, None),
    "weighting": (str, Rule(choices=WEIGHTINGS)),
    "resolution": (int | None, Rule(gt=0)),
    "epoch_size": (int | None, Rule(gt=0)),
    "description": (str, None),
    "weight_meaning": (str, None),
}
_DATASET_FIELDS: dict[str, tuple[Any, Rule | None]] = {
    "name": (str, None),
    "paper_samples": (int | None, Rule(ge=0)),
    "dir": (str | None, None),
    "domain": (str, None),
    "note": (str, None),
}


def _check(path: str, where: str, entry: dict, table: dict[str, tuple[Any, Rule | None]]) -> None:
    """Every key of ``entry`` against its type and rule; a refusal names the file, the entry and the key."""
    for key, (typ, rule) in table.items():
        if key not in entry:
            continue
        label, value = (f"{where}.{key}" if where else key), entry[key]
        try:
            if key == "name" and not (isinstance(value, str) and _NAME.match(value)):
                raise FieldError(label, value, _NAME_RULE)
            check_value(value, typ, rule, label)
        except FieldError as exc:
            raise SpecError(f"{path}: {exc}") from None


def parse_spec(data: Any, path: str = "<spec>") -> MixtureSpec:
    """Validate a loaded YAML document and build the typed spec; every error names the file and the entry."""
    if not isinstance(data, dict):
        _fail(path, "top level", f"expected a mapping, got {type(data).__name__}")
    unknown = set(data) - _SPEC_KEYS
    if unknown:
        _fail(path, "top level", f"unknown keys {sorted(unknown)}; allowed: {sorted(_SPEC_KEYS)}")
    _check(path, "", {"name": None, **data}, _SPEC_FIELDS)
    name = data["name"]
    weighting = data.get("weighting", "explicit")
    resolution, epoch_size = data.get("resolution"), data.get("epoch_size")
    entries = data.get("datasets")
    if not isinstance(entries, list) or not entries:
        _fail(path, "datasets", "expected a non-empty list of datasets")
    datasets = []
    seen: set[str] = set()
    for i, e in enumerate(entries):
        where = f"datasets[{i}]"
        if not isinstance(e, dict):
            _fail(path, where, f"expected a mapping, got {type(e).__name__}")
        unknown = set(e) - _DATASET_KEYS
        if unknown:
            _fail(path, where, f"unknown keys {sorted(unknown)}; allowed: {sorted(_DATASET_KEYS)}")
        _check(path, where, {"name": None, **e}, {"name": _DATASET_FIELDS["name"]})
        dname = e["name"]
        where = f"datasets[{i}] ({dname})"
        if dname in seen:
            _fail(path, where, "listed twice")
        seen.add(dname)
        w = e.get("weight")
        if weighting == "explicit":
            _check(path, where, {"weight": w}, {"weight": (float, Rule(gt=0))})
            w = float(w)
        elif w is not None:
            _fail(path, where, "a proportional mixture takes no weights (w_d = N_d / sum N)")
        _check(path, where, e, {k: v for k, v in _DATASET_FIELDS.items() if k != "name"})
        ps = e.get("paper_samples")
        d = e.get("dir")
        if d is not None and (not d or d.startswith("/") or ".." in Path(d).parts):
            _fail(path, where, f"dir={d!r}: expected a relative path under --root")
        datasets.append(DatasetSpec(dname, w, ps, e.get("domain", ""), d, e.get("note", "")))
    if weighting == "explicit":
        total = sum(d.weight for d in datasets)
        if abs(total - 1.0) > WEIGHT_TOLERANCE:
            _fail(
                path, "datasets", f"weights sum to {total:.8g}, expected 1 (a weight is a draw probability)"
            )
    return MixtureSpec(
        name=name,
        datasets=tuple(datasets),
        weighting=weighting,
        resolution=resolution,
        epoch_size=epoch_size,
        description=data.get("description", ""),
        weight_meaning=data.get("weight_meaning", ""),
        path=path,
    )


def load_spec(path: str | Path) -> MixtureSpec:
    """Read and validate a mixture YAML."""
    import yaml

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no mixture spec at {p}")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:  # one line: the problem and where (PyYAML's own text spans lines)
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise SpecError(f"{p}: not valid YAML: {problem}{where}") from None
    return parse_spec(data, str(p))


# --- building ---------------------------------------------------------------------------------------------------


def _join(root: str, rel: str) -> str:
    if is_url(root):
        return join_location(root, rel)
    return str((Path(root) / rel).resolve())


def _manifest_exists(dataset_dir: str) -> bool:
    if is_url(dataset_dir):
        return open_store(dataset_dir).exists(MANIFEST_FILE)
    return (Path(dataset_dir) / MANIFEST_FILE).is_file()


def resolve_root(root: str, mixture: str | Path) -> str:
    """A row's dataset root as a location: URLs and absolute paths as they are; a relative root (a
    mixture kept beside its datasets and moved with them) against the folder or prefix holding the mixture."""
    if is_url(root) or os.path.isabs(root):
        return root
    return join_location(location_parent(mixture), root)


@dataclass
class _Component:
    spec: DatasetSpec
    root: str
    table: pa.Table | None = None
    problem: str = ""


@dataclass
class MixtureReport:
    """What ``build_mixture`` did, also stored in the parquet's metadata."""

    spec_name: str
    spec_path: str
    weighting: str
    epoch_size: int | None
    resolution: int | None
    components: list[str]
    weights: dict[str, float]  # used (renormalised) weights
    spec_weights: dict[str, float | None]
    counts: dict[str, int]
    paper_samples: dict[str, int | None]
    missing: dict[str, str] = field(default_factory=dict)  # name -> why
    renormalised: bool = False
    format_version: str = MIXTURE_FORMAT_VERSION


def build_mixture(
    spec: str | Path | MixtureSpec, root: str | Path, out: str | Path, allow_missing: bool = False
) -> Path:
    """Concatenate the spec's converted datasets under ``root`` into a mixture parquet at ``out``.

    Every dataset must have a non-empty ``root/<dir>/manifest.parquet``; otherwise this raises naming all the
    missing ones, unless ``allow_missing``, which drops them, renormalises the remaining weights and says so
    on stderr (and in the parquet's metadata).
    """
    spec = spec if isinstance(spec, MixtureSpec) else load_spec(spec)
    root = str(root)
    comps: list[_Component] = []
    for d in spec.datasets:
        c = _Component(d, _join(root, d.directory))
        if not _manifest_exists(c.root):
            c.problem = f"no {MANIFEST_FILE} under {c.root}"
        else:
            c.table = read_manifest(join_location(c.root, MANIFEST_FILE))
            if c.table.num_rows == 0:
                c.problem = f"{c.root}/{MANIFEST_FILE} has no rows"
        comps.append(c)
    missing = {c.spec.name: c.problem for c in comps if c.problem}
    present = [c for c in comps if not c.problem]
    if missing and not allow_missing:
        lines = "\n".join(f"  {k}: {v}" for k, v in missing.items())
        raise FileNotFoundError(
            f"mixture {spec.name} ({spec.path}): {len(missing)} of {len(comps)} datasets missing under {root}:\n"
            f"{lines}\n(convert them, or pass --allow-missing to drop them and renormalise the weights)"
        )
    if not present:
        raise FileNotFoundError(f"mixture {spec.name} ({spec.path}): none of its datasets exist under {root}")

    counts = {c.spec.name: c.table.num_rows for c in present}
    if spec.weighting == "proportional":
        total_n = sum(counts.values())
        weights = {k: n / total_n for k, n in counts.items()}
    else:
        total_w = sum(c.spec.weight for c in present)
        weights = {c.spec.name: c.spec.weight / total_w for c in present}
    renormalised = bool(missing) and spec.weighting == "explicit"
    if missing:
        dropped = ", ".join(f"{k} (w={spec.weights()[k]})" if spec.weights()[k] else k for k in missing)
        print(
            f"mix: --allow-missing: dropped {dropped}; weights renormalised over the remaining {len(present)}: "
            + ", ".join(f"{k}={w:.4f}" for k, w in weights.items()),
            file=sys.stderr,
        )

    tables = []
    for c in present:
        t = c.table
        n = t.num_rows
        name = c.spec.name
        t = t.replace_schema_metadata(None)
        for col, arr in (
            ("root", pa.repeat(pa.scalar(c.root, pa.string()), n)),
            ("component", pa.repeat(pa.scalar(name, pa.string()), n)),
            ("weight", pa.repeat(pa.scalar(weights[name], pa.float64()), n)),
            ("prob", pa.repeat(pa.scalar(weights[name] / n, pa.float64()), n)),
            ("paper_samples", pa.repeat(pa.scalar(c.spec.paper_samples, pa.int64()), n)),
        ):
            if col in t.column_names:
                t = t.drop_columns([col])
            t = t.append_column(col, arr)
        tables.append(t)
    table = pa.concat_tables(tables, promote_options="default")
    report = MixtureReport(
        spec_name=spec.name,
        spec_path=spec.path,
        weighting=spec.weighting,
        epoch_size=spec.epoch_size,
        resolution=spec.resolution,
        components=[c.spec.name for c in present],
        weights=weights,
        spec_weights=spec.weights(),
        counts=counts,
        paper_samples={d.name: d.paper_samples for d in spec.datasets},
        missing=missing,
        renormalised=renormalised,
    )
    table = table.replace_schema_metadata({MIXTURE_META_KEY: json.dumps(asdict(report)).encode()})
    if not is_url(out):
        Path(out).parent.mkdir(parents=True, exist_ok=True)
    return write_table_at(out, table)


# --- reading ----------------------------------------------------------------------------------------------------


def read_parquet_schema(path: str | Path, expected: str = PARQUET_EXPECTED) -> pa.Schema:
    """The schema of a parquet file; a file that is not parquet is named and described (``read_schema_at``)."""
    return read_schema_at(path, expected)


def mixture_metadata(path: str | Path, schema: pa.Schema | None = None) -> dict[str, Any]:
    """The ``MixtureReport`` stored in a mixture parquet, as a dict ({} for a plain manifest). ``schema``: the
    file's schema when the caller has read it already (no second footer read, a round trip on a store)."""
    meta = (schema if schema is not None else read_parquet_schema(path)).metadata or {}
    raw = meta.get(MIXTURE_META_KEY)
    return json.loads(raw) if raw else {}


def epoch_size_of(path: str | Path) -> int:
    """Draws per epoch: the spec's ``epoch_size`` if set, else the total number of rows."""
    meta = mixture_metadata(path)
    if meta.get("epoch_size"):
        return int(meta["epoch_size"])
    if is_url(path):
        store, key = split_location(path)
        return pq.read_metadata(pa.PythonFile(StoreFile(store, key), mode="r")).num_rows
    return pq.read_metadata(str(path)).num_rows


def summarize_mixture(path: str | Path) -> str:
    """Per dataset: samples, weight, per-sample probability, expected draws per epoch, converted vs paper count."""
    import pyarrow.compute as pc  # here, not at the top: loading a mixture's index needs no compute kernels

    path = str(path)
    table = read_table_at(path, columns=["component", "weight", "prob"])
    meta = mixture_metadata(path)
    enc = pc.dictionary_encode(table.column("component")).combine_chunks()
    names = enc.dictionary.to_pylist()
    codes = enc.indices.to_numpy()
    counts = np.bincount(codes, minlength=len(names))
    uniq, first_index = np.unique(codes, return_index=True)
    first = {names[int(u)]: int(i) for u, i in zip(uniq, first_index)}
    weight_col = table.column("weight").to_numpy()
    prob_col = table.column("prob").to_numpy()
    order = meta.get("components") or names
    total = int(counts.sum())
    epoch = int(meta.get("epoch_size") or total)
    paper = meta.get("paper_samples", {})

    head = f"{'dataset':<18} {'samples':>11} {'weight':>7} {'p/sample':>10} {'draws/epoch':>13} {'x/epoch':>8}  converted/paper"
    lines = [
        f"mixture {meta.get('spec_name', Path(path).stem)} ({path}): {total:,} samples from {len(names)} datasets, "
        f"weighting {meta.get('weighting', 'explicit')}",
        f"epoch = {epoch:,} draws ({'spec epoch_size' if meta.get('epoch_size') else 'sum of converted samples'}); "
        "weight = probability that a draw comes from the dataset; p/sample = weight / samples; "
        "x/epoch = draws per sample per epoch",
        head,
        "-" * len(head),
    ]
    wsum = 0.0
    for name in order:
        if name not in first:
            continue
        n = int(counts[names.index(name)])
        i = first[name]
        w, p = float(weight_col[i]), float(prob_col[i])
        wsum += w
        ps = paper.get(name)
        ref = f"{n:,} / {ps:,} ({100.0 * n / ps:.1f} %)" if ps else f"{n:,} / n.a."
        lines.append(
            f"{name:<18} {n:>11,} {w:>7.4f} {p:>10.3e} {w * epoch:>13,.0f} {w * epoch / n:>8.3f}  {ref}"
        )
    for name, why in (meta.get("missing") or {}).items():
        ps = paper.get(name)
        sw = (meta.get("spec_weights") or {}).get(name)
        lines.append(
            f"{name:<18} {'missing':>11} {'-':>7} {'-':>10} {'-':>13} {'-':>8}  0 / "
            f"{f'{ps:,}' if ps else 'n.a.'}  (spec weight {sw}; {why})"
        )
    lines.append("-" * len(head))
    paper_total = sum(v for v in paper.values() if v)
    lines.append(
        f"{'total':<18} {total:>11,} {wsum:>7.4f} {'':>10} {epoch:>13,}  {'':>8}"
        + (f"{total:,} / {paper_total:,} ({100.0 * total / paper_total:.1f} %)" if paper_total else "")
    )
    if meta.get("renormalised"):
        lines.append(
            "weights renormalised after dropping missing datasets (--allow-missing): "
            + ", ".join(
                f"{k} {v}"
                for k, v in (meta.get("spec_weights") or {}).items()
                if k in meta.get("missing", {})
            )
        )
    return "\n".join(lines)


__all__ = [
    "DatasetSpec",
    "MixtureReport",
    "MixtureSpec",
    "SpecError",
    "build_mixture",
    "epoch_size_of",
    "load_spec",
    "mixture_metadata",
    "parse_spec",
    "summarize_mixture",
]
