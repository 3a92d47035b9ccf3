"""Mixture specs and mixture parquets: the paper's tables, validation, building, missing datasets, summaries."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import datakit
from datakit.cli import main as cli_main
from datakit.load.mixture import (
    SpecError,
    build_mixture,
    epoch_size_of,
    load_spec,
    mixture_metadata,
    parse_spec,
    summarize_mixture,
)
from tests.fixtures.shards import write_dataset

MANIFESTS = Path(__file__).resolve().parents[1] / "manifests"

TABLE5 = {  # paper, appendix A.1, Table 5: (samples, weight)
    "hypersim": (70647, 0.12),
    "vkitti2": (42520, 0.14),
    "urbansyn": (7539, 0.05),
    "synscapes": (25000, 0.09),
    "tartanair": (306637, 0.10),
    "omniworld_game": (1024252, 0.19),
    "eden": (368663, 0.05),
    "irs": (39342, 0.02),
    "dynamic_replica": (150900, 0.03),
    "mvs_synth": (12000, 0.06),
    "tartanground": (4170178, 0.15),
}
TABLE6 = {"diode": 771, "kitti": 652, "nyuv2": 654, "eth3d": 454, "hammer": 775, "ibims1": 100, "booster": 38}


def test_shipped_specs_match_the_paper() -> None:
    s1 = load_spec(MANIFESTS / "stage1.yaml")
    assert [(d.name, d.weight, d.paper_samples) for d in s1.datasets] == [("scenenet", 1.0, 5359500)]
    assert s1.resolution == 256
    s2 = load_spec(MANIFESTS / "stage2.yaml")
    assert {d.name: (d.paper_samples, d.weight) for d in s2.datasets} == TABLE5
    assert sum(d.paper_samples for d in s2.datasets) == 6217678 and s2.resolution == 512
    assert abs(sum(d.weight for d in s2.datasets) - 1.0) < 1e-12
    ev = load_spec(MANIFESTS / "eval.yaml")
    assert {d.name: d.paper_samples for d in ev.datasets} == TABLE6 and ev.weighting == "proportional"
    for spec in (s1, s2, ev):
        assert "probability" in spec.weight_meaning or "proportional" in spec.weight_meaning
    # the names are the converters' names, so `datakit convert NAME --out SHARDS/NAME` lines up with the spec
    from datakit.sources import available_sources

    known = set(available_sources())
    for spec in (s1, s2):
        missing = {d.name for d in spec.datasets} - known
        assert not missing, f"spec names without a converter: {missing}"


@pytest.mark.parametrize(
    "doc, message",
    [
        (
            {"name": "m", "datasets": [{"name": "a", "weight": 0.5}, {"name": "b", "weight": 0.4}]},
            "sum to 0.9",
        ),
        ({"name": "m", "datasets": [{"name": "a", "weight": 1.0, "wieght": 2}]}, "unknown keys"),
        (
            {"name": "m", "datasets": [{"name": "a", "weight": -1.0}, {"name": "b", "weight": 2.0}]},
            r"datasets\[0\] \(a\)\.weight=-1\.0: expected a number > 0",
        ),
        (
            {"name": "m", "datasets": [{"name": "a", "weight": 0.5}, {"name": "a", "weight": 0.5}]},
            "listed twice",
        ),
        ({"name": "m", "datasets": [{"name": "a"}]}, r"weight=None: expected a number > 0"),
        (
            {"name": "m", "weighting": "proportional", "datasets": [{"name": "a", "weight": 1.0}]},
            "takes no weights",
        ),
        ({"name": "m", "datasets": []}, "non-empty"),
        ({"name": "m", "datasets": [{"name": "a", "weight": True}]}, r"weight=True: expected a number > 0"),
        (
            {"name": "m", "resolution": "64", "datasets": [{"name": "a", "weight": 1.0}]},
            r"resolution='64': expected an integer > 0 or null",  # YAML values are not parsed from text
        ),
        (
            {"name": "m", "datasets": [{"name": "a", "weight": 1.0, "paper_samples": -1}]},
            r"datasets\[0\] \(a\)\.paper_samples=-1: expected an integer >= 0 or null",
        ),
        (
            {"name": "a b", "datasets": [{"name": "a", "weight": 1.0}]},
            "name='a b': expected a name of letters",
        ),
        ({"name": "m", "weighting": "uniform", "datasets": []}, "weighting='uniform': expected one of"),
        (
            {"name": "m", "epoch_size": -3, "datasets": [{"name": "a", "weight": 1.0}]},
            r"epoch_size=-3: expected an integer > 0 or null",
        ),
        (
            {"name": "m", "datasets": [{"name": "a", "weight": 1.0, "dir": "../x"}]},
            "dir='../x': expected a relative path",
        ),
    ],
)
def test_spec_validation_names_file_and_entry(doc: dict, message: str) -> None:
    with pytest.raises(SpecError, match=message) as exc:
        parse_spec(doc, "specs/bad.yaml")
    assert "specs/bad.yaml" in str(exc.value)


def _spec(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "spec.yaml"
    p.write_text(text)
    return p


SPEC = """
name: tiny
weight_meaning: probability that a draw comes from the dataset
datasets:
  - {name: alpha, weight: 0.6, paper_samples: 40}
  - {name: beta, weight: 0.3, paper_samples: 5}
  - {name: gamma, weight: 0.1, dir: gamma_out}
