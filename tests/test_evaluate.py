"""`pointdit eval` end to end on tiny converted benchmarks: tables in the paper's layout, the weighted Avg, the
plane baseline, resume, per-sample noise, sampler equivalence and checkpoint loading."""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pointdit.evaluate import runner as ev
from pointdit.evaluate.runner import EvalConfig, EvalReport, Setting, run_evaluation

RES = 16
# sizes differ so that a sample-weighted mean differs from a plain mean over benchmarks
SIZES = {"booster": 2, "hammer": 3, "kitti": 2, "diode": 3, "ibims1": 2, "nyuv2": 1, "eth3d": 2}


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny matmuls on a shared 2-core machine: several intra-op threads make them ~10x slower, not faster."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_checkpoint(
    run_dir: Path, resolution: int = RES, seed: int = 0, flow=None
) -> tuple[Path, torch.nn.Module]:
    """A tiny model with perturbed weights saved as a training checkpoint; returns (path, model with EMA-1)."""
    from pointdit.model.configs import get_config
    from pointdit.model.network import build_model
    from pointdit.train.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    m = build_model(get_config("tiny", resolution=resolution))
    with torch.no_grad():
        for p in m.trainable_parameters():
            p.add_(0.02 * torch.randn_like(p))
    ema = {n: p.detach().clone() for n, p in m.trainable_named_parameters()}
    raw = {k: v + 0.05 * torch.randn_like(v) for k, v in m.trainable_state_dict().items()}
    path = save_checkpoint(
        run_dir,
        {
            "model": raw,
            "ema1": ema,
            "ema2": ema,
            "optimizer": {},
            "step": 0,
            "loader": {},
            "rng": {},
            "config": {"flow": asdict(flow)} if flow is not None else {},
            "model_config": m.config.to_dict(),
        },
    )
    return path, m.eval()


def convert_tree(raw: Path, out: Path, limit: int | None = None) -> Path:
    from datakit.convert.engine import ConvertConfig, convert

    convert(ConvertConfig("procedural", raw, out, use_ray=False, progress=False, limit=limit))
    return out


def flag_as_benchmark(out: Path, name: str) -> Path:
    """Give a converted tree's rows the evaluation flags the benchmark converter called ``name`` writes
    (``bench_meta``: ``bf1`` true on HAMMER, iBims-1, Booster): the procedural trees stand in for the seven
    benchmarks, so they carry what their namesakes' data would. The schema metadata is kept."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from datakit.sources._benchmarks import bench_meta

    path = out / "manifest.parquet"
    table = pq.read_table(path)
    flags = bench_meta(name, 0.0, math.inf)
    metas = [
        json.dumps({**json.loads(m), **flags}, sort_keys=True) for m in table.column("meta_json").to_pylist()
    ]
    table = table.set_column(
        table.schema.get_field_index("meta_json"), "meta_json", pa.array(metas, pa.string())
    )
    from datakit.format.manifest import write_table_at  # the edited rows get a checksum of their own

    write_table_at(path, table)
    return out


def eval_inputs(s, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference pixels of one Sample (read back by ``datakit.iter_samples``): the evaluation transform applied
    by ``augment_sample`` (shorter side to S, centre crop, nearest for points and masks), independently of the
    loader's batch code that ``pointdit.evaluate.runner`` reads through."""
    import datakit

    mask = datakit.encode_mask(s.valid, s.sky)
    image, points, mask, _ = datakit.augment_sample(
        s.image, s.points, mask, resolution, datakit.AugmentConfig.none(), rng=None
    )
    valid, _sky = datakit.decode_mask(mask)
    return image, points.astype(np.float32), valid


