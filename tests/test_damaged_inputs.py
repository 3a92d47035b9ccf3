"""Damaged raw inputs end in failures.parquet with their cause, never in the shards (issue 20, item 3).

Each case writes a converter's fixture in the dataset's own layout, damages one file the way the damage campaign
did (values that keep the file's structure, or a decoder that only warns), converts it with the real engine and
checks: the damaged sample is listed in failures with a reason naming the file and the problem, it is not in the
manifest, and the undamaged samples still convert.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_failures, read_manifest
from datakit.raw.codecs import read_exr_channel, read_hdf5, write_exr, write_hdf5, write_mat_v5, write_png_u8
from tests.fixtures.eden import write_eden
from tests.fixtures.hypersim import CAMERAS, camera_row, write_camera_csv, write_frame
from tests.fixtures.irs import write_irs
from tests.fixtures.urbansyn import write_urbansyn
from tests.fixtures.vkitti2 import write_vkitti2


def _convert(source: str, root: Path, out: Path) -> tuple[dict[str, str], list[str], int]:
    """(failure reason by id, manifest ids, discovered) of a real in-process conversion."""
    report = convert(ConvertConfig(source=source, src=root, out=out, use_ray=False, progress=False))
    failures = {f["id"]: f["reason"] for f in read_failures(out)}
    ids = read_manifest(out).column("id").to_pylist()
    assert report.discovered == report.converted + report.failed
    return failures, ids, report.discovered


def _assert_failed(source: str, root: Path, out: Path, sample: str, file: Path, *cause: str) -> None:
    failures, ids, discovered = _convert(source, root, out)
    full = f"{source}/{sample}"
    assert full in failures, (full, failures)
    assert full not in ids
    assert list(failures) == [full] and len(ids) == discovered - 1  # the others still convert
    assert str(file) in failures[full], failures[full]
    for words in cause:
        assert words in failures[full], failures[full]


# -- a JPEG that libjpeg only warns about --------------------------------------------------------------------------


def _libjpeg_warning(data: bytes) -> str:
    """What libjpeg prints on the C stderr while OpenCV decodes ``data`` (the test's oracle, not the fix)."""
    with tempfile.TemporaryFile() as err:
        saved = os.dup(2)
        os.dup2(err.fileno(), 2)
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        err.seek(0)
        assert img is not None  # OpenCV returns an image: nothing but the warning says it is wrong
        return err.read().decode(errors="replace")


def _flip_until_libjpeg_warns(path: Path) -> None:
    data = path.read_bytes()
    sos = data.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(data[sos + 2 : sos + 4], "big")
    for i in range(start + 8, len(data) - 2):  # inside the entropy-coded data
        damaged = bytearray(data)
        damaged[i] ^= 0xFF
        if b"\xff" in damaged[i - 1 : i + 2]:
            continue  # a marker byte would be a different damage (and libjpeg may stop outright)
        if "Corrupt JPEG data" in _libjpeg_warning(bytes(damaged)):
            path.write_bytes(bytes(damaged))
            return
    raise AssertionError(f"no single-byte flip in {path} makes libjpeg warn")


def test_jpeg_with_flipped_bytes_fails(tmp_path):
    root = tmp_path / "raw"
    write_vkitti2(root, scenes=(("Scene01", "clone"),), cameras=(0,), frames=(0, 1))
    jpg = root / "Scene01/clone/frames/rgb/Camera_0/rgb_00001.jpg"
    _flip_until_libjpeg_warns(jpg)
    _assert_failed(
        "vkitti2", root, tmp_path / "out", "Scene01_clone/Camera_0/00001", jpg, "Corrupt JPEG data"
    )


def test_single_channel_class_png_fails(tmp_path):
    """A grey class map matches no class colour: read as RGB it would silently lose every sky pixel."""
    root = tmp_path / "raw"
    write_vkitti2(root, scenes=(("Scene01", "clone"),), cameras=(0,), frames=(0, 1))
    png = root / "Scene01/clone/frames/classSegmentation/Camera_0/classgt_00000.png"
    write_png_u8(png, cv2.imread(str(png))[..., 0])
    _assert_failed("vkitti2", root, tmp_path / "out", "Scene01_clone/Camera_0/00000", png, "1 channel")


# -- values that keep the file's structure --------------------------------------------------------------------


def test_eden_uint16_millimetres_fail(tmp_path):
    """uint16 millimetres read as metres would lie 1000x too far yet inside the plausible range."""
    root = tmp_path / "raw"
    write_eden(root)
    mat = root / "Depth/0001/clear/0000_L.mat"
    from datakit.raw.codecs import read_mat

    metres = np.asarray(read_mat(mat, "Depth"))
    mm = np.where(np.isfinite(metres), np.rint(metres * 1000), 0).astype(np.uint16)
    write_mat_v5(mat, {"Depth": mm})
    _assert_failed("eden", root, tmp_path / "out", "0001/clear/left/0000", mat, "dtype uint16")


def test_urbansyn_depth_1e30_fails(tmp_path):
    root = tmp_path / "raw"
    write_urbansyn(root, exr1_ids=())
    exr = root / "depth/depth_0001.exr"
    value = read_exr_channel(exr, "Y")
    value[12, 20] = 1e30 / 1e5  # 1e30 m on a non-sky (road) pixel
    write_exr(exr, {"Y": value})
    _assert_failed("urbansyn", root, tmp_path / "out", "urbansyn/cam0/0001", exr, "outside the plausible")


def _hypersim(root: Path) -> None:
    m = CAMERAS["ai_001_001"]
    write_camera_csv(root / "metadata_camera_parameters.csv", [camera_row("ai_001_001", m)])
    for fid in (0, 1):
        write_frame(root, "ai_001_001", "cam_00", fid, m)


def test_hypersim_60_km_indoors_fails(tmp_path):
    root = tmp_path / "raw"
    _hypersim(root)
    h5 = root / "ai_001_001/images/scene_cam_00_geometry_hdf5/frame.0001.depth_meters.hdf5"
    depth = read_hdf5(h5)
    depth[15, 20] = 60000.0  # float16 holds it: 60 km in a room
    write_hdf5(h5, depth.astype(np.float16))
    _assert_failed("hypersim", root, tmp_path / "out", "ai_001_001/cam_00/0001", h5, "outside the plausible")


def test_hypersim_nan_colour_fails(tmp_path):
    root = tmp_path / "raw"
    _hypersim(root)
    h5 = root / "ai_001_001/images/scene_cam_00_final_hdf5/frame.0000.color.hdf5"
    color = read_hdf5(h5)
    color[15, 20, 1] = np.nan
    write_hdf5(h5, color)
    _assert_failed("hypersim", root, tmp_path / "out", "ai_001_001/cam_00/0000", h5, "NaN")


def test_irs_disparity_1e30_fails(tmp_path):
    root = tmp_path / "raw"
    write_irs(root)
    exr = root / "IRSDataset/Home/TestRoom/d_00002.exr"
    disp = read_exr_channel(exr, "G")
    disp[12, 20] = 1e30  # z = 48 / 1e30 m: valid and tiny without the range check
    write_exr(exr, {"G": disp})
    _assert_failed(
        "irs", root, tmp_path / "out", "IRSDataset/Home/TestRoom/left/00002", exr, "outside the plausible"
    )
