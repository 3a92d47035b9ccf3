"""The paper's Table 3 comparisons that a CPU can afford, on procedural data (slow; not run in CI).

Arms (same data, model, budget and seed; only the flow objective differs):
  paper      x-prediction, v-loss, t = 0 with probability 0.1, relative loss (the paper's recipe)
  v_pred     the network predicts v instead of x (ablation a)
  no_t0      no t = 0 override (p_zero = 0)
  regress    deterministic regression: t = 0 and no noise (a plain regressor with the same network)
Each arm is evaluated on held-out scenes at 1-4 Euler steps from zeros; the paper arm also from noise
(3 seeds). The table (Rel/delta1 for points and depth, BF1 on every image) goes to ablate-out/ablation.md.

    .venv/bin/python -m pipelines.ablate [--steps 1500] [--out ablate-out]
It reuses the demo's shards when they exist (run `make demo` first) and otherwise builds them.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

ARMS: dict[str, list[str]] = {
    "paper": [],
    "v_pred": ["flow.prediction=v"],
    "no_t0": ["flow.p_zero=0.0"],
    "regress": ["flow.deterministic=true"],
}
ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="ablate-out")
    ap.add_argument("--demo-out", default="demo-out")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--arms", nargs="+", default=list(ARMS))
    args = ap.parse_args(argv)

    from pipelines.demo import DemoConfig, run
    from pointdit.evaluate.runner import EvalConfig, run_evaluation
    from pointdit.train.config import load_config
    from pointdit.train.trainer import train

    demo = Path(args.demo_out)
    if not (demo / "mixture.parquet").exists() or not (demo / "shards" / "procedural_eval").exists():
        run(DemoConfig(out=str(demo)))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for arm in args.arms:
        run_dir = out / arm
        ckpt = run_dir / "checkpoints" / "last.pt"
        if not ckpt.exists():
            overrides = [
                f"data.source={demo / 'mixture.parquet'}",
                f"run.out={run_dir}",
                f"run.max_steps={args.steps}",
                "log.image_every=0",
                *ARMS[arm],
            ]
            print(f"[ablate] training arm {arm}: {' '.join(ARMS[arm]) or 'paper recipe'}")
            train(load_config(ROOT / "configs" / "tiny.yaml", overrides))
        inits = [("zeros", (0,))] + ([("noise", (1, 2, 3))] if arm == "paper" else [])
        for init, seeds in inits:
            rep = run_evaluation(
                EvalConfig(
                    checkpoint=str(ckpt),
                    mixture=str(demo / "shards" / "procedural_eval"),
                    resolution=64,
                    steps=(1, 2, 3, 4),
                    init=init,
                    seeds=seeds,
                    out=str(out / f"eval_{arm}_{init}"),
                    device="cpu",
                    batch_size=8,
                    bf1_everywhere=True,
                    progress=False,
                )
            )
            for r in rep.rows():
                rows.append({"arm": arm, **r})
    lines = [
        "# Ablations on procedural data (tiny model, CPU, same budget per arm)",
        "",
        f"{args.steps} training steps per arm; held-out procedural scenes; metrics x100.",
        "",
        "| arm | setting | Rel^p | delta1^p | Rel^d | delta1^d | BF1 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]

    def f(v):
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.2f}"

    for r in rows:
        lines.append(
            f"| {r['arm']} | {r['setting']} | {f(r.get('avg/rel_p'))} | {f(r.get('avg/delta1_p'))} | "
            f"{f(r.get('avg/rel_d'))} | {f(r.get('avg/delta1_d'))} | {f(r.get('avg/bf1'))} |"
        )
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    (out / "ablation.json").write_text(json.dumps(rows, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