def write_spec(path: Path, names: list[str]) -> Path:
    lines = ["name: tiny-eval", "weighting: proportional", "datasets:"] + [
        f"  - {{name: {n}}}" for n in names
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Seven converted procedural trees under the paper's benchmark names, a spec listing them out of the
    paper's order, and a checkpoint."""
    from datakit.synth import SynthConfig, write_raw

    base = tmp_path_factory.mktemp("eval")
    write_raw(base / "raw", SynthConfig(n=3, size=40, seed=0), progress=False)
    root = base / "shards"
    for name, n in SIZES.items():
        flag_as_benchmark(convert_tree(base / "raw", root / name, limit=n), name)
    spec = write_spec(base / "eval.yaml", list(SIZES))
    ckpt, model = make_checkpoint(base / "run")
    return {"base": base, "root": root, "spec": spec, "ckpt": ckpt, "model": model}


@pytest.fixture(scope="module")
def full_run(world):
    cfg = EvalConfig(
        checkpoint=str(world["ckpt"]),
        mixture=str(world["spec"]),
        root=str(world["root"]),
        resolution=RES,
        steps=(1, 2),
        out=str(world["base"] / "report"),
        device="cpu",
        batch_size=2,
        baseline=True,
        progress=False,
    )
    return cfg, run_evaluation(cfg)


# ------------------------------------------------------------------------------------------------ end to end


def test_every_benchmark_evaluates_end_to_end(full_run):
    cfg, report = full_run
    out = Path(cfg.out)
    assert [r["benchmark"] for r in report.benchmarks()] == list(ev.PAPER_ORDER)
    for res in report.results:
        name = res["benchmark"]
        assert (out / "benchmarks" / f"{name}.json").is_file()
        assert (out / f"{name}_best3_worst3.png").is_file()
        assert res["n"] == SIZES[name] and res["skipped_too_few_valid"] == 0
        assert res["bf1"] is (name in ("hammer", "ibims1", "booster"))
        assert set(res["settings"]) == {"zeros-1step", "zeros-2step", "baseline-plane"}
        for rec in res["per_sample"]:
            for s in res["settings"]:
                scores = rec[s]
                assert set(scores) == set(ev.METRIC_KEYS) | ({"bf1"} if res["bf1"] else set())
                assert all(math.isfinite(v) for v in scores.values())
                assert 0 <= scores["delta1_p"] <= 1 and scores["rel_p"] >= 0
        assert all(v is not None and v > 0 for v in res["ms_per_image"].values())
    for f in ("report.md", "summary.json", "summary.csv", "per_sample.csv"):
        assert (out / f).is_file()
    csv_lines = (out / "per_sample.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + sum(SIZES.values()) * 3


def test_scores_match_metrics_on_the_eval_transform(full_run, world):
    """A per-sample score is evaluate_sample of the model's 1-step zeros prediction on the centre crop."""
    import datakit
    from pointdit.evaluate.metrics import evaluate_sample
    from pointdit.model.flow import sample

    cfg, report = full_run
    res = next(r for r in report.results if r["benchmark"] == "hammer")
    s = next(iter(datakit.iter_samples(str(world["root"] / "hammer" / "manifest.parquet"))))
    image, gt, valid = eval_inputs(s, RES)
    assert image.shape == (RES, RES, 3) and gt.shape == (RES, RES, 3)
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    pred = sample(world["model"], x, steps=1, init="zeros")[0].permute(1, 2, 0).numpy()
    want = evaluate_sample(pred, gt, valid, compute_bf1=True)
    got = res["per_sample"][0]["zeros-1step"]
    assert res["per_sample"][0]["id"] == s.sample_id
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-5, abs=1e-7)


def test_weighted_average_is_the_pooled_sample_mean(full_run):
    cfg, report = full_run
    for row in report.rows():
        name = {s.label: s.name for s in cfg.settings()}[row["setting"]]
        for m in ("rel_p", "delta1_d"):
            vals = [rec[name][m] for res in report.results for rec in res["per_sample"]]
            assert row[f"avg/{m}"] == pytest.approx(np.mean(vals), rel=1e-12)
        bf = [rec[name]["bf1"] for res in report.results if res["bf1"] for rec in res["per_sample"]]
        assert row["avg/bf1"] == pytest.approx(np.mean(bf), rel=1e-12)
        assert row["avg/n"] == sum(SIZES.values())


def _fake_result(name: str, n: int, rel: float, bf1: bool = False) -> dict:
    summary = {
        "zeros-1step": {
            "n": n,
            "counts": {m: n for m in ev.METRIC_KEYS},
            "rel_p": rel,
            "delta1_p": 0.9,
            "rel_d": rel / 2,
            "delta1_d": 0.95,
        }
    }
    if bf1:
        summary["zeros-1step"].update(bf1=0.1 * n)
        summary["zeros-1step"]["counts"]["bf1"] = n
    return {
        "benchmark": name,
        "display": ev.DISPLAY_NAMES.get(name, name),
        "n": n,
        "bf1": bf1,
        "summary": summary,
        "ms_per_image": {"1": 10.0 * n},
        "settings": ["zeros-1step"],
        "per_sample": [],
    }


def test_weighted_average_by_hand():
    """Two benchmarks of 2 and 6 samples: Avg = (2 a + 6 b) / 8, not (a + b) / 2."""
    rep = EvalReport(
        EvalConfig(checkpoint="x"), [_fake_result("kitti", 2, 0.10), _fake_result("nyuv2", 6, 0.02)]
    )
    (row,) = rep.rows()
    assert row["avg/rel_p"] == pytest.approx((2 * 0.10 + 6 * 0.02) / 8)
    assert row["avg/rel_d"] == pytest.approx((2 * 0.05 + 6 * 0.01) / 8)
    assert row["kitti/rel_p"] == 0.10 and row["nyuv2/rel_p"] == 0.02
    assert row["ms_per_image"] == pytest.approx((2 * 20.0 + 6 * 60.0) / 8)
    assert "avg/bf1" not in row
    md = rep.markdown()
    # points table: KITTI, NYUv2, Avg
    assert "| zeros, 1 step | 10.00 | 90.00 | 2.00 | 90.00 | 4.00 | 90.00 |" in md
    rep = EvalReport(
        EvalConfig(checkpoint="x"),
        [
            _fake_result("hammer", 2, 0.1, True),
            _fake_result("kitti", 6, 0.1),
            _fake_result("booster", 4, 0.1, True),
        ],
    )
    (row,) = rep.rows()
    assert row["avg/bf1"] == pytest.approx((2 * 0.2 + 4 * 0.4) / 6)  # over the BF1 benchmarks only


def _table(md: str, title_start: str) -> list[list[str]]:
    lines = md.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(f"## {title_start}"))
    rows = []
    for line in lines[i + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_markdown_has_the_paper_layout(full_run):
    cfg, report = full_run
    md = (Path(cfg.out) / "report.md").read_text()
    names = ["DIODE", "KITTI", "NYUv2", "ETH3D", "HAMMER", "iBims-1", "Booster", "Avg"]
    for title, sup, keys in (
        ("Per-dataset point map", "p", ("rel_p", "delta1_p")),
        ("Per-dataset depth map", "d", ("rel_d", "delta1_d")),
    ):
        rows = _table(md, title)
        assert rows[0] == ["Method"] + [c for n in names for c in (f"{n} Rel^{sup} ↓", f"{n} δ1^{sup} ↑")]
        assert [r[0] for r in rows[2:]] == ["zeros, 1 step", "zeros, 2 steps", ev.BASELINE_LABEL]
        data = report.rows()
        for r, row in zip(rows[2:], data):
            order = [b["benchmark"] for b in report.benchmarks()] + ["avg"]
            want = [f"{100 * row[f'{b}/{k}']:.2f}" for b in order for k in keys]
            assert r[1:] == want
    bf = _table(md, "Per-dataset boundary")
    assert bf[0] == ["Method", "HAMMER", "iBims-1", "Booster", "Avg"]
    summary = _table(md, "Summary")
    assert summary[0] == ["Method", "Rel^p ↓", "δ1^p ↑", "Rel^d ↓", "δ1^d ↑", "BF1 ↑", "ms/img"]
    timing = _table(md, "Timing")
    assert timing[0] == ["Sampling steps"] + names[:-1] + ["all"]
    assert [r[0] for r in timing[2:]] == ["1", "2"]  # ms per image per step count, the baseline has none
    for r, k in zip(timing[2:], (1, 2)):
        assert r[1:-1] == [f"{b['ms_per_image'][str(k)]:.1f}" for b in report.benchmarks()]
    samples = _table(md, "Samples")
    assert samples[-1][:2] == ["**Total**", str(sum(SIZES.values()))]
    summary_json = json.loads((Path(cfg.out) / "summary.json").read_text())
    assert summary_json["rows"][0]["avg/rel_p"] == pytest.approx(report.rows()[0]["avg/rel_p"])


# ------------------------------------------------------------------------------------------------ baseline


def _plane_dataset(out: Path, depth: float = 2.5, h: int = 36, w: int = 44) -> Path:
    """One converted dataset whose scenes are single fronto-parallel planes (with a few invalid pixels)."""
    from datakit.format.manifest import manifest_row, write_manifest
    from datakit.format.shards import write_shard
    from datakit.schema import Sample

    rng = np.random.default_rng(3)
    samples = []
    for i, z in enumerate((depth, 0.7 * depth)):
        f, cx, cy = 30.0 + 5 * i, w / 2 + 1.3, h / 2 - 0.7
        v, u = np.mgrid[0:h, 0:w] + 0.5
        points = np.stack([(u - cx) * z / f, (v - cy) * z / f, np.full((h, w), z)], -1).astype(np.float32)
        valid = np.ones((h, w), bool)
        valid[:3, :5] = False
        k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]], np.float32)
        meta = {"dataset": "plane", "scene": f"s{i}", "frame": "0", "camera": "cam0", "source": "synthetic"}
        s = Sample(
            rng.integers(0, 255, (h, w, 3), dtype=np.uint8), points, valid, np.zeros((h, w), bool), k, meta
        )
        samples.append(s.validate().cleaned())
    stored = write_shard(out, "shard_00000", samples)
    write_manifest(out, [manifest_row(s, st) for s, st in zip(samples, stored)], "plane", "1")
    return out