"""


@pytest.fixture
def shards_root(tmp_path: Path) -> Path:
    root = tmp_path / "shards"
    write_dataset(root / "alpha", "alpha", 12, shard_size=5)
    write_dataset(root / "beta", "beta", 5, height=30, width=20)
    write_dataset(root / "gamma_out", "gamma", 3)
    return root


def test_build_mixture_rows_weights_and_roots(tmp_path: Path, shards_root: Path) -> None:
    out = build_mixture(_spec(tmp_path, SPEC), shards_root, tmp_path / "mix" / "m.parquet")
    t = pq.read_table(out)
    assert t.num_rows == 20
    comp = np.array(t.column("component").to_pylist())
    assert comp.tolist() == ["alpha"] * 12 + ["beta"] * 5 + ["gamma"] * 3
    w = np.array(t.column("weight").to_pylist())
    p = np.array(t.column("prob").to_pylist())
    for name, wd, nd in (("alpha", 0.6, 12), ("beta", 0.3, 5), ("gamma", 0.1, 3)):
        assert np.allclose(w[comp == name], wd) and np.allclose(p[comp == name], wd / nd)
    assert abs(p.sum() - 1.0) < 1e-12  # per-sample probabilities form one distribution
    roots = set(t.column("root").to_pylist())
    assert roots == {str((shards_root / d).resolve()) for d in ("alpha", "beta", "gamma_out")}
    # every mixture row reads back through its root as the very sample of its own dataset
    for i in (0, 13, 19):
        got = datakit.read_sample(str(out), i)
        row = t.slice(i, 1).to_pylist()[0]
        ref_dir = Path(row["root"])
        j = [r["id"] for r in pq.read_table(ref_dir / "manifest.parquet").to_pylist()].index(row["id"])
        ref = datakit.read_sample(str(ref_dir / "manifest.parquet"), j)
        np.testing.assert_array_equal(got.points, ref.points)
        assert got.sample_id == row["id"]
    meta = mixture_metadata(out)
    assert meta["counts"] == {"alpha": 12, "beta": 5, "gamma": 3} and not meta["renormalised"]
    assert epoch_size_of(out) == 20


def test_missing_dataset_is_an_error_unless_allowed(tmp_path: Path, shards_root: Path, capsys) -> None:
    spec = _spec(tmp_path, SPEC.replace("dir: gamma_out", "dir: nowhere"))
    with pytest.raises(FileNotFoundError, match="gamma") as exc:
        build_mixture(spec, shards_root, tmp_path / "m.parquet")
    assert "--allow-missing" in str(exc.value)
    out = build_mixture(spec, shards_root, tmp_path / "m.parquet", allow_missing=True)
    err = capsys.readouterr().err
    assert "renormalised" in err and "gamma" in err
    t = pq.read_table(out)
    comp = np.array(t.column("component").to_pylist())
    w = np.array(t.column("weight").to_pylist())
    assert set(comp.tolist()) == {"alpha", "beta"}
    assert np.allclose(w[comp == "alpha"], 0.6 / 0.9) and np.allclose(w[comp == "beta"], 0.3 / 0.9)
    meta = mixture_metadata(out)
    assert meta["renormalised"] and "gamma" in meta["missing"]
    text = summarize_mixture(out)
    assert "missing" in text and "renormalised" in text


def test_proportional_weighting_and_epoch_size(tmp_path: Path, shards_root: Path) -> None:
    spec = _spec(
        tmp_path,
        "name: ev\nweighting: proportional\nepoch_size: 1000\n"
        "datasets:\n  - {name: alpha}\n  - {name: beta}\n",
    )
    out = build_mixture(spec, shards_root, tmp_path / "ev.parquet")
    t = pq.read_table(out)
    assert np.allclose(t.column("prob").to_numpy(), 1 / 17)  # every sample equally likely
    assert epoch_size_of(out) == 1000


def test_summary_and_cli(tmp_path: Path, shards_root: Path, capsys) -> None:
    spec = _spec(tmp_path, SPEC)
    out = tmp_path / "m.parquet"
    assert cli_main(["mix", str(spec), "--root", str(shards_root), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    lines = {ln.split()[0]: ln.split() for ln in printed.splitlines() if ln.split()}
    # alpha: 12 samples, weight 0.6, p/sample 0.05, 12 expected draws per epoch of 20, 1.0 per sample, 12 / 40
    assert lines["alpha"][1:6] == ["12", "0.6000", "5.000e-02", "12", "1.000"]
    assert " ".join(lines["alpha"]).endswith("12 / 40 (30.0 %)")  # converted against the paper's count
    assert lines["beta"][1:6] == ["5", "0.3000", "6.000e-02", "6", "1.200"]
    assert lines["gamma"][4] == "2"  # 0.1 * 20
    assert cli_main(["inspect", str(out)]) == 0
    assert "alpha" in capsys.readouterr().out
    bad = _spec(tmp_path, SPEC.replace("dir: gamma_out", "dir: nowhere"))
    assert cli_main(["mix", str(bad), "--root", str(shards_root), "--out", str(out)]) == 2
    assert "gamma" in capsys.readouterr().err
