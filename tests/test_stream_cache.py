"""The node-local shard cache (``datakit.store.cache``) on the local S3 server: a second pass sends no GET for
shard data, batches are bit-identical with and without it (also under a limit smaller than the data, which the
directory never exceeds), four processes sharing one directory fetch each object once, and a damaged entry is
refetched rather than trusted."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import threading
import time
import uuid
from pathlib import Path

import pytest
import torch

from datakit.load.cached_shards import CachedShardCache
from datakit.load.stream import PointMapStream
from datakit.store.cache import HEADROOM, CachedStore, NodeCache, parse_byte_size
from datakit.store.core import LocalStore, open_store, publish_shard
from tests.fixtures.shards import write_dataset

pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create:UserWarning")


@pytest.fixture(scope="module")
def remote(s3_server, tmp_path_factory) -> dict:
    """One small dataset on local disk and the same files under an S3 prefix; its shard objects and bytes."""
    root = tmp_path_factory.mktemp("cache") / "alpha"
    write_dataset(root, "alpha", 14, shard_size=5)
    with pytest.MonkeyPatch.context() as m:
        for k, v in s3_server.env().items():
            m.setenv(k, v)
        url = f"s3://{s3_server.bucket}/cache-{uuid.uuid4().hex[:8]}/alpha"
        publish_shard(open_store(url), root, "")
    files = [p for p in (root / "shards").rglob("*") if p.is_file()]
    return {"local": root, "url": url, "objects": len(files), "bytes": sum(p.stat().st_size for p in files)}


def _batches(stream: PointMapStream, workers: int = 0) -> list[dict]:
    return list(stream.loader(num_workers=workers))


def _assert_same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b) and len(a) > 0
    for x, y in zip(a, b):
        assert x["id"] == y["id"] and x["step"] == y["step"]
        for key in ("image", "points", "valid", "sky"):
            assert x[key].dtype == y[key].dtype and torch.equal(x[key], y[key]), key


def _digest(batches: list[dict]) -> str:
    h = hashlib.sha256()
    for b in batches:
        h.update(repr(b["id"]).encode())
        for key in ("image", "points", "valid", "sky"):
            h.update(b[key].numpy().tobytes())
    return h.hexdigest()


@pytest.fixture
def shard_gets(monkeypatch) -> list[str]:
    """Every GET this process sends for a key under ``shards/`` (one entry per ranged GET)."""
    from datakit.store.s3 import S3Store

    calls: list[str] = []
    for name in ("read_bytes", "read_range", "read_ranges", "read_suffix"):
        real = getattr(S3Store, name)

        def spy(self, *a, _real=real, _name=name, **kw):
            keys = [r[0] for r in a[0]] if _name == "read_ranges" else [a[0]]
            calls.extend(k for k in keys if k.startswith("shards/"))
            return _real(self, *a, **kw)

        monkeypatch.setattr(S3Store, name, spy)
    return calls


def _node(stream: PointMapStream) -> NodeCache:
    cache = stream._reader()
    assert isinstance(cache, CachedShardCache)
    return cache.node


EVAL = dict(resolution=16, batch_size=4, train=False)
TRAIN = dict(resolution=16, batch_size=4, seed=3, augment="stage2")


def test_second_pass_sends_no_get_for_shard_data(remote, s3_env, shard_gets, tmp_path: Path) -> None:
    reference = _batches(PointMapStream(remote["local"], **EVAL))
    first = PointMapStream(remote["url"], cache_dir=tmp_path / "c", **EVAL)
    _assert_same(reference, _batches(first))
    assert shard_gets and _node(first).stats.fills == len(set(shard_gets))  # each object fetched once, whole
    fetched = NodeCache(tmp_path / "c").usage()
    assert fetched.fetched_objects == len(set(shard_gets))
    shard_gets.clear()
    second = PointMapStream(remote["url"], cache_dir=tmp_path / "c", **EVAL)  # a new process's view
    _assert_same(reference, _batches(second))
    assert shard_gets == []  # no GET for shard data at all: zarr.json, indexes and chunks all from the cache
    assert _node(second).stats.hits > 0 and _node(second).stats.fetched_bytes == 0
    assert NodeCache(tmp_path / "c").usage().fetched_bytes == fetched.fetched_bytes


def test_batches_identical_with_and_without_cache(remote, s3_env, tmp_path: Path) -> None:
    """Training (augmented, endless) from two DataLoader workers: the cache changes nothing in what is read."""
    kw = dict(TRAIN, steps=8)
    plain = _batches(PointMapStream(remote["url"], **kw), workers=2)
    _assert_same(_batches(PointMapStream(remote["local"], **kw), workers=2), plain)
    for _ in range(2):  # filling, then from the cache
        _assert_same(
            plain, _batches(PointMapStream(remote["url"], cache_dir=tmp_path / "c", **kw), workers=2)
        )
    assert NodeCache(tmp_path / "c").usage().fetched_objects > 0  # the workers did read through it


def _data_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in (root / "data").rglob("*") if p.is_file())


def test_limit_smaller_than_the_data_is_kept_and_output_identical(remote, s3_env, tmp_path: Path) -> None:
    local = LocalStore(remote["local"])
    largest = max(local.size(k) for k in local.list("shards"))
    limit = max(int(remote["bytes"] * 0.45), int(largest / (1 - HEADROOM)) + 1)
    assert limit < remote["bytes"]  # the data does not fit
    cache_dir = tmp_path / "c"
    kw = dict(TRAIN, steps=14, batch_size=3)  # three epochs of 14 rows: shards leave and come back
    plain = _batches(PointMapStream(remote["url"], **kw))
    seen, stop = [0], threading.Event()

    def watch() -> None:  # the directory's size while two workers fill and evict
        while not stop.is_set():
            try:
                seen[0] = max(seen[0], _data_bytes(cache_dir))
            except FileNotFoundError:
                pass
            time.sleep(0.002)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        cached = _batches(
            PointMapStream(remote["url"], cache_dir=cache_dir, cache_limit=limit, **kw), workers=2
        )
    finally:
        stop.set()
        watcher.join()
    _assert_same(plain, cached)
    usage = NodeCache(cache_dir).usage()
    assert 0 < seen[0] <= limit and usage.used <= limit and _data_bytes(cache_dir) <= limit
    assert usage.fetched_bytes > remote["bytes"]  # entries were evicted and fetched again


def test_lru_evicts_the_least_recently_read_entry(tmp_path: Path) -> None:
    """Recency is the entry's mtime, touched on a hit, so it holds across processes."""
    src = LocalStore(tmp_path / "src")
    for name in "abcd":
        src.write_bytes(name, name.encode() * 1000)
    node = NodeCache(tmp_path / "c", limit=3300, touch_interval=0.0)  # three entries fit, not four
    store = CachedStore(src, node)
    for name in "abc":
        assert store.read_range(name, 10, 5) == name.encode() * 5
    now = time.time()
    for age, name in zip((300, 200, 100), "abc"):  # a is the oldest by fill order...
        os.utime(node.entry_path(src.join(name)), (now - age, now - age))
    assert store.read_bytes("a") == b"a" * 1000  # ...but read again now
    assert store.read_suffix("d", 3) == b"ddd"
    kept = {name for name in "abcd" if node.has(src.join(name))}
    assert kept == {"a", "c", "d"} and node.usage().used == 3000 <= node.limit
    assert node.stats.fills == 4 and node.stats.evicted == 1