def test_baseline_row_scores_a_plane_scene_perfectly(world, tmp_path):
    plane = _plane_dataset(tmp_path / "plane")
    base = EvalConfig(
        checkpoint=str(world["ckpt"]),
        mixture=str(plane),
        resolution=RES,
        steps=(1,),
        out=str(tmp_path / "r1"),
        device="cpu",
        progress=False,
        bf1_everywhere=True,
    )
    rows = run_evaluation(base).rows()
    assert [r["setting"] for r in rows] == ["zeros, 1 step"]  # no baseline unless asked
    rows = run_evaluation(replace(base, baseline=True, out=str(tmp_path / "r2"))).rows()
    b = next(r for r in rows if r["setting"] == ev.BASELINE_LABEL)
    assert b["ms_per_image"] is None
    assert b["avg/rel_p"] < 1e-6 and b["avg/rel_d"] < 1e-6
    assert b["avg/delta1_p"] == 1.0 and b["avg/delta1_d"] == 1.0
    assert b["plane/n"] == 2


def test_plane_baseline_is_the_gt_rays_at_depth_one():
    rng = np.random.default_rng(0)
    gt = np.concatenate([rng.normal(size=(5, 6, 2)), rng.uniform(1, 4, (5, 6, 1))], -1)
    valid = rng.random((5, 6)) > 0.3
    plane = ev.plane_baseline(gt, valid)
    np.testing.assert_allclose(plane[valid][:, 2], 1.0)
    np.testing.assert_allclose(plane[valid] * gt[valid][:, 2:], gt[valid], rtol=1e-6)
    assert not plane[~valid].any()


