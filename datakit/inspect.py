"""Summaries, verification and preview pictures of converted datasets (and mixtures).

``summarize`` reads only parquet files (fast on millions of rows); ``verify`` opens every sample through
``datakit.format.shards.ShardReader`` (so every stored chunk's crc32c is checked, points must decode finite, and a
shard path outside the dataset root is refused) and fails loudly on anything wrong; ``preview_grid`` draws, per sample, RGB | depth colour map | point map as RGB |
valid/sky mask, because a person checks geometry faster by looking than by reading numbers.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datakit.convert.publish import loc, out_location
from datakit.format import manifest as mf
from datakit.format.shards import ShardReader, sample_from_row
from datakit.load.mixture import resolve_root
from datakit.pictures import depth_colormap, depth_range_m, label_band, label_tile
from datakit.schema import Sample
from datakit.store.core import is_url

# --- summaries ----------------------------------------------------------------------------------------------


def summarize(out: str | Path) -> str:
    """A human-readable summary of a conversion output directory or a mixture parquet."""
    path = out_location(out)  # a directory, a parquet file, or a URL of either (s3://...)
    if str(path).endswith(".parquet") and (is_url(path) or Path(path).is_file()):
        table = mf.read_manifest(path)
        if "weight" in table.column_names:
            from datakit.load.mixture import summarize_mixture

            return summarize_mixture(path)
        return _summarize_table(table, str(path).rsplit("/", 1)[-1])
    table = mf.read_manifest(path)
    lines = [_summarize_table(table, str(path))]
    prov = mf.read_provenance(path)
    if prov:
        c = prov.get("counts", {})
        lines.append(
            f"conversion: discovered {c.get('discovered')}, converted {c.get('converted')}, "
            f"failed {c.get('failed')}, excluded by the dataset {c.get('excluded')}"
        )
        if prov.get("counters"):
            lines.append("counters: " + ", ".join(f"{k}={v:g}" for k, v in sorted(prov["counters"].items())))
        if prov.get("options"):
            lines.append("options: " + json.dumps(prov["options"], sort_keys=True, default=str))
    failures = mf.read_failures(path)
    if failures:
        reasons: dict[str, int] = {}
        for f in failures:
            key = f["reason"].split(":", 1)[0]
            reasons[key] = reasons.get(key, 0) + 1
        lines.append(
            f"failures: {len(failures)} ({', '.join(f'{k}: {v}' for k, v in sorted(reasons.items()))})"
        )
        for f in failures[:5]:
            lines.append(f"  {f['id']}  {f['source']}  {f['reason'][:160]}")
        if len(failures) > 5:
            lines.append(f"  ... {len(failures) - 5} more in {loc(path, mf.FAILURES_FILE)}")
    else:
        lines.append("failures: none")
    excluded = mf.read_excluded(path)
    if excluded:
        lines.append(f"excluded by the dataset: {len(excluded)} (listed in {loc(path, mf.EXCLUDED_FILE)})")
    return "\n".join(lines)


def _summarize_table(table, label: str) -> str:
    n = table.num_rows
    if n == 0:
        return f"{label}: 0 samples"
    cols = {
        name: np.asarray(table.column(name).to_numpy(zero_copy_only=False)) for name in table.column_names
    }
    res: dict[str, int] = {}
    for h, w in zip(cols["height"], cols["width"]):
        res[f"{w}x{h}"] = res.get(f"{w}x{h}", 0) + 1
    datasets = sorted(set(cols["dataset"].tolist()))
    scenes = len(set(cols["scene"].tolist()))

    def stat(name: str) -> str:
        v = cols[name].astype(np.float64)
        v = v[np.isfinite(v)]
        if not v.size:
            return "n/a"
        return f"min {v.min():.3g} / mean {v.mean():.3g} / max {v.max():.3g}"

    lines = [
        f"{label}: {n} samples, datasets {datasets}, {scenes} scenes",
        "resolutions (WxH): " + ", ".join(f"{k} x{v}" for k, v in sorted(res.items(), key=lambda kv: -kv[1])),
        f"valid fraction: {stat('valid_frac')}",
        f"sky fraction:   {stat('sky_frac')}",
        f"depth p01 (m):  {stat('depth_p01')}",
        f"depth p50 (m):  {stat('depth_p50')}",
        f"depth p99 (m):  {stat('depth_p99')}",
        f"intrinsics: {int(np.isfinite(cols['fx'].astype(np.float64)).sum())} of {n} rows",
    ]
    return "\n".join(lines)


# --- verification ----------------------------------------------------------------------------------------------


@dataclass
class VerifyResult:
    checked: int = 0
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what was not checked (a manifest without a checksum)

    @property
    def ok(self) -> bool:
        return not self.problems


def verify(out: str | Path, progress: bool = True) -> VerifyResult:
    """Open every manifest row's sample (checksums, finiteness, shard path) and check it against its row;
    count problems, never stop early. A manifest that fails its own checksum, or is no parquet, raises (one
    line naming the file): no row of it can be trusted, so there is nothing to check."""
    from tqdm.auto import tqdm

    out = out_location(out)
    result = VerifyResult()
    try:
        table = mf.read_manifest(out)
    except ValueError:  # damaged (checksum mismatch) or not parquet: the message names the file
        raise
    except Exception as exc:  # noqa: BLE001
        result.problems.append(f"manifest unreadable: {exc}")
        return result
    located = mf.resolve_manifest(out)
    if mf.checksum_state(located) == "unverified":
        result.notes.append(f"{located}: written before manifests carried checksums; its rows are unverified")
    rows = table.to_pylist()
    prov = mf.read_provenance(out)
    counts = prov.get("counts")
    if counts and counts.get("converted") != len(rows):
        result.problems.append(
            f"provenance says {counts.get('converted')} converted, manifest has {len(rows)} rows"
        )
    failures = mf.read_failures(out)
    if counts and counts.get("failed") != len(failures):
        result.problems.append(
            f"provenance says {counts.get('failed')} failed, failures.parquet has {len(failures)}"
        )
    ids = [r["id"] for r in rows]
    if len(set(ids)) != len(ids):
        result.problems.append(f"{len(ids) - len(set(ids))} duplicate sample ids")
    reader = ShardReader(out)
    for row in tqdm(rows, desc="verify", unit="sample", disable=not progress):
        result.checked += 1
        try:
            sample = sample_from_row(reader, row)
            sample.validate()
            if (sample.height, sample.width) != (row["height"], row["width"]):
                raise ValueError(f"size {sample.height}x{sample.width} != row {row['height']}x{row['width']}")
            vf = float(sample.valid.mean())
            if abs(vf - row["valid_frac"]) > 1e-6:
                raise ValueError(f"valid fraction {vf:.6f} != row {row['valid_frac']:.6f}")
        except Exception as exc:  # noqa: BLE001
            result.problems.append(f"{row['id']} ({row['shard']}[{row['group']}][{row['index']}]): {exc}")
    return result


# --- pictures -------------------------------------------------------------------------------------------------


def points_as_rgb(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each coordinate stretched to 0..255 over the masked pixels (x -> R, y -> G, z -> B)."""
    out = np.zeros(points.shape, np.uint8)
    if not mask.any():
        return out
    v = points[mask]
    lo, hi = np.percentile(v, 1, axis=0), np.percentile(v, 99, axis=0)
    out[mask] = (np.clip((v - lo) / np.maximum(hi - lo, 1e-9), 0, 1) * 255).astype(np.uint8)
    return out


