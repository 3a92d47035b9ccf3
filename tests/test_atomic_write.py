"""The one atomic write (datakit.store.core.atomic_write / atomic_dir): whole or not at all, one temporary-name
scheme (``.tmp-<pid>-<uuid>-<name>``) used by every writer, so every stale-temporary clean-up knows it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from datakit import atomic_write, parse_temp_name, temp_path
from datakit.format.shards import write_shard
from datakit.schema import Sample
from datakit.store.core import LocalStore, atomic_dir
from pointdit.train import checkpoint as ckpt


def test_whole_or_not_at_all(tmp_path: Path) -> None:
    target = tmp_path / "a.bin"
    atomic_write(target, lambda f: f.write(b"old"))

    def half(f) -> None:
        f.write(b"new, half")
        raise OSError("killed mid-write")

    with pytest.raises(OSError, match="killed"):
        atomic_write(target, half)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"], "the temporary file is removed on failure"


def test_temp_names_are_unique_and_parse(tmp_path: Path) -> None:
    a, b = temp_path(tmp_path / "step_00000001.pt"), temp_path(tmp_path / "step_00000001.pt")
    assert a != b and a.parent == tmp_path
    assert parse_temp_name(a.name) == (os.getpid(), "step_00000001.pt")
    assert parse_temp_name(".tmp-42-last.pt") == (42, "last.pt")  # the names written before the uuid part
    assert parse_temp_name(".tmp-notes.pt") is None and parse_temp_name("step_00000001.pt") is None
    seen = []
    atomic_write(tmp_path / "x.json", lambda f: seen.append(Path(f.name).name))
    assert parse_temp_name(seen[0]) == (os.getpid(), "x.json")


def test_fsync_only_when_asked(tmp_path: Path, monkeypatch) -> None:
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd)))
    atomic_write(tmp_path / "a", lambda f: f.write(b"1"))
    atomic_write(tmp_path / "b", lambda f: f.write(b"1"), fsync=False)
    assert len(calls) == 1


def test_directory_whole_or_not_at_all(tmp_path: Path) -> None:
    final = tmp_path / "shard.zarr"
    with atomic_dir(final) as tmp:
        tmp.mkdir()
        (tmp / "v").write_text("1")
    with pytest.raises(RuntimeError), atomic_dir(final) as tmp:
        tmp.mkdir()
        (tmp / "v").write_text("2")
        raise RuntimeError("killed")
    assert (final / "v").read_text() == "1" and [p.name for p in tmp_path.iterdir()] == ["shard.zarr"]
    with atomic_dir(final) as tmp:
        tmp.mkdir()
        (tmp / "w").write_text("3")
    assert [p.name for p in final.iterdir()] == ["w"], "a rewritten directory replaces the old one whole"


def test_every_writer_renames_from_the_one_scheme(tmp_path: Path, monkeypatch) -> None:
    """Checkpoints (and the last.pt swap), store objects and shards are all renamed from a
    ``.tmp-<pid>-<uuid>-<final name>`` beside their final name."""
    renamed: list[tuple[str, str]] = []
    real = os.replace
    dirs = {tmp_path / "run" / "checkpoints", tmp_path / "store" / "parts", tmp_path / "out" / "shards"}

    def spy(src, dst) -> None:
        if Path(dst).parent in dirs:  # not zarr's own renames inside the temporary shard
            renamed.append((Path(src).name, Path(dst).name))
        real(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    state = {k: {} for k in ckpt.REQUIRED_KEYS} | {"step": 3, "model": {"w": torch.zeros(2)}}
    ckpt.save_checkpoint(tmp_path / "run", state)
    LocalStore(tmp_path / "store").write_bytes("parts/p.json", b"{}")
    img = np.zeros((4, 5, 3), np.uint8)
    pts = np.ones((4, 5, 3), np.float32)
    k = np.array([[5.0, 0, 2.5], [0, 5.0, 2.0], [0, 0, 1]], np.float32)
    sample = Sample(img, pts, np.ones((4, 5), bool), np.zeros((4, 5), bool), k, {"dataset": "t"})
    write_shard(tmp_path / "out", "shard_00000", [sample])
    finals = [dst for _, dst in renamed]
    assert finals == ["step_00000003.pt", "last.pt", "p.json", "shard_00000.zarr"], renamed
    for src, dst in renamed:
        assert parse_temp_name(src) == (os.getpid(), dst) and len(src) == len(
            f".tmp-{os.getpid()}-"
        ) + 9 + len(dst)