# ------------------------------------------------------------------------------------------------ resume


def test_resume_reuses_and_a_changed_config_recomputes(world, tmp_path, monkeypatch):
    spec = write_spec(tmp_path / "two.yaml", ["kitti", "nyuv2"])
    cfg = EvalConfig(
        checkpoint=str(world["ckpt"]),
        mixture=str(spec),
        root=str(world["root"]),
        resolution=RES,
        steps=(1,),
        out=str(tmp_path / "rep"),
        device="cpu",
        progress=False,
    )
    first = run_evaluation(cfg)
    real = ev.evaluate_benchmark

    def fail(*a, **k):
        raise AssertionError("recomputed a finished benchmark")

    monkeypatch.setattr(ev, "evaluate_benchmark", fail)
    monkeypatch.setattr(ev, "load_model_from_checkpoint", fail)  # nothing to compute: no model is even loaded
    second = run_evaluation(cfg)
    assert second.rows() == first.rows()
    assert (Path(cfg.out) / "report.md").read_text() == first.markdown() + "\n"

    for changed in (
        replace(cfg, steps=(2,)),
        replace(cfg, limit=1),
        replace(cfg, resolution=24),
        replace(cfg, use_ema=False),
    ):
        with pytest.raises(AssertionError, match="recomputed"):
            run_evaluation(changed)

    # per benchmark: adding one to the spec computes only the new one
    calls = []

    def counting(model, bench, *a, **k):
        calls.append(bench.name)
        return real(model, bench, *a, **k)

    monkeypatch.undo()
    monkeypatch.setattr(ev, "evaluate_benchmark", counting)
    spec3 = write_spec(tmp_path / "three.yaml", ["kitti", "nyuv2", "booster"])
    run_evaluation(replace(cfg, mixture=str(spec3)))
    assert calls == ["booster"]
    # a damaged result file is recomputed, not trusted
    (Path(cfg.out) / "benchmarks" / "kitti.json").write_text("{not json")
    run_evaluation(replace(cfg, mixture=str(spec3)))
    assert calls == ["booster", "kitti"]


