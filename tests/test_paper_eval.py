"""Evaluation protocol choices (issue 14): the prediction's 2.9 norm filter is off by default (MoGe's protocol
scores every GT-valid pixel) and, as ``EvalConfig.max_norm``, drops exactly the pixels it names, counted."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from pointdit.evaluate import runner as ev
from pointdit.evaluate.metrics import evaluate_sample
from pointdit.evaluate.runner import EvalConfig
from pointdit.model.flow import sample
from tests.test_evaluate import eval_inputs

RES = 16


@pytest.fixture(scope="module")
def bench_and_model(tmp_path_factory):
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw
    from pointdit.model.configs import get_config
    from pointdit.model.network import build_model

    base = tmp_path_factory.mktemp("paper_eval")
    write_raw(base / "raw", SynthConfig(n=2, size=40, seed=3), progress=False)
    convert(
        ConvertConfig("procedural", base / "raw", base / "hammer", use_ray=False, progress=False, limit=2)
    )
    torch.manual_seed(0)
    model = build_model(get_config("tiny", resolution=RES)).eval()
    with torch.no_grad():
        for p in model.trainable_parameters():
            p.add_(0.02 * torch.randn_like(p))
        model.final_layer.linear.bias.add_(torch.tensor([0.0, 0.0, 1.0]).repeat(model.patch_size**2))
    bench = ev.resolve_benchmarks(str(base / "hammer"), None)[0]
    return bench, model


def _predictions(bench, model):
    """Per sample: (id, 1-step zeros prediction HxWx3 in the normalised frame, GT points, GT-valid mask)."""
    import datakit

    out = []
    for s in datakit.iter_samples(str(bench.manifest)):
        image, gt, valid = eval_inputs(s, RES)
        x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
        pred = sample(model, x, steps=1, init="zeros")[0].permute(1, 2, 0)
        out.append((s.sample_id, pred, torch.from_numpy(gt), torch.from_numpy(valid)))
    return out


def test_default_scores_every_gt_valid_pixel(bench_and_model):
    """MoGe's protocol: no filter; every GT-valid pixel is scored, however far its prediction lies."""
    bench, model = bench_and_model
    cfg = EvalConfig(checkpoint="x", resolution=RES, progress=False)
    assert cfg.max_norm is None
    preds = _predictions(bench, model)
    norms = torch.cat([p.norm(dim=-1)[v] for _, p, _, v in preds])
    t = float(norms.median())  # a threshold inside the predictions' range: some pixels above it
    assert (norms > t).any() and (norms <= t).any()
    result = ev.evaluate_benchmark(model, bench, cfg, torch.device("cpu"))
    for rec, (sid, pred, gt, valid) in zip(result["per_sample"], preds):
        assert rec["id"] == sid and "filtered_px" not in rec
        want = evaluate_sample(pred, gt, valid, compute_bf1=bench.bf1)
        for k, v in want.items():
            assert rec["zeros-1step"][k] == pytest.approx(float(v), rel=1e-5, abs=1e-7)


def test_max_norm_drops_exactly_the_far_predictions_and_counts_them(bench_and_model):
    bench, model = bench_and_model
    preds = _predictions(bench, model)
    t = float(torch.cat([p.norm(dim=-1)[v] for _, p, _, v in preds]).median())
    cfg = EvalConfig(checkpoint="x", resolution=RES, progress=False, max_norm=t)
    result = ev.evaluate_benchmark(model, bench, cfg, torch.device("cpu"))
    dropped_total = 0
    for rec, (_sid, pred, gt, valid) in zip(result["per_sample"], preds):
        keep = valid & (pred.norm(dim=-1) <= t)
        dropped = int(valid.sum() - keep.sum())
        assert rec["filtered_px"] == {"zeros-1step": dropped}
        dropped_total += dropped
        if int(keep.sum()) < ev.MIN_VALID_PX:
            assert rec["zeros-1step"] is None
            continue
        want = evaluate_sample(pred, gt, keep, compute_bf1=bench.bf1)
        for k, v in want.items():
            assert rec["zeros-1step"][k] == pytest.approx(float(v), rel=1e-5, abs=1e-7)
    assert dropped_total > 0


def test_max_norm_is_part_of_the_fingerprint_and_validated(bench_and_model, tmp_path):
    bench, _ = bench_and_model
    cfg = EvalConfig(checkpoint="x", resolution=RES)
    ckpt = {"file": "x"}
    plain = ev.benchmark_fingerprint(cfg, bench, ckpt)
    assert ev.benchmark_fingerprint(replace(cfg, max_norm=2.9), bench, ckpt) != plain
    with pytest.raises(ValueError, match="max_norm"):
        replace(cfg, max_norm=0.0).validate()
    replace(cfg, max_norm=2.9).validate()
