"""A format-2 shard opens with plain zarr where datakit is installed: the ``zarr.codecs`` entry points.

Each check runs in a fresh interpreter outside the checkout (the checkout's own ``*.egg-info`` would
otherwise answer for the installed distribution), so nothing this test process imported (datakit, zarr's
registry as the shard writer left it) can stand in for the entry points.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures.shards import procedural_dataset

# never imports datakit: opens every shard with zarr alone and saves each array's every sample
PLAIN_ZARR = """
import json, sys, warnings
from pathlib import Path
import numpy as np
import zarr

shards, dst = Path(sys.argv[1]), Path(sys.argv[2])
report = {"datakit_before": sorted(m for m in sys.modules if m.split(".")[0] == "datakit"), "arrays": []}
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    for shard in sorted(shards.glob("*.zarr")):
        for gname, group in zarr.open_group(str(shard), mode="r").groups():
            for name in ("image", "points", "mask"):
                out = dst / shard.name / gname / f"{name}.npy"
                out.parent.mkdir(parents=True, exist_ok=True)
                np.save(out, group[name][...])
                report["arrays"].append(str(out.relative_to(dst)))
report["warnings"] = [str(w.message) for w in caught]
report["heavy"] = sorted({"torch", "cv2"} & set(sys.modules))
from zarr.registry import get_codec_class
report["codec_modules"] = [get_codec_class(c).__module__ + "." + get_codec_class(c).__qualname__
                           for c in ("datakit.pointmap", "datakit.image")]
print(json.dumps(report))
"""


def _run(code: str, *args: str, cwd: Path) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", code, *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return procedural_dataset(tmp_path_factory.mktemp("plain_zarr"), n=6, size=40, shard_size=4)


def test_plain_zarr_reads_every_array_as_the_project_reader_does(dataset: Path, tmp_path: Path) -> None:
    from datakit import ShardReader, read_manifest

    report = _run(PLAIN_ZARR, str(dataset / "shards"), str(tmp_path), cwd=tmp_path)
    assert report["datakit_before"] == []  # the user's code imported no datakit before opening the shard
    assert report["codec_modules"] == [
        "datakit.format.shard_codecs.PointMapCodec",
        "datakit.format.shard_codecs.ImageCodec",
    ]  # what zarr loaded through the entry points: the codec module alone
    assert report["warnings"] == []  # one implementation of each codec, nothing zarr had to choose between
    rows = read_manifest(dataset).to_pylist()
    assert len(rows) == 6 and len({r["shard"] for r in rows}) == 2
    reader = ShardReader(dataset)
    for r in rows:
        shard = Path(r["shard"]).name
        want = reader.read(r["shard"], r["group"], r["index"])
        for name, ref in zip(("image", "points", "mask"), want):
            got = np.load(tmp_path / shard / r["group"] / f"{name}.npy")[r["index"]]
            assert got.dtype == ref.dtype and got.shape == ref.shape, (r["id"], name)
            np.testing.assert_array_equal(got, ref, err_msg=f"{r['id']} {name}")
    assert len(report["arrays"]) == 3 * len({(r["shard"], r["group"]) for r in rows})


def test_the_codec_module_imports_light(tmp_path: Path) -> None:
    """What zarr imports through the entry point starts no zarr work and loads no torch or OpenCV."""
    code = (
        "import sys, json; import datakit.format.shard_codecs as m; "
        "print(json.dumps(sorted({'zarr', 'torch', 'cv2', 'pyarrow'} & set(sys.modules))))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == []


def test_register_zarr_codecs_and_the_entry_points_register_one_class_each(
    dataset: Path, tmp_path: Path
) -> None:
    """datakit's own path (``register_zarr_codecs()`` first, as the shard writer does) and zarr's entry points
    give zarr the same two classes: reading warns about nothing, and the registry holds one of each."""
    code = """
import json, sys, warnings
import zarr
from datakit.format import register_zarr_codecs
import datakit.format.shard_codecs as m
register_zarr_codecs()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    shard = sorted(__import__("pathlib").Path(sys.argv[1]).glob("*.zarr"))[0]
    for _, g in zarr.open_group(str(shard), mode="r").groups():
        g["points"][0], g["image"][0]
from zarr.registry import get_codec_class
print(json.dumps({"warnings": [str(w.message) for w in caught],
                  "same": [get_codec_class("datakit.pointmap") is m.PointMapCodec,
                           get_codec_class("datakit.image") is m.ImageCodec]}))
"""
    report = _run(code, str(dataset / "shards"), cwd=tmp_path)
    assert report == {"warnings": [], "same": [True, True]}