def test_missing_benchmarks_are_named_together(world, tmp_path):
    spec = write_spec(tmp_path / "s.yaml", ["kitti", "nope1", "nope2"])
    with pytest.raises(FileNotFoundError, match=r"nope1.*\n.*nope2"):
        ev.resolve_benchmarks(str(spec), str(world["root"]))
    with pytest.raises(ValueError, match="--root"):
        ev.resolve_benchmarks(str(spec), None)


def test_a_mixture_parquet_is_split_into_its_benchmarks(world, tmp_path):
    from datakit.load.mixture import build_mixture

    spec = write_spec(tmp_path / "s.yaml", ["hammer", "kitti"])
    mix = build_mixture(spec, world["root"], tmp_path / "mix.parquet")
    benches = ev.resolve_benchmarks(str(mix), None)
    assert [(b.name, b.component, b.bf1) for b in benches] == [
        ("hammer", "hammer", True),
        ("kitti", "kitti", False),
    ]
    assert [ev.benchmark_size(b) for b in benches] == [SIZES["hammer"], SIZES["kitti"]]
    rows = ev.benchmark_rows(benches[1])
    assert rows.tolist() == list(range(SIZES["hammer"], SIZES["hammer"] + SIZES["kitti"]))
    ids = [i for batch in ev.eval_stream(benches[1], RES, 2, rows) for i in batch["id"]]
    import datakit

    assert ids == [
        s.sample_id for s in datakit.iter_samples(str(world["root"] / "kitti" / "manifest.parquet"))
    ]


# ------------------------------------------------------------------------------------------------ sampling


def test_sample_from_is_flow_sample(world):
    from pointdit.model.flow import FlowConfig, sample

    model = world["model"]
    x = torch.rand(2, 3, RES, RES, generator=torch.Generator().manual_seed(0))
    for cfg in (FlowConfig(), FlowConfig(prediction="v")):
        for k in (1, 2, 3):
            want = sample(model, x, steps=k, init="zeros", cfg=cfg)
            got = ev.sample_from(model, x, torch.zeros(2, 3, RES, RES), k, cfg)
            torch.testing.assert_close(got, want, rtol=0, atol=0)
            want = sample(
                model, x, steps=k, init="noise", generator=torch.Generator().manual_seed(5), cfg=cfg
            )
            z0 = torch.randn(2, 3, RES, RES, generator=torch.Generator().manual_seed(5))
            torch.testing.assert_close(ev.sample_from(model, x, z0, k, cfg), want, rtol=0, atol=0)


