"""A Ray worker that dies in the middle of a shard (SIGKILL: the kernel's OOM killer, a crashed native library,
an operator's kill) costs that shard a retry, not the conversion: the output equals an uninterrupted one. A
worker that dies on every try ends the conversion with one line naming the shard, Ray's own words for how the
worker ended and what to do, and the rerun completes to the identical output.

The dying source is the procedural converter with one sample whose ``load`` kills its own worker process; it
travels to the workers by value (Ray's cloudpickle), so the workers need not import this test module.
"""

from __future__ import annotations

import io
import os
import signal
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from datakit.convert import engine
from datakit.convert.engine import ConvertConfig, WorkerLost, convert
from datakit.sources.procedural import ProceduralSource
from datakit.synth import SynthConfig, write_raw

VICTIM = 5  # the sample whose load kills its worker (the second shard of 4: shard_00001)


class _KillingSource(ProceduralSource):
    """Procedural, but sample VICTIM kills its worker once (``kills=1``) or every time (``kills=-1``), counted
    in files under ``marks`` (so the count survives the killed process). ``where="load"`` kills while loading;
    ``where="upload"`` kills half-way through the shard's upload to the object store (the worker's own
    ``publish_shard`` is replaced, in that worker only, by one that uploads half the objects and dies)."""

    marks = ""
    kills = 1
    where = "load"
    env: dict = {}  # the object store's AWS_* for the worker (every Ray node needs them: README)

    def load(self, ref):
        os.environ.update(self.env)
        if ref.id == self._victim_id:
            marks = Path(self.marks)
            done = len(list(marks.iterdir()))
            if self.kills < 0 or done < self.kills:
                (marks / f"kill-{done}-{os.getpid()}").touch()
                if self.where == "load":
                    os.kill(os.getpid(), signal.SIGKILL)
                _die_half_way_through_the_upload(marks)
        return super().load(ref)


def _die_half_way_through_the_upload(marks: Path) -> None:
    from datakit.convert import publish

    def half_then_die(store, local_dir, key_prefix, threads=8):
        files = sorted(p for p in Path(local_dir).rglob("*") if p.is_file())
        for f in files[: len(files) // 2]:
            store.write_bytes(f"{key_prefix}/{f.relative_to(local_dir).as_posix()}", f.read_bytes())
        (marks.parent / f"{marks.name}-half-uploaded").touch()
        os.kill(os.getpid(), signal.SIGKILL)

    publish.publish_shard = half_then_die


def _source_class(
    marks: Path, kills: int, victim_id: str, where: str = "load", env: dict | None = None
) -> type:
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    attrs = {"marks": str(marks), "kills": kills, "_victim_id": victim_id, "where": where, "env": env or {}}
    return type("_KillingSource", (_KillingSource,), attrs)


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("raw") / "procedural"
    write_raw(root, SynthConfig(n=12, size=24, seed=3), progress=False)
    return root


def _convert(raw: Path, out: Path, **kw) -> None:
    convert(ConvertConfig("procedural", raw, out, shard_size=4, workers=2, progress=False, **kw))


def _victim_id(raw: Path) -> str:
    return ProceduralSource(raw, None).discover().refs[VICTIM].id


def _manifest_without_time(out: Path) -> list[dict]:
    return pq.read_table(out / "manifest.parquet").to_pylist()


def _shard_bytes(out: Path) -> dict[str, bytes]:
    return {
        p.relative_to(out).as_posix(): p.read_bytes()
        for p in sorted((out / "shards").rglob("*"))
        if p.is_file()
    }


def test_a_worker_killed_mid_shard_is_retried_to_the_same_output(
    ray_session, raw: Path, tmp_path: Path, monkeypatch
) -> None:
    _convert(raw, tmp_path / "clean")
    marks = tmp_path / "marks"
    marks.mkdir()
    monkeypatch.setattr(engine, "get_source", lambda name: _source_class(marks, 1, _victim_id(raw)))
    _convert(raw, tmp_path / "killed")
    assert len(list(marks.iterdir())) == 1, "the victim's worker was not killed"
    assert _manifest_without_time(tmp_path / "killed") == _manifest_without_time(tmp_path / "clean")
    assert _shard_bytes(tmp_path / "killed") == _shard_bytes(tmp_path / "clean")


def test_a_worker_killed_mid_upload_to_s3_is_retried_to_the_same_objects(
    ray_session, raw: Path, tmp_path: Path, s3_env, monkeypatch
) -> None:
    """Ray with 2 workers to s3://: the victim's worker uploads half its shard's objects and dies; the retry
    re-uploads the shard, and the objects equal those of a conversion nobody killed."""
    from datakit.store.core import open_store

    env = {k: v for k, v in os.environ.items() if k.startswith("AWS_")}
    marks = tmp_path / "marks"
    marks.mkdir()
    clean, killed = f"s3://{s3_env.bucket}/kill/clean", f"s3://{s3_env.bucket}/kill/killed"
    monkeypatch.setattr(engine, "get_source", lambda name: _source_class(marks, 0, "", env=env))
    _convert(raw, clean)
    monkeypatch.setattr(
        engine, "get_source", lambda name: _source_class(marks, 1, _victim_id(raw), where="upload", env=env)
    )
    _convert(raw, killed)
    assert len(list(marks.iterdir())) == 1, "the victim's worker was not killed"
    assert (tmp_path / "marks-half-uploaded").exists(), "the worker was not killed mid-upload"
    a, b = open_store(clean), open_store(killed)
    keys = sorted(a.list("shards/"))
    assert keys == sorted(b.list("shards/")) and len(keys) > 6
    assert all(a.read_bytes(k) == b.read_bytes(k) for k in keys)
    manifests = [pq.read_table(io.BytesIO(s.read_bytes("manifest.parquet"))) for s in (a, b)]
    assert manifests[0].equals(manifests[1]) and manifests[0].num_rows == 12


def test_a_worker_lost_on_every_try_is_one_line_and_the_rerun_completes(
    ray_session, raw: Path, tmp_path: Path, monkeypatch
) -> None:
    marks = tmp_path / "marks"
    marks.mkdir()
    monkeypatch.setattr(engine, "get_source", lambda name: _source_class(marks, -1, _victim_id(raw)))
    with pytest.raises(WorkerLost) as err:
        _convert(raw, tmp_path / "out")
    msg = str(err.value)
    assert "\n" not in msg and "shard_00001" in msg and "rerun the same command" in msg, msg
    assert f"lost {engine.RAY_TASK_RETRIES + 1} times" in msg
    assert len(list(marks.iterdir())) == engine.RAY_TASK_RETRIES + 1
    monkeypatch.undo()
    _convert(raw, tmp_path / "out")  # the rerun: the other shards are reused, the lost one is converted
    _convert(raw, tmp_path / "clean")
    assert _manifest_without_time(tmp_path / "out") == _manifest_without_time(tmp_path / "clean")
    assert _shard_bytes(tmp_path / "out") == _shard_bytes(tmp_path / "clean")
