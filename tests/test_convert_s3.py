"""`datakit convert --out s3://...` against the S3 server: publish order, verify, inspect, mix, stream, and a
conversion killed midway (a subprocess, SIGKILL) whose rerun equals a clean run object for object."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import torch

from datakit.cli import main as datakit_main
from datakit.format import manifest as mf
from datakit.inspect import preview_grid, summarize, verify
from datakit.load.stream import PointMapStream
from datakit.store.core import open_store

pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create:UserWarning")

N = 8
# the harness slows each sample's load so a kill lands between shard commits; nothing else differs
_SLOW_CONVERT = """
import sys, time
import datakit.sources.procedural as p
orig = p.ProceduralSource.load
p.ProceduralSource.load = lambda self, ref: (time.sleep(float(sys.argv[1])), orig(self, ref))[1]
from datakit.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("raw") / "procedural"
    assert datakit_main(["synth", "--out", str(out), "--n", str(N), "--size", "48", "--quiet"]) == 0
    return out


def _url(server) -> str:
    return f"s3://{server.bucket}/conv-{uuid.uuid4().hex[:8]}"


def _convert_args(raw: Path, out: str) -> list[str]:
    return [
        "convert",
        "procedural",
        "--src",
        str(raw),
        "--out",
        out,
        "--no-ray",
        "--quiet",
        "--shard-size",
        "2",
    ]


_PART_CONTENT = ("shard", "rows", "failures", "counters")  # the rest records where and when a part ran


def _objects(url: str) -> dict[str, object]:
    """Every object of a conversion but its run records (provenance has times; the lock is gone); a commit
    object's content without where and when it ran."""
    store = open_store(url)
    out: dict[str, object] = {}
    for k in store.list():
        if k in (mf.PROVENANCE_FILE, ".writer.lock"):
            continue
        data = store.read_bytes(k)
        if k.startswith("parts/"):
            part = json.loads(data)
            assert part["rows"] or part["failures"]
            out[k] = {f: part[f] for f in _PART_CONTENT}
        else:
            out[k] = data
    return out


def test_convert_to_s3_verify_inspect_mix_stream(raw: Path, s3_env, tmp_path: Path, capsys) -> None:
    url = _url(s3_env)
    assert datakit_main(_convert_args(raw, url)) == 0
    store = open_store(url)
    keys = store.list()
    assert "manifest.parquet" in keys and "provenance.json" in keys and "plan.json" in keys
    assert sorted(k for k in keys if k.startswith("parts/")) == [
        f"parts/shard_{i:05d}.json" for i in range(4)
    ]
    assert not any(".tmp" in k for k in keys) and ".writer.lock" not in keys
    assert mf.read_provenance(url)["counts"]["converted"] == N
    assert mf.manifest_metadata(url)["dataset"] == "procedural"

    # the same conversion on local disk: identical manifest and shard bytes
    local = tmp_path / "local"
    assert datakit_main(_convert_args(raw, str(local))) == 0
    assert mf.read_manifest(url).equals(mf.read_manifest(local))
    for key, data in _objects(url).items():
        if key.startswith("shards/"):
            assert (local / key).read_bytes() == data, key

    result = verify(url, progress=False)
    assert result.ok and result.checked == N, result.problems
    assert f"{N} samples" in summarize(url)
    assert preview_grid(url + "/manifest.parquet", n=2, tile_height=32).shape[0] > 0
    capsys.readouterr()
    assert datakit_main(["verify", url, "--quiet"]) == 0
    assert "OK" in capsys.readouterr().out

    # a mixture written to S3 over S3 datasets, streamed: equal to the local dataset's stream
    spec = tmp_path / "one.yaml"
    root, ds = url.rsplit("/", 1)
    spec.write_text(f"name: one\ndatasets:\n  - {{name: procedural, dir: {ds}, weight: 1.0}}\n")
    mix_url = f"{url}/mixes/one.parquet"
    assert datakit_main(["mix", str(spec), "--root", root, "--out", mix_url]) == 0
    assert "procedural" in summarize(mix_url)
    kw = dict(resolution=32, batch_size=4, seed=2)
    a = next(iter(PointMapStream(mix_url, **kw).loader()))
    b = next(iter(PointMapStream(local, prefetch=0, **kw).loader()))
    assert (
        a["id"] == b["id"] and torch.equal(a["points"], b["points"]) and torch.equal(a["image"], b["image"])
    )


def test_commit_objects_come_after_the_shard_and_manifest_last(raw: Path, s3_env, monkeypatch) -> None:
    """A reader never sees a half-written shard: every commit object names only uploaded objects."""
    from datakit.store.s3 import S3Store

    url = _url(s3_env)
    order: list[str] = []
    real = S3Store.write_bytes

    def spy(self, key, data):
        order.append(self.join(key)[len(url) + 1 :])  # every PUT, as a key under the output
        return real(self, key, data)

    monkeypatch.setattr(S3Store, "write_bytes", spy)
    assert datakit_main(_convert_args(raw, url)) == 0
    for i in range(4):
        commit = order.index(f"parts/shard_{i:05d}.json")
        shard_keys = [j for j, k in enumerate(order) if k.startswith(f"shards/shard_{i:05d}.zarr/")]
        assert shard_keys and max(shard_keys) < commit
    assert order.index("manifest.parquet") > max(order.index(f"parts/shard_{i:05d}.json") for i in range(4))


def test_killed_conversion_to_s3_resumes_to_a_clean_result(raw: Path, s3_env, capsys) -> None:
    clean = _url(s3_env)
    assert datakit_main(_convert_args(raw, clean)) == 0

    url = _url(s3_env)
    store = open_store(url)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_CONVERT, "0.25", *_convert_args(raw, url)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 60
        while not store.list("parts") and time.time() < deadline:
            time.sleep(0.1)
        time.sleep(0.3)  # into the next shard's loads / upload
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    committed = store.list("parts")
    assert 1 <= len(committed) < 4, committed  # killed midway: some shards committed, not all
    assert not store.exists("manifest.parquet")  # a reader finds nothing before the manifest
    assert store.exists(".writer.lock")  # the killed run's lock; a rerun on this host breaks it (pid dead)

    capsys.readouterr()
    assert datakit_main(_convert_args(raw, url)) == 0
    assert f"({len(committed)} reused from a previous run)" in capsys.readouterr().out
    prov = mf.read_provenance(url)
    assert prov["counts"]["converted"] == N
    assert _objects(url) == _objects(clean)
    assert verify(url, progress=False).ok
    assert json.loads(store.read_bytes("plan.json"))["shards"] == [f"shard_{i:05d}" for i in range(4)]