def test_noise_is_per_sample_not_per_batch(world, tmp_path):
    a = ev.sample_noise_for("ds/a/cam/0", 1, 8)
    assert torch.equal(a, ev.sample_noise_for("ds/a/cam/0", 1, 8))
    assert not torch.equal(a, ev.sample_noise_for("ds/a/cam/0", 2, 8))
    assert not torch.equal(a, ev.sample_noise_for("ds/b/cam/0", 1, 8))
    bench = ev.resolve_benchmarks(str(world["root"] / "diode"), None)[0]
    cfg = EvalConfig(checkpoint="x", resolution=RES, steps=(2,), init="noise", seeds=(1, 2), progress=False)
    dev = torch.device("cpu")
    one = ev.evaluate_benchmark(world["model"], bench, replace(cfg, batch_size=1), dev)
    three = ev.evaluate_benchmark(world["model"], bench, replace(cfg, batch_size=3), dev)
    for r1, r3 in zip(one["per_sample"], three["per_sample"]):
        for s in ("noise-2step-seed1", "noise-2step-seed2"):
            for k, v in r1[s].items():
                assert r3[s][k] == pytest.approx(v, rel=1e-6, abs=1e-9)
    assert one["per_sample"][0]["noise-2step-seed1"] != one["per_sample"][0]["noise-2step-seed2"]
    rows = EvalReport(cfg, [one]).rows()
    labels = [r["setting"] for r in rows]
    assert labels == ["noise seed 1, 2 steps", "noise seed 2, 2 steps", "noise mean of seeds 1, 2, 2 steps"]
    assert rows[2]["avg/rel_p"] == pytest.approx((rows[0]["avg/rel_p"] + rows[1]["avg/rel_p"]) / 2)


def test_settings_and_config_validation():
    cfg = EvalConfig(checkpoint="x", steps=(1, 2), init="noise", seeds=(1, 2, 3), baseline=True)
    names = [s.name for s in cfg.settings()]
    assert names[:3] == ["noise-1step-seed1", "noise-1step-seed2", "noise-1step-seed3"] and len(names) == 7
    assert names[-1] == "baseline-plane"
    assert [s.name for s in EvalConfig(checkpoint="x", seeds=(4, 5)).settings()] == ["zeros-1step"]
    assert Setting("zeros", 3, 0).label == "zeros, 3 steps"
    for bad, message in (
        (dict(init="ones"), "init='ones': expected one of 'zeros', 'noise'"),
        (dict(steps=(0,)), "steps=(0,): expected a list of integers, each >= 1"),
        (dict(steps=()), "steps=(): expected at least one"),
        (dict(init="noise", seeds=()), "seeds=(): expected at least one seed"),
        (dict(batch_size=0), "batch_size=0: expected an integer >= 1"),
        (dict(precision="fp8"), "precision='fp8': expected one of 'bf16', 'fp32'"),
        (dict(limit=0), "limit=0: expected an integer >= 1 or null"),
        (dict(max_norm=0.0), "max_norm=0.0: expected a number > 0 or inf or null"),
        (dict(max_norm=float("nan")), "max_norm=nan: expected a number > 0"),
    ):
        with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
            EvalConfig(checkpoint="x", **bad).validate()
    EvalConfig(checkpoint="x", max_norm=float("inf"), limit=2).validate()  # inf filters nothing, as before


# ------------------------------------------------------------------------------------------------ loading


