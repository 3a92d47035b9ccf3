"""Symbolic links in --src that point outside it are refused with one line, or followed only when asked for
(`datakit convert --follow-external-symlinks`); links that stay inside --src are read as usual (issue 20, item 3)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from datakit.cli import main as datakit_main
from datakit.format.manifest import read_manifest
from datakit.load.samples import iter_samples
from datakit.raw.codecs import read_png_rgb, write_png_rgb
from datakit.synth import SynthConfig, write_raw


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    path = tmp_path / "raw"
    write_raw(path, SynthConfig(n=3, size=(16, 24), seed=5), progress=False)
    return path


def _convert(raw: Path, out: Path, *extra: str) -> int:
    args = ["convert", "procedural", "--src", str(raw), "--out", str(out), "--no-ray", "--quiet", *extra]
    return datakit_main(args)


def _outside_image(tmp_path: Path) -> Path:
    """An image outside --src with the frame's shape but other pixels (so reading it would show)."""
    target = tmp_path / "elsewhere" / "secret.png"
    write_png_rgb(target, np.full((16, 24, 3), 7, np.uint8))
    return target


def test_file_link_out_of_src_is_refused_in_one_line(raw, tmp_path, capsys):
    target = _outside_image(tmp_path)
    link = raw / "scenes/train_000001/rgb.png"
    link.unlink()
    link.symlink_to(target)
    out = tmp_path / "out"
    assert _convert(raw, out) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(link) in err and str(target) in err and "--follow-external-symlinks" in err
    assert not (out / "manifest.parquet").exists()


def test_directory_link_out_of_src_is_refused(raw, tmp_path, capsys):
    """A scene folder linked to another disk: every file under it leaves --src."""
    scene = raw / "scenes/train_000002"
    moved = tmp_path / "other_disk" / "train_000002"
    shutil.move(scene, moved)
    scene.symlink_to(moved, target_is_directory=True)
    assert _convert(raw, tmp_path / "out") != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(scene) in err and str(moved) in err, err


def test_external_link_is_followed_only_when_asked(raw, tmp_path):
    target = _outside_image(tmp_path)
    link = raw / "scenes/train_000001/rgb.png"
    link.unlink()
    link.symlink_to(target)
    out = tmp_path / "out"
    assert _convert(raw, out, "--follow-external-symlinks") == 0
    assert read_manifest(out).num_rows == 3
    images = {s.sample_id: s.image for s in iter_samples(out)}
    followed = [i for i, im in images.items() if np.array_equal(im, read_png_rgb(target))]
    assert len(followed) == 1 and "train_000001" in followed[0]


def test_links_inside_src_are_read(raw, tmp_path):
    link = raw / "scenes/train_000001/rgb.png"
    inside = raw / "common" / "rgb_1.png"
    inside.parent.mkdir()
    shutil.move(link, inside)
    link.symlink_to(Path("../../common/rgb_1.png"))
    assert _convert(raw, tmp_path / "out") == 0
    assert read_manifest(tmp_path / "out").num_rows == 3
