"""S3Store against a real S3-protocol server (moto's standalone server on 127.0.0.1, tests/s3server.py)."""

from __future__ import annotations

import multiprocessing as mp
import pickle
import uuid

import pytest

from datakit.store.core import LocalStore, open_store, publish_shard, split_location
from datakit.store.s3 import AccessDeniedError, BucketNotFoundError, ObjectNotFoundError, S3Store


@pytest.fixture
def store(s3_env) -> S3Store:
    s = open_store(f"s3://{s3_env.bucket}/t-{uuid.uuid4().hex[:8]}")
    assert isinstance(s, S3Store)
    return s


def test_round_trip_ranges_suffix_list_delete(store: S3Store) -> None:
    data = bytes(range(256)) * 40
    store.write_bytes("a/b/blob.bin", data)
    store.write_bytes("a/other.txt", b"x")
    assert store.read_bytes("a/b/blob.bin") == data
    assert store.read_range("a/b/blob.bin", 1000, 77) == data[1000:1077]
    assert store.read_suffix("a/b/blob.bin", 20) == data[-20:]
    assert store.read_ranges([("a/b/blob.bin", 5, 3), ("a/other.txt", 0, 1)]) == [data[5:8], b"x"]
    assert store.size("a/b/blob.bin") == len(data)
    assert store.exists("a/other.txt") and not store.exists("a/missing")
    assert store.list("a") == ["a/b/blob.bin", "a/other.txt"]
    assert store.list() == ["a/b/blob.bin", "a/other.txt"]
    assert store.join("a/other.txt") == f"{store.url}/a/other.txt"
    store.delete("a/other.txt")
    store.delete("a/other.txt")  # deleting what is gone is not an error
    assert store.list("a") == ["a/b/blob.bin"]


def test_keys_cannot_escape_the_prefix(store: S3Store) -> None:
    for bad in ("../x", "/abs", "a/../../x"):
        with pytest.raises(ValueError, match="key"):
            store.read_bytes(bad)


def test_short_range_is_an_error_naming_the_key(store: S3Store) -> None:
    store.write_bytes("small", b"12345")
    with pytest.raises(OSError, match="small: short read"):
        store.read_range("small", 2, 10)
    with pytest.raises(OSError, match="shorter than the 10"):
        store.read_suffix("small", 10)


def test_create_exclusive_is_a_conditional_put(store: S3Store) -> None:
    assert store.create_exclusive("lock", b"first")
    assert not store.create_exclusive("lock", b"second")
    assert store.read_bytes("lock") == b"first"  # the loser did not overwrite


def test_missing_object_names_bucket_and_key(store: S3Store) -> None:
    for op in (
        lambda: store.read_bytes("nope/x.json"),
        lambda: store.read_range("nope/x.json", 0, 4),
        lambda: store.size("nope/x.json"),
    ):
        with pytest.raises(ObjectNotFoundError, match=rf"{store.url}/nope/x.json: no such object in bucket"):
            op()


def test_missing_bucket_is_named(s3_env) -> None:
    s = S3Store("s3://no-such-bucket-here/p")
    with pytest.raises(BucketNotFoundError, match="bucket 'no-such-bucket-here' does not exist"):
        s.read_bytes("manifest.parquet")


@pytest.mark.parametrize("which", ["secret", "key id"])
def test_bad_credentials_are_access_denied_naming_the_bucket(s3_env, monkeypatch, which) -> None:
    good = S3Store(f"s3://{s3_env.bucket}/creds")
    good.write_bytes("x", b"1")
    if which == "secret":
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "wrong-secret")
    else:
        monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIANOSUCHKEY0000000")
    bad = S3Store(f"s3://{s3_env.bucket}/creds")
    with pytest.raises(AccessDeniedError, match=f"access denied to bucket '{s3_env.bucket}'"):
        bad.read_bytes("x")
    with pytest.raises(PermissionError, match="AWS_SECRET_ACCESS_KEY"):
        bad.write_bytes("y", b"2")


def _child_reads(store: S3Store, q) -> None:
    try:
        q.put(store.read_range("blob", 3, 4))
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        q.put(repr(exc))


def test_usable_after_fork_and_pickle(store: S3Store) -> None:
    store.write_bytes("blob", b"0123456789")
    assert store.read_bytes("blob") == b"0123456789"  # the parent's client exists before the fork
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_reads, args=(store, q))
    p.start()
    got = q.get(timeout=60)
    p.join(timeout=30)
    assert got == b"3456"
    clone = pickle.loads(pickle.dumps(store))
    assert clone.read_range("blob", 0, 2) == b"01" and clone.url == store.url


def test_split_location_and_publish_shard(store: S3Store, tmp_path) -> None:
    local = tmp_path / "shard.zarr"
    (local / "g" / "c").mkdir(parents=True)
    (local / "zarr.json").write_text("{}")
    (local / "g" / "c" / "0").write_bytes(b"chunk")
    keys = publish_shard(store, local, "shards/shard_00000.zarr")
    assert keys == ["shards/shard_00000.zarr/g/c/0", "shards/shard_00000.zarr/zarr.json"]
    assert store.read_bytes("shards/shard_00000.zarr/g/c/0") == b"chunk"
    parent, key = split_location(store.join("shards/shard_00000.zarr/zarr.json"))
    assert key == "zarr.json" and parent.url == store.url + "/shards/shard_00000.zarr"
    lstore, lkey = split_location(tmp_path / "m.parquet")
    assert isinstance(lstore, LocalStore) and lkey == "m.parquet"


def test_unsupported_scheme_is_refused() -> None:
    with pytest.raises(OSError, match="unsupported storage scheme gs://"):
        open_store("gs://bucket/x")
