"""The demo's ``report.md``: what ran, the pictures, the metrics and the comparison with the trivial baseline."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def _loss_curve(run_dir: Path, out_png: Path) -> list[dict]:
    from pointdit.train.log import read_log
    from pointdit.visualize import plot_curve, save_png

    rows = [r for r in read_log(run_dir) if "loss" in r]
    if rows:
        save_png(out_png, plot_curve([r["step"] for r in rows], [r["loss"] for r in rows], "training loss"))
    return rows


def _cloud_pictures(pred_dir: Path, out: Path) -> list[Path]:
    from pointdit.predict import read_ply
    from pointdit.visualize import render_point_cloud, save_png

    pics = []
    for ply in sorted(pred_dir.glob("*.ply"))[:4]:
        pts, cols = read_ply(ply)
        pic = np.concatenate(
            [render_point_cloud(pts, cols, 320, 0.0, 0.0), render_point_cloud(pts, cols, 320, 35.0, -20.0)], 1
        )
        pics.append(save_png(out / f"cloud_{ply.stem}.png", pic))
    return pics


def _fmt(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.2f}"


def demo_report(out: Path, cfg: dict, seconds: float) -> str:
    from pointdit.train.log import LossSummary

    out = Path(out)
    pics = out / "pictures"
    pics.mkdir(exist_ok=True)
    log_rows = _loss_curve(out / "run", pics / "loss_curve.png")
    clouds = _cloud_pictures(out / "predict", pics)
    summary = json.loads((out / "eval" / "summary.json").read_text())
    rows = summary["rows"]
    model_rows = [r for r in rows if not r["setting"].startswith("baseline")]
    base = next((r for r in rows if r["setting"].startswith("baseline")), None)

    lines = [
        "# PointDiT toolkit demo",
        "",
        f"Built-in procedural data, tiny model on the CPU; whole pipeline in {seconds / 60:.1f} minutes "
        f"(settings: {json.dumps(cfg)}).",
        "",
        "## Data",
        "",
        "`datakit synth` -> `datakit convert procedural` (Ray) -> `datakit mix manifests/demo.yaml`. "
        "Preview of converted samples (rgb | depth | points as RGB | valid/sky):",
        "",
        "![preview](preview.png)",
        "",
        "## Training",
        "",
    ]
    summary = LossSummary.of(log_rows)  # the definition the demo's log line uses too
    if summary:
        sps = np.median([r["samples_per_s"] for r in log_rows])
        lines += [
            f"{summary.steps} steps; {summary.text()}; median {sps:.1f} samples/s on this CPU.",
            "",
            "![loss curve](pictures/loss_curve.png)",
            "",
        ]
    train_pics = sorted((out / "run" / "pictures").glob("step_*.png"))
    if train_pics:
        rel = train_pics[-1].relative_to(out)
        lines += [
            "Predictions (EMA, 1 step) beside ground truth during training (rgb | GT z | predicted z | error):",
            "",
            f"![training predictions]({rel})",
            "",
        ]
    lines += [
        "## Held-out evaluation",
        "",
        "MoGe-style affine alignment, metrics x100 (Rel lower is better, delta1 higher is better).",
        "",
        "| setting | Rel^p | delta1^p | Rel^d | delta1^d | ms/image |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        ms = r.get("ms_per_image")
        ms_s = "-" if ms is None or (isinstance(ms, float) and math.isnan(ms)) else f"{ms:.1f}"
        lines.append(
            f"| {r['setting']} | {_fmt(r.get('avg/rel_p'))} | {_fmt(r.get('avg/delta1_p'))} | "
            f"{_fmt(r.get('avg/rel_d'))} | {_fmt(r.get('avg/delta1_d'))} | {ms_s} |"
        )
    lines.append("")
    if base and model_rows:
        best = min(model_rows, key=lambda r: r.get("avg/rel_p", float("inf")))
        d_rel = 100 * (base["avg/rel_p"] - best["avg/rel_p"])
        d_d1 = 100 * (best["avg/delta1_p"] - base["avg/delta1_p"])
        beats = d_rel > 0 and d_d1 > 0
        lines += [
            f"Against the trivial baseline (a fronto-parallel plane through the true pixel rays, aligned the same "
            f"way), the best setting ({best['setting']}) {'beats' if beats else 'does NOT beat'} it: Rel^p "
            f"{_fmt(best['avg/rel_p'])} vs {_fmt(base['avg/rel_p'])} ({d_rel:+.2f} points), delta1^p "
            f"{_fmt(best['avg/delta1_p'])} vs {_fmt(base['avg/delta1_p'])} ({d_d1:+.2f} points).",
            "",
        ]
    for pic in sorted((out / "eval").glob("*_best3_worst3.png")):
        lines += [
            f"Best three and worst three held-out samples by Rel^p ({pic.stem.split('_best')[0]}; "
            "rgb | GT z | aligned predicted z | error):",
            "",
            f"![eval]({pic.relative_to(out)})",
            "",
        ]
    lines += [
        "## Prediction",
        "",
        "`pointdit predict` wrote PLY point clouds, depth pictures and .npz arrays to "
        "`predict/`. Renders of the clouds (camera view, then rotated 35 degrees):",
        "",
    ]
    for pic in clouds:
        lines += [f"![cloud]({pic.relative_to(out)})", ""]
    for depth in sorted((out / "predict").glob("*_depth.png"))[:4]:
        lines += [f"![depth]({depth.relative_to(out)})", ""]
    return "\n".join(lines)