def test_loading_uses_ema_weights_resolution_and_flow_config(tmp_path):
    from pointdit.loading import flow_config_from_state, load_model_from_checkpoint
    from pointdit.model.flow import FlowConfig

    path, model = make_checkpoint(tmp_path / "run", flow=FlowConfig(prediction="v", t_eps=0.1))
    loaded, state = load_model_from_checkpoint(path, device="cpu")
    for (n, p), (_, q) in zip(loaded.trainable_named_parameters(), model.trainable_named_parameters()):
        assert torch.equal(p, q), n
    raw, _ = load_model_from_checkpoint(tmp_path / "run", device="cpu", use_ema=False)  # a run dir works too
    assert not torch.equal(raw.final_layer.linear.weight, model.final_layer.linear.weight)
    big, _ = load_model_from_checkpoint(path, resolution=48, device="cpu")
    assert big.grid == (6, 6)
    flow = flow_config_from_state(state)
    assert (flow.prediction, flow.t_eps) == ("v", 0.1)
    with pytest.raises(ValueError, match="multiple"):
        load_model_from_checkpoint(path, resolution=30, device="cpu")
    with pytest.raises(FileNotFoundError):
        load_model_from_checkpoint(tmp_path / "nothing.pt", device="cpu")


def test_cli_eval(world, tmp_path, capsys):
    from pointdit.cli import main

    out = tmp_path / "rep"
    args = [
        "eval",
        "--checkpoint",
        str(world["ckpt"]),
        "--mixture",
        str(world["root"] / "hammer"),
        "--resolution",
        str(RES),
        "--steps",
        "1",
        "3",
        "--limit",
        "2",
        "--out",
        str(out),
        "--device",
        "cpu",
        "--quiet",
    ]
    assert main(args) == 0
    res = json.loads((out / "benchmarks" / "procedural.json").read_text())
    assert res["n"] == 2 and res["settings"] == ["zeros-1step", "zeros-3step"]
    assert "Table 7 layout" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------------ the data path


