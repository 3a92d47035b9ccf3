"""Schema validation, shard round trips, the conversion engine (in-process): failures, resume, verify."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import datakit
from datakit.convert import engine as conv
from datakit.format import manifest as mf
from datakit.format.shards import POINTS_RELATIVE_ERROR, write_shard
from datakit.geometry import backproject, intrinsics_from_fov
from datakit.inspect import preview_grid, summarize, verify
from datakit.pictures import label_band
from datakit.schema import Sample, SampleError
from datakit.sources import Discovery, SampleRef, Source, register
from tests.analytic_scene import checker_image, render


@dataclass
class ToyOptions:
    n: int = 10
    broken: str = ""  # comma-separated frame ids that raise on load
    kind: str = "outdoor"


@register
class ToySource(Source):
    """In-memory analytic scenes: a test double for the engine (real converters are tested elsewhere)."""

    name = "_toy"
    description = "test-only analytic scenes"
    Options = ToyOptions

    def check_root(self) -> None:  # no files needed
        pass

    def discover(self) -> Discovery:
        sizes = [(24, 40), (30, 20)]
        refs = [
            SampleRef(
                scene=f"s{i % 3}",
                frame=f"{i:04d}",
                files=(("depth", f"s{i % 3}/{i:04d}.png"),),
                hw=sizes[i % 2],
            )
            for i in range(self.options.n)
        ]
        return Discovery(refs)

    def load(self, ref: SampleRef) -> Sample:
        if ref.frame in self.options.broken.split(","):
            raise OSError(f"{ref.source}: truncated file")
        h, w = ref.hw
        k = intrinsics_from_fov(w, h, 60.0 + int(ref.frame))
        scene = render(k, h, w, self.options.kind)
        z = np.where(scene.sky, 0.0, scene.z)
        return Sample(
            image=checker_image(h, w, int(ref.frame)),
            points=backproject(z, k, "z"),
            valid=~scene.sky,
            sky=scene.sky.copy(),
            intrinsics=k.astype(np.float32),
            meta=self.meta(ref, counters={"toy_px": 1}),
        )


def _cfg(out: Path, **kw) -> conv.ConvertConfig:
    base = {
        "source": "_toy",
        "src": out,
        "out": out / "out",
        "use_ray": False,
        "progress": False,
        "shard_size": 3,
    }
    base.update(kw)
    return conv.ConvertConfig(**base)


def test_sample_validation_names_the_sample() -> None:
    src = ToySource(".")
    s = src.load(src.discover().refs[0])
    s.validate()
    bad = Sample(s.image, s.points, s.valid, s.valid.copy(), s.intrinsics, s.meta)
    with pytest.raises(SampleError, match="_toy/s0/cam0/0000.*overlap"):
        bad.validate()
    nan = s.points.copy()
    nan[s.valid.nonzero()[0][0], s.valid.nonzero()[1][0]] = np.nan
    with pytest.raises(SampleError, match="non-finite"):
        Sample(s.image, nan, s.valid, s.sky, s.intrinsics, s.meta).validate()
    with pytest.raises(SampleError, match="dtype"):
        Sample(s.image, s.points.astype(np.float64), s.valid, s.sky, None, s.meta).validate()
    with pytest.raises(SampleError, match="meta lacks"):
        Sample(s.image, s.points, s.valid, s.sky, None, {"dataset": "x"}).validate()


def test_shard_round_trip_precision(tmp_path: Path) -> None:
    src = ToySource(".")
    samples = [src.load(r).cleaned() for r in src.discover().refs[:4]]
    stored = write_shard(tmp_path, "shard_00000", samples)
    assert {s.group for s in stored} == {"r24x40", "r30x20"}
    rows = [mf.manifest_row(s, st) for s, st in zip(samples, stored)]
    mf.write_manifest(tmp_path, rows, "_toy", "1")
    for i, original in enumerate(samples):
        back = datakit.read_sample(tmp_path / "manifest.parquet", i)
        np.testing.assert_array_equal(back.image, original.image)
        np.testing.assert_array_equal(back.valid, original.valid)
        np.testing.assert_array_equal(back.sky, original.sky)
        err = np.linalg.norm(back.points - original.points, axis=-1)
        norm = np.linalg.norm(original.points, axis=-1)
        assert np.all(err <= POINTS_RELATIVE_ERROR * norm + 1e-12)
        assert np.all(err[original.valid] <= 1e-3 * norm[original.valid])
        np.testing.assert_allclose(back.intrinsics, original.intrinsics, rtol=1e-6)
    assert not list((tmp_path / "shards").glob(".tmp-*"))


def test_convert_counts_failures_and_writes_everything(tmp_path: Path) -> None:
    report = conv.convert(_cfg(tmp_path, options={"n": "10", "broken": "0003,0007"}))
    assert (report.discovered, report.converted, report.failed) == (10, 8, 2)
    assert report.counters == {"toy_px": 8}
    out = tmp_path / "out"
    failures = mf.read_failures(out)
    assert [f["id"] for f in failures] == ["_toy/s0/cam0/0003", "_toy/s1/cam0/0007"]
    assert all("truncated" in f["reason"] and f["source"] for f in failures)
    table = mf.read_manifest(out)
    assert table.num_rows == 8
    meta = mf.manifest_metadata(out)
    assert meta["dataset"] == "_toy" and meta["manifest_format_version"] == "1"
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["counts"] == {"discovered": 10, "converted": 8, "failed": 2, "excluded": 0}
    assert verify(out, progress=False).ok
    assert "failures: 2" in summarize(out)
    grid = preview_grid(out, n=3, tile_height=32)
    band = label_band("x", grid.shape[1]).shape[0]  # the legend on top, and each row's title (id, depth in m)
    assert grid.ndim == 3 and grid.shape[0] == band + 3 * (band + 32 + 4)


def test_resume_after_interruption_matches_uninterrupted(tmp_path: Path, monkeypatch) -> None:
    full = conv.convert(_cfg(tmp_path / "a", options={"n": "10"}))
    real = conv.convert_shard
    calls = {"n": 0}

    def flaky(source, plan, out):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # the driver dies part-way
        return real(source, plan, out)

    monkeypatch.setattr(conv, "convert_shard", flaky)
    with pytest.raises(KeyboardInterrupt):
        conv.convert(_cfg(tmp_path / "b", options={"n": "10"}))
    out_b = tmp_path / "b" / "out"
    assert not (out_b / "manifest.parquet").exists()
    assert len(list((out_b / "parts").glob("*.json"))) == 2
    monkeypatch.setattr(conv, "convert_shard", real)
    resumed = conv.convert(_cfg(tmp_path / "b", options={"n": "10"}))
    assert resumed.shards_reused == 2 and resumed.converted == full.converted
    ta, tb = mf.read_manifest(tmp_path / "a" / "out"), mf.read_manifest(out_b)
    assert ta.drop(["meta_json"]).equals(tb.drop(["meta_json"]))
    for i in range(ta.num_rows):
        a = datakit.read_sample(tmp_path / "a" / "out" / "manifest.parquet", i)
        b = datakit.read_sample(out_b / "manifest.parquet", i)
        np.testing.assert_array_equal(a.points, b.points)


def test_rerun_with_other_options_is_refused(tmp_path: Path) -> None:
    conv.convert(_cfg(tmp_path, options={"n": "4"}))
    with pytest.raises(RuntimeError, match="different conversion"):
        conv.convert(_cfg(tmp_path, options={"n": "5"}))


def test_verify_catches_deleted_and_truncated_shards(tmp_path: Path) -> None:
    conv.convert(_cfg(tmp_path, options={"n": "9"}))
    out = tmp_path / "out"
    shards = sorted((out / "shards").glob("*.zarr"))
    shutil.rmtree(shards[0])
    data_files = sorted(p for p in shards[1].rglob("*") if p.is_file() and p.name != "zarr.json")
    victim = max(data_files, key=lambda p: p.stat().st_size)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    result = verify(out, progress=False)
    assert not result.ok
    bad_shards = {p.split("(")[1].split("[")[0] for p in result.problems}
    assert {f"shards/{shards[0].name}", f"shards/{shards[1].name}"} <= bad_shards