def _reader_process(url: str, cache_dir: str, env: dict, barrier, out) -> None:
    os.environ.update(env)
    try:
        stream = PointMapStream(url, cache_dir=cache_dir, prefetch=2, **EVAL)
        barrier.wait(timeout=60)
        batches = _batches(stream)
        s = _node(stream).stats
        out.put({"digest": _digest(batches), "fills": s.fills, "fetched": s.fetched_bytes, "hits": s.hits})
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        out.put({"error": f"{type(exc).__name__}: {exc}"})


def test_four_processes_sharing_a_cache_fetch_each_byte_once(remote, s3_env, tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    barrier, out = ctx.Barrier(4), ctx.Queue()
    cache_dir = tmp_path / "shared"
    procs = [
        ctx.Process(target=_reader_process, args=(remote["url"], str(cache_dir), s3_env.env(), barrier, out))
        for _ in range(4)
    ]
    for p in procs:
        p.start()
    try:
        results = [out.get(timeout=120) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    assert not [r["error"] for r in results if "error" in r]
    reference = _digest(_batches(PointMapStream(remote["local"], **EVAL)))
    assert {r["digest"] for r in results} == {reference}
    usage = NodeCache(cache_dir).usage()
    entries = [p for p in (cache_dir / "data").rglob("*") if p.is_file()]
    arrays = sum(1 for p in (remote["local"] / "shards").rglob("c/0/0/0/0*") if p.is_file())
    assert len(entries) > arrays > 0  # every shard file and the metadata the reader reads
    assert sum(r["fills"] for r in results) == usage.fetched_objects == len(entries)  # each by one process
    assert sum(r["fetched"] for r in results) == usage.fetched_bytes == usage.used  # no byte fetched twice
    assert sum(r["hits"] for r in results) > 0


def test_damaged_cache_entry_is_refetched_not_trusted(remote, s3_env, shard_gets, tmp_path: Path) -> None:
    cache_dir = tmp_path / "c"
    reference = _batches(PointMapStream(remote["url"], cache_dir=cache_dir, **EVAL))
    entries = sorted(p for p in (cache_dir / "data").rglob("*") if p.is_file())
    assert entries
    for p in entries:  # one flipped byte in every entry: chunks, indexes and zarr.json alike
        data = bytearray(p.read_bytes())
        data[len(data) // 2] ^= 0x5A
        p.write_bytes(bytes(data))
    shard_gets.clear()
    stream = PointMapStream(remote["url"], cache_dir=cache_dir, **EVAL)
    _assert_same(reference, _batches(stream))
    assert stream.skipped == 0 and _node(stream).stats.refetched > 0 and shard_gets
    # what the cache holds now is the store's bytes again
    store = open_store(remote["url"])
    for key in set(shard_gets):
        assert _node(stream).entry_path(store.join(key)).read_bytes() == LocalStore(
            remote["local"]
        ).read_bytes(key)


def test_byte_sizes_and_refusals(remote) -> None:
    assert parse_byte_size("50GB") == 50 * 10**9 and parse_byte_size("512MiB") == 512 * 2**20
    assert parse_byte_size(1234) == 1234 and parse_byte_size("1234") == 1234 and parse_byte_size(None) is None
    assert parse_byte_size("1.5 kb") == 1500
    for bad in ("banana", "0", 0, -5, "12 parsecs", True):
        with pytest.raises(
            ValueError, match=r"^cache_limit=.*: expected a byte count >= 1 or a size such as"
        ):
            parse_byte_size(bad)
    with pytest.raises(ValueError, match="cache_limit='1GB': expected None unless cache_dir is set"):
        PointMapStream(remote["local"], 16, cache_limit="1GB")


def test_shard_damaged_on_the_store_is_skipped_after_one_refetch(remote, s3_env, tmp_path: Path) -> None:
    """Bytes that fail again after a refetch are the store's own: skipped like today, refetched once only."""
    from tests.fixtures.shards import corrupt_shard

    damaged = tmp_path / "damaged"
    write_dataset(damaged, "alpha", 14, shard_size=5)
    corrupt_shard(damaged, "shard_00001")
    url = remote["url"].rsplit("/", 1)[0] + f"/damaged-{uuid.uuid4().hex[:6]}"
    publish_shard(open_store(url), damaged, "")
    plain = PointMapStream(url, **EVAL)
    expected = _batches(plain)
    stream = PointMapStream(url, cache_dir=tmp_path / "c", prefetch=0, **EVAL)  # one read at a time
    _assert_same(expected, _batches(stream))
    assert stream.skipped == plain.skipped == 5  # the five samples of the damaged shard, dropped
    node = _node(stream)
    shard_files = sum(1 for p in (damaged / "shards" / "shard_00001.zarr").rglob("*") if p.is_file())
    assert 0 < node.stats.refetched <= shard_files  # that shard's entries dropped once, not once per sample


def test_train_config_passes_the_cache_to_the_stream(remote, tmp_path: Path) -> None:
    from pointdit.train.config import load_config
    from pointdit.train.distributed import DistInfo
    from pointdit.train.trainer import build_stream

    base = [f"data.source={remote['local']}", "model.resolution=16", "data.global_batch=4"]
    cfg = load_config(overrides=[*base, f"data.cache_dir={tmp_path / 'c'}", "data.cache_limit=50GB"])
    stream = build_stream(cfg, DistInfo())
    assert stream.cache_dir == str(tmp_path / "c") and stream.cache_limit == 50 * 10**9
    assert (
        load_config(overrides=[*base, "data.cache_dir=c", "data.cache_limit=123456"]).data.cache_limit
        == "123456"
    )
    with pytest.raises(
        ValueError, match=r"^data\.cache_limit='banana': expected a byte count >= 1 or a size"
    ):
        load_config(overrides=[*base, "data.cache_dir=c", "data.cache_limit=banana"])
    with pytest.raises(
        ValueError, match=r"^data\.cache_limit='1GB': expected null unless data\.cache_dir is set"
    ):
        load_config(overrides=[*base, "data.cache_limit=1GB"])