def test_the_eval_stream_gives_the_reference_pixels_in_the_rows_order(world):
    """Evaluation reads through PointMapStream(train=False): its batches hold exactly the evaluation transform of
    each stored sample (uint8 image, float16 points that widen to the stored values, valid), in the order of
    the rows asked for, the first ``limit`` of them."""
    import datakit

    bench = ev.resolve_benchmarks(str(world["root"] / "diode"), None)[0]
    samples = list(datakit.iter_samples(str(bench.manifest)))
    rows = ev.benchmark_rows(bench)
    assert rows.tolist() == list(range(SIZES["diode"])) and ev.benchmark_rows(bench, 2).tolist() == [0, 1]
    for order in ([0, 1, 2], [2, 0]):
        batches = list(ev.eval_stream(bench, RES, 2, np.array(order)))
        assert [len(b["id"]) for b in batches] == [2] * (len(order) // 2) + [1] * (len(order) % 2)
        got = [(b, j) for b in batches for j in range(len(b["id"]))]
        assert [b["id"][j] for b, j in got] == [samples[r].sample_id for r in order]
        for (b, j), r in zip(got, order):
            assert b["image"].dtype == torch.uint8 and b["points"].dtype == torch.float16
            image, gt, valid = eval_inputs(samples[r], RES)
            np.testing.assert_array_equal(b["image"][j].permute(1, 2, 0).numpy(), image)
            np.testing.assert_array_equal(b["points"][j].float().permute(1, 2, 0).numpy(), gt)
            np.testing.assert_array_equal(b["valid"][j].numpy(), valid)
    from datakit import PointMapStream

    with pytest.raises(ValueError, match=r"rows out of range \[7\]"):
        PointMapStream(bench.manifest, RES, train=False, rows=[0, 7])
    with pytest.raises(ValueError, match="train=True"):
        PointMapStream(bench.manifest, RES, train=True, rows=[0])


def _flagged_dataset(out: Path, name: str, flags: list[bool | None]) -> Path:
    """Coordinate samples whose meta carries ``bf1`` as given (None: no flag, as a training set has)."""
    from tests.fixtures.shards import coord_sample, write_dataset

    samples = []
    for i, flag in enumerate(flags):
        s = coord_sample(name, i)
        if flag is not None:
            s.meta["bf1"] = flag
        samples.append(s)
    return write_dataset(out, name, len(samples), samples=samples)


def test_bf1_comes_from_the_data_not_the_name(world, tmp_path):
    # a dataset called "kitti" whose data asks for BF1 gets it; one called "hammer" without the flag does not
    kitti = _flagged_dataset(tmp_path / "kitti", "kitti", [True, True])
    hammer = _flagged_dataset(tmp_path / "hammer", "hammer", [None, None])
    assert [(b.name, b.bf1) for b in ev.resolve_benchmarks(str(kitti), None)] == [("kitti", True)]
    assert [(b.name, b.bf1) for b in ev.resolve_benchmarks(str(hammer), None)] == [("hammer", False)]
    spec = write_spec(tmp_path / "s.yaml", ["kitti", "hammer"])
    assert [b.bf1 for b in ev.resolve_benchmarks(str(spec), str(tmp_path))] == [True, False]
    from datakit.load.mixture import build_mixture

    mix = build_mixture(spec, tmp_path, tmp_path / "mix.parquet")
    assert [(b.component, b.bf1) for b in ev.resolve_benchmarks(str(mix), None)] == [
        ("kitti", True),
        ("hammer", False),
    ]
    mixed = _flagged_dataset(tmp_path / "mixed", "booster", [True, None, False])
    with pytest.raises(ValueError, match=r"1 rows have meta bf1 = true and 2 do not"):
        ev.resolve_benchmarks(str(mixed), None)
    # the flag decides what is scored; bf1_everywhere overrides it
    cfg = EvalConfig(
        checkpoint=str(world["ckpt"]),
        mixture=str(hammer),
        resolution=RES,
        out=str(tmp_path / "r"),
        device="cpu",
        progress=False,
    )
    res = run_evaluation(cfg).results[0]
    assert not res["bf1"] and "bf1" not in res["per_sample"][0]["zeros-1step"]
    res = run_evaluation(replace(cfg, out=str(tmp_path / "r2"), bf1_everywhere=True)).results[0]
    assert res["bf1"] and "bf1" in res["per_sample"][0]["zeros-1step"]
    res = run_evaluation(replace(cfg, mixture=str(kitti), out=str(tmp_path / "r3"))).results[0]
    assert res["bf1"] and "bf1" in res["per_sample"][0]["zeros-1step"]


def test_unreadable_samples_are_counted_and_named_not_scored(world, tmp_path):
    from tests.fixtures.shards import corrupt_shard, write_dataset

    ds = write_dataset(tmp_path / "kitti", "kitti", 7, shard_size=3)
    corrupt_shard(ds, "shard_00001")  # rows 3, 4, 5
    cfg = EvalConfig(
        checkpoint=str(world["ckpt"]),
        mixture=str(ds),
        resolution=RES,
        out=str(tmp_path / "r"),
        device="cpu",
        batch_size=2,
        progress=False,
    )
    res = run_evaluation(cfg).results[0]
    assert res["skipped_unreadable"] == 3 and res["n"] == 4
    assert [r["row"] for r in res["per_sample"]] == [0, 1, 2, 6]
    assert [r["id"] for r in res["per_sample"]][-1].endswith("00006")
    assert (
        "Unreadable samples, not counted above (`datakit verify` names them): KITTI 3."
        in (Path(cfg.out) / "report.md").read_text()
    )
    assert (
        json.loads((Path(cfg.out) / "summary.json").read_text())["benchmarks"]["kitti"]["skipped_unreadable"]
        == 3
    )


def test_best_and_worst_are_chosen_by_rel_p_without_repeats():
    from pointdit.evaluate.pictures import choose_best_worst

    recs = [{"row": i, "id": f"s{i}", "a": {"rel_p": rel}} for i, rel in enumerate([0.5, 0.1, 0.9, 0.3, 0.7])]
    recs.append({"row": 5, "id": "s5", "a": None})  # not scored: never chosen
    got = choose_best_worst(recs, "a", k=2)
    assert [(kind, rank, row) for kind, rank, _rel, row, _id in got] == [
        ("best", 1, 1),
        ("best", 2, 3),
        ("worst", 1, 2),
        ("worst", 2, 4),
    ]
    assert [row for _, _, _, row, _ in choose_best_worst(recs[:3], "a", k=2)] == [1, 0, 2]
