"""What the seven benchmark converters share: registry entries, packaged split lists, evaluation flags, helpers."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from datakit.geometry import corner_k, intrinsics_matrix
from datakit.sources import get_source
from datakit.sources._benchmarks import (
    BF1_BENCHMARKS,
    bench_meta,
    packaged_split,
    range_mask,
    read_split,
    resolve_split,
)
from pipelines.real_data import missing_reason, real_data_path

BENCHMARKS = ("nyuv2", "kitti", "diode", "eth3d", "hammer", "ibims1", "booster")
SHARED_SPLITS = real_data_path("splits")
SHARED = {
    "nyuv2": "nyu_depth/labeled/filename_list_test.txt",
    "kitti": "kitti_depth/eigen_test_files_with_gt.txt",
    "diode": "diode_depth/diode_val_all_filename_list.txt",
    "eth3d": "eth3d_depth/eth3d_filename_list.txt",
}


@pytest.mark.parametrize("name", BENCHMARKS)
def test_registered_with_documented_options(name):
    cls = get_source(name)
    assert cls.name == name and cls.description and cls.layout and cls.sky_rule
    assert (
        inspect.getdoc(inspect.getmodule(cls)).count("\n") > 10
    )  # the module docstring documents the format
    fields = dataclasses.fields(cls.Options)
    assert any(f.name in ("min_depth",) for f in fields) and any(f.name == "max_depth" for f in fields)
    src = inspect.getsource(cls.Options)
    for f in fields:  # every option carries a comment (the README table is generated from them)
        line = next(ln for ln in src.splitlines() if ln.strip().startswith(f"{f.name}:"))
        assert "#" in line, f"{name}.{f.name} has no comment"


def test_bf1_flags():
    assert BF1_BENCHMARKS == {"hammer", "ibims1", "booster"}
    for name in BENCHMARKS:
        m = bench_meta(name, 0.0, float("inf"))
        assert m["bf1"] is m["has_sharp_boundary"] is (name in BF1_BENCHMARKS)
        assert m["depth_range"] == [0.0, None] and m["benchmark"] == name


@pytest.mark.parametrize("name", sorted(SHARED))
def test_packaged_split_is_the_shared_copy(name):
    shared = SHARED_SPLITS / SHARED[name]
    if not shared.is_file():
        pytest.skip(missing_reason(shared))
    assert packaged_split(name).read_bytes() == shared.read_bytes()


def test_packaged_split_counts(tmp_path):
    """Default options discover the official test sets from the packaged lists (files need not exist yet)."""
    nyu = get_source("nyuv2")(tmp_path).discover()
    assert len(nyu.refs) == 654 and nyu.refs[0].file("rgb").startswith("test/")
    kitti = get_source("kitti")(tmp_path).discover()
    assert (len(kitti.refs), len(kitti.excluded)) == (652, 45)
    assert {r.camera for r in kitti.refs} == {"image_02"}
    diode = get_source("diode")(tmp_path).discover()
    domains = [r.get("domain") for r in diode.refs]
    assert (len(domains), domains.count("indoors"), domains.count("outdoor")) == (771, 325, 446)
    eth3d = get_source("eth3d")(tmp_path).discover()
    assert len(eth3d.refs) == 454 and len({r.scene for r in eth3d.refs}) == 13
    for d in (nyu, kitti, diode, eth3d):
        ids = [r.id for r in d.refs]
        assert len(set(ids)) == len(ids)


def test_split_reading_and_resolution(tmp_path):
    p = tmp_path / "list.txt"
    p.write_text("# comment\na b\n\nc d")
    assert read_split(p, 2, 2) == [(2, ["a", "b"]), (4, ["c", "d"])]
    p.write_text("a b\nc")
    with pytest.raises(ValueError, match=r"list.txt:2: expected 2 columns"):
        read_split(p, 2, 2)
    assert resolve_split("list.txt", "kitti", tmp_path) == tmp_path / "list.txt"
    assert resolve_split("", "kitti", tmp_path) == packaged_split("kitti")


def test_pixel_conventions_and_range():
    k = intrinsics_matrix(10.0, 11.0, 5.0, 6.0)
    assert corner_k(k, "corner")[0, 2] == 5.0
    assert corner_k(k, "int-centre")[0, 2] == 5.5 and corner_k(k, "int-centre")[1, 2] == 6.5
    assert corner_k(k, "one-based")[0, 2] == 4.5 and corner_k(k, "one-based")[1, 2] == 5.5
    with pytest.raises(ValueError, match="unknown pixel convention"):
        corner_k(k, "centre")
    d = np.array([0.0, 1e-3, 0.5, 10.0, np.inf, np.nan])
    assert range_mask(d, 1e-3, 10.0).tolist() == [False, False, True, False, False, False]
