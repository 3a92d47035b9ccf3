"""The paper-layout report of an evaluation: per-setting means, the sample-weighted Avg, the markdown tables
(the summary of Table 1; Tables 7-9: per-dataset Rel / delta1 for points and for depth, BF1 on the benchmarks
whose data asks for it, each with the sample-weighted Avg column; timings in ms per image per step count;
sample counts, Table 6), all metrics x 100, and the files ``summary.json`` / ``summary.csv`` (one row per
setting) and ``per_sample.csv``.

Everything here is a pure function of the per-benchmark result dicts that ``pointdit.evaluate.runner`` writes to
``benchmarks/<name>.json``: a report can be rebuilt from those files without a model.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointdit.evaluate.setup import ALL_METRICS, METRIC_KEYS, PAPER_ORDER, EvalConfig, Setting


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
        unreadable = [
            f"{r['display']} {r['skipped_unreadable']}" for r in benches if r.get("skipped_unreadable")
        ]
        if unreadable:  # read failures are not scores: said here, not averaged in
            lines += [
                "",
                f"Unreadable samples, not counted above (`datakit verify` names them): {', '.join(unreadable)}.",
            ]
        return "\n".join(lines)


def _pct(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.2f}"


def _ms(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.1f}"


def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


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
                "skipped_unreadable",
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


__all__ = ["EvalReport", "summarize", "write_tables"]
