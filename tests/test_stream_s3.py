"""Streaming from the S3 server: the same batches, bit for bit, as from local disk (with read-ahead), and resume."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
import torch

from datakit.format.manifest import read_manifest
from datakit.load.mixture import build_mixture, mixture_metadata, parse_spec, summarize_mixture
from datakit.load.stream import PointMapStream
from datakit.store.core import open_store, publish_shard
from tests.fixtures.shards import write_dataset

pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create:UserWarning")

SPEC = {"name": "s3mix", "datasets": [{"name": "alpha", "weight": 0.7}, {"name": "beta", "weight": 0.3}]}


@pytest.fixture(scope="module")
def uploaded(s3_server, tmp_path_factory) -> dict:
    """Two small datasets on local disk and the same files uploaded under one S3 prefix."""
    root = tmp_path_factory.mktemp("s3stream")
    write_dataset(root / "alpha", "alpha", 14, shard_size=5)
    write_dataset(root / "beta", "beta", 6, height=30, width=20, shard_size=4)
    with pytest.MonkeyPatch.context() as mp:
        for k, v in s3_server.env().items():
            mp.setenv(k, v)
        url = f"s3://{s3_server.bucket}/stream-{uuid.uuid4().hex[:8]}"
        store = open_store(url)
        for name in ("alpha", "beta"):
            publish_shard(store, root / name, name)
    return {"local": root, "url": url}


def _take(stream: PointMapStream, n: int, workers: int = 0) -> list[dict]:
    out = []
    for b in stream.loader(num_workers=workers):
        out.append(b)
        if len(out) == n:
            break
    return out


def _assert_same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["id"] == y["id"] and x["step"] == y["step"]
        for key in ("image", "points", "valid", "sky"):
            assert x[key].dtype == y[key].dtype and torch.equal(x[key], y[key]), key


def test_mixture_at_s3_streams_bit_identical_to_local(uploaded, s3_env, tmp_path: Path) -> None:
    spec = parse_spec(SPEC)
    local_mix = build_mixture(spec, uploaded["local"], tmp_path / "mix.parquet")
    s3_mix = build_mixture(spec, uploaded["url"], uploaded["url"] + "/mixes/s3mix.parquet")
    assert str(s3_mix).startswith("s3://")
    assert read_manifest(s3_mix).column("root").unique().to_pylist() == [
        uploaded["url"] + "/alpha",
        uploaded["url"] + "/beta",
    ]  # absolute URLs: the mixture reads the same from anywhere
    assert mixture_metadata(s3_mix)["counts"] == {"alpha": 14, "beta": 6}
    assert "alpha" in summarize_mixture(s3_mix)

    kw = dict(resolution=16, batch_size=4, seed=5, augment="stage2")
    local = _take(PointMapStream(local_mix, prefetch=0, **kw), 6)
    remote = PointMapStream(s3_mix, **kw)
    assert remote.prefetch == 2 and remote.shard_cache == 4096  # read-ahead and a big index cache for a URL
    local_file_s3_roots = build_mixture(spec, uploaded["url"], tmp_path / "s3roots.parquet")
    assert PointMapStream(local_file_s3_roots, **kw).prefetch == 2  # decided by where the shards are
    assert PointMapStream(local_mix, **kw).prefetch == 0 and PointMapStream(local_mix, **kw).shard_cache == 64
    _assert_same(local, _take(remote, 6))
    assert remote._ahead is not None and remote._ahead.hits > 0  # the samples did come through read-ahead
    _assert_same(
        local, _take(PointMapStream(s3_mix, **kw), 6, workers=2)
    )  # forked workers, each its own client

    resumed = PointMapStream(s3_mix, **kw)
    resumed.load_state_dict({**PointMapStream(s3_mix, **kw).state_dict(step=3)})
    _assert_same(local[3:], _take(resumed, 3, workers=2))


def test_manifest_url_streams_like_local(uploaded, s3_env) -> None:
    kw = dict(resolution=12, batch_size=3, seed=1, train=False)
    local = list(PointMapStream(uploaded["local"] / "beta", **kw).loader())
    remote = list(PointMapStream(uploaded["url"] + "/beta/manifest.parquet", **kw).loader())
    assert sum(len(b["id"]) for b in remote) == 6
    _assert_same(local, remote)
    # the output "directory" URL works as well as the file's
    _assert_same(local, list(PointMapStream(uploaded["url"] + "/beta", **kw).loader()))


def test_relative_roots_resolve_against_the_mixture_location(uploaded, s3_env) -> None:
    """A mixture kept beside its datasets with relative roots reads from wherever the tree is moved."""
    import pyarrow as pa

    from datakit.format.manifest import read_table_at, write_table_at

    spec = parse_spec(SPEC)
    absolute = build_mixture(spec, uploaded["url"], uploaded["url"] + "/abs.parquet")
    table = read_table_at(absolute)
    rel = pa.array([r.rsplit("/", 1)[1] for r in table.column("root").to_pylist()])
    moved = table.set_column(table.schema.get_field_index("root"), "root", rel)
    write_table_at(uploaded["url"] + "/rel.parquet", moved.replace_schema_metadata(table.schema.metadata))
    kw = dict(resolution=16, batch_size=4, seed=9)
    _assert_same(
        _take(PointMapStream(absolute, **kw), 2),
        _take(PointMapStream(uploaded["url"] + "/rel.parquet", **kw), 2),
    )
    # iter_samples resolves the relative roots the same way
    import numpy as np

    from datakit import iter_samples

    for a, b in zip(iter_samples(absolute), iter_samples(uploaded["url"] + "/rel.parquet"), strict=True):
        assert a.meta == b.meta and np.array_equal(a.points, b.points) and np.array_equal(a.image, b.image)


def test_missing_shard_object_is_named_by_verify_and_skipped_by_the_stream(uploaded, s3_env, caplog) -> None:
    from datakit.inspect import verify

    url = uploaded["url"] + f"/damaged-{uuid.uuid4().hex[:6]}"
    store = open_store(url)
    publish_shard(store, uploaded["local"] / "alpha", "")
    gone = "shards/shard_00001.zarr/r24x40/points/c/0/0/0/0"
    assert store.exists(gone)
    store.delete(gone)
    result = verify(url, progress=False)
    assert len(result.problems) == 5  # the five samples of that shard, each named
    assert all(f"{url}/{gone}: no such object in bucket '{s3_env.bucket}'" in p for p in result.problems)
    stream = PointMapStream(url, 16, batch_size=7, seed=0, steps=4)
    with caplog.at_level("WARNING", logger="datakit.load.stream"):
        batches = _take(stream, 4)
    assert all(len(b["id"]) == 7 for b in batches) and stream.skipped > 0  # substituted, counted
    table = read_manifest(url)
    lost = {
        i for i, sh in zip(table.column("id").to_pylist(), table.column("shard").to_pylist()) if "00001" in sh
    }
    assert len(lost) == 5 and not lost & {i for b in batches for i in b["id"]}
    assert "no such object" in caplog.text


def test_one_sample_is_three_ranged_gets_once_a_shard_is_open(uploaded, s3_env, monkeypatch) -> None:
    """No per-sample metadata round trips: zarr.json and the shard indexes are read once per group, then a
    sample is its three chunks' ranged GETs (issued together when the reader batches them)."""
    from datakit.format.shards import ShardReader
    from datakit.store.s3 import S3Store

    calls: list[str] = []
    for name in ("read_bytes", "read_range", "read_ranges", "read_suffix", "size", "exists", "list"):
        real = getattr(S3Store, name)

        def spy(self, *a, _real=real, _name=name, **kw):
            calls.extend(["read_range"] * len(a[0]) if _name == "read_ranges" else [_name])
            return _real(self, *a, **kw)

        monkeypatch.setattr(S3Store, name, spy)
    reader = ShardReader(uploaded["url"] + "/alpha")
    reader.read("shards/shard_00000.zarr", "r24x40", 0)
    assert calls.count("read_suffix") == 3  # one index per array, on opening
    for k in (1, 2, 3):
        calls.clear()
        reader.read("shards/shard_00000.zarr", "r24x40", k)
        assert calls == ["read_range"] * 3, calls


def test_cli_with_bad_credentials_is_one_line_naming_the_bucket(
    uploaded, s3_env, monkeypatch, capsys
) -> None:
    from datakit.cli import main

    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "not-the-secret")
    assert main(["inspect", uploaded["url"] + "/alpha"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("datakit inspect: error: access denied to bucket") and s3_env.bucket in err
    assert len(err.splitlines()) == 1