def mask_picture(valid: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """Green = valid, blue = sky, dark red = invalid."""
    out = np.zeros((*valid.shape, 3), np.uint8)
    out[...] = (90, 0, 0)
    out[valid] = (40, 200, 60)
    out[sky] = (60, 120, 255)
    return out


PREVIEW_LEGEND = (
    "rgb | depth: red near, blue far | points: x, y, z as R, G, B | mask: green valid, blue sky, red invalid"
)


def sample_panels(sample: Sample, tile_height: int = 160, title: str | None = None) -> np.ndarray:
    """One row: RGB | depth | points as RGB | mask, resized to ``tile_height``, under a band naming the sample
    and the depth range its colours span, in metres."""
    import cv2

    h, w = sample.height, sample.width
    tw = max(1, round(w * tile_height / h))
    tiles = [
        sample.image,
        depth_colormap(sample.points[..., 2], sample.valid),
        points_as_rgb(sample.points, sample.valid),
        mask_picture(sample.valid, sample.sky),
    ]
    names = ["rgb", "depth", "points xyz", "valid/sky"]
    resized = [
        label_tile(cv2.resize(t, (tw, tile_height), interpolation=cv2.INTER_NEAREST), n)
        for t, n in zip(tiles, names)
    ]
    row = np.concatenate(resized, axis=1)
    span = depth_range_m(sample.points[..., 2], sample.valid)
    depth = f"depth {span[0]:.2f} m (red) to {span[1]:.1f} m (blue)" if span else "no valid depth"
    name = title or sample.meta.get("id") or sample.meta.get("dataset", "")
    return np.concatenate([label_band(f"{name}   {depth}", row.shape[1]), row], axis=0)


def preview_grid(manifest_path: str | Path, n: int = 8, seed: int = 0, tile_height: int = 160) -> np.ndarray:
    """Rows of panels for ``n`` samples spread evenly over the manifest (deterministic)."""
    table = mf.read_manifest(manifest_path)
    rows = table.to_pylist()
    if not rows:
        raise ValueError(f"{manifest_path}: manifest is empty")
    idx = np.linspace(0, len(rows) - 1, num=min(n, len(rows))).round().astype(int)
    located = mf.resolve_manifest(manifest_path)  # a directory, a parquet file or a URL
    root = mf.location_parent(located)
    readers: dict[str, ShardReader] = {}
    panels = []
    for i in idx:
        row = rows[int(i)]
        r = resolve_root(row["root"], located) if row.get("root") else root
        reader = readers.setdefault(r, ShardReader(r))
        sample = sample_from_row(reader, row)
        panel = sample_panels(sample, tile_height, title=str(row.get("id", "")))
        panels.append(panel)
    width = max(p.shape[1] for p in panels)
    padded = [np.pad(p, ((0, 4), (0, width - p.shape[1]), (0, 0))) for p in panels]
    return np.concatenate([label_band(PREVIEW_LEGEND, width), *padded], axis=0)
