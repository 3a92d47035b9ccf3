"""`pointdit predict`: letterbox geometry, camera recovery, the sky filter, PLY / PNG / npz outputs, bad inputs."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from plyfile import PlyData

from pipelines.real_data import missing_reason, real_data_path
from pointdit import predict as pr
from pointdit.predict import PredictConfig, letterbox, read_ply, recover_camera, run_predict, unletterbox
from tests.test_evaluate import make_checkpoint, one_torch_thread  # noqa: F401 (autouse fixture)

PHOTOS = real_data_path("images")
SHAPES = [(24, 40), (40, 24), (37, 53), (64, 64), (7, 200), (200, 9), (130, 90), (1, 1), (3, 500)]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    path, _ = make_checkpoint(tmp_path_factory.mktemp("predict") / "run", resolution=32)
    return path


def _write(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1]))
    return path


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


# ------------------------------------------------------------------------------------------------ letterbox


@pytest.mark.parametrize("size", [16, 64])
@pytest.mark.parametrize("hw", SHAPES)
def test_unletterbox_puts_each_prediction_on_its_pixel(hw, size):
    """Input pixel (r, c) gets the square pixel whose footprint in the input contains the pixel's centre."""
    h, w = hw
    square, box = letterbox(_image(h, w), size)
    assert square.shape == (size, size, 3)
    s = size / max(h, w)  # aspect kept: each side is its scaled length rounded (at least 1)
    assert max(box.rh, box.rw) == size
    assert abs(box.rh - h * s) <= 0.5 or box.rh == 1 and abs(box.rw - w * s) <= 0.5 or box.rw == 1
    assert box.top == (size - box.rh) // 2 and box.left == (size - box.rw) // 2
    coords = np.stack(np.mgrid[0:size, 0:size], -1)  # (i, j) of every square pixel
    back = unletterbox(coords, box)
    assert back.shape == (h, w, 2)
    i, j = back[..., 0] - box.top, back[..., 1] - box.left
    # never the padding
    assert (i >= 0).all() and (i < box.rh).all() and (j >= 0).all() and (j < box.rw).all()
    r, c = np.mgrid[0:h, 0:w]
    # footprint of square row i in input rows: [i h / rh, (i + 1) h / rh) contains r + 0.5 (integers: x2)
    assert ((2 * i * h <= (2 * r + 1) * box.rh) & ((2 * r + 1) * box.rh < 2 * (i + 1) * h)).all()
    assert ((2 * j * w <= (2 * c + 1) * box.rw) & ((2 * c + 1) * box.rw < 2 * (j + 1) * w)).all()


@pytest.mark.parametrize("hw", [(50, 200), (200, 50), (20, 30), (64, 64)])
def test_identity_model_returns_each_pixel_its_own_value(hw, monkeypatch):
    """A fake network that returns its input: the image's ramps come back on their own pixels, to within half
    a resized pixel (the nearest-neighbour footprint) plus the resize's rounding."""
    h, w = hw
    r, c = np.mgrid[0:h, 0:w]
    image = np.stack([c * 255 // max(w - 1, 1), r * 255 // max(h - 1, 1), np.full((h, w), 7)], -1).astype(
        np.uint8
    )
    monkeypatch.setattr(pr, "sample", lambda model, x, **kw: x * 255.0)
    model = SimpleNamespace(grid=(4, 4), patch_size=16)
    res = pr.predict_image(model, image, device="cpu")
    box = res["letterbox"]
    got = res["points"]
    assert got.shape == (h, w, 3)
    for ch, (n, n_resized) in enumerate(((w, box.rw), (h, box.rh))):
        step = 255 / max(n - 1, 1)  # ramp value per input pixel
        tol = step * (0.5 * max(n / n_resized, 1.0) + 0.5) + 1.0
        np.testing.assert_array_less(np.abs(got[..., ch] - image[..., ch].astype(np.float32)), tol)
    np.testing.assert_allclose(got[..., 2], 7.0, atol=0.51)


def test_letterbox_keeps_the_image_and_reflects_the_rest():
    image = _image(20, 40)
    square, box = letterbox(image, 40)
    assert (box.top, box.rh, box.left, box.rw) == (10, 20, 0, 40)
    np.testing.assert_array_equal(square[10:30], image)  # no resize needed: copied exactly
    np.testing.assert_array_equal(square[9], image[1])  # BORDER_REFLECT_101
    np.testing.assert_array_equal(square[30], image[18])


# ------------------------------------------------------------------------------------------------ camera


def _pinhole(h: int, w: int, f: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w] + 0.5
    z = 2.0 + 0.5 * np.sin(u / 7.0) + 0.3 * (v / h) + 0.05 * rng.random((h, w))
    return np.stack([(u - w / 2) * z / f, (v - h / 2) * z / f, z], -1)


def test_recover_camera_is_exact_on_a_pinhole():
    cam = _pinhole(30, 50, 42.0)
    shift = np.array([0.3, -0.2, 1.7])
    mask = np.ones((30, 50), bool)
    mask[:4, :9] = False
    c, f = recover_camera(cam - shift, mask)
    np.testing.assert_allclose(c, shift, atol=1e-9)
    assert f == pytest.approx(42.0, rel=1e-9)
    big = _pinhole(160, 150, 120.0)  # more than 20k pixels: subsampled, still exact
    c, f = recover_camera(big + np.array([0.0, 0.0, -0.5]), np.ones((160, 150), bool))
    np.testing.assert_allclose(c, [0.0, 0.0, 0.5], atol=1e-9)
    assert f == pytest.approx(120.0, rel=1e-9)
    c, f = recover_camera(cam, np.zeros((30, 50), bool))  # nothing to fit: a documented fallback
    assert np.isnan(f) and c[2] == 1.0


def test_predict_recovers_the_camera_in_input_pixels(monkeypatch):
    """A fake network that predicts the letterboxed region's pinhole geometry, shifted: predict_image returns
    the camera-frame points, the shift and the focal scaled back to input pixels."""
    h, w, size, f_sq = 30, 48, 64, 50.0
    shift = np.array([0.1, 0.2, 0.9])
    _, box = letterbox(_image(h, w), size)

    def fake(model, x, **kw):
        cam = _pinhole(box.rh, box.rw, f_sq)
        out = np.zeros((size, size, 3))
        out[box.top : box.top + box.rh, box.left : box.left + box.rw] = cam - shift
        return torch.from_numpy(out).permute(2, 0, 1)[None].float()

    monkeypatch.setattr(pr, "sample", fake)
    res = pr.predict_image(SimpleNamespace(grid=(8, 8), patch_size=8), _image(h, w), device="cpu")
    np.testing.assert_allclose(res["shift"], shift, atol=1e-4)
    k = res["intrinsics"]
    assert k[0, 0] == pytest.approx(f_sq * w / box.rw, rel=1e-4) and k[1, 1] == pytest.approx(
        f_sq * h / box.rh, rel=1e-4
    )
    assert (k[0, 2], k[1, 2]) == (w / 2, h / 2)
    np.testing.assert_allclose(res["camera_points"], res["points"] + shift.astype(np.float32), atol=1e-6)


# ------------------------------------------------------------------------------------------------ outputs


def test_sky_filter_ply_npz_and_depth_png(tmp_path, ckpt, monkeypatch):
    """Points with norm > 2.9 are dropped; the PLY holds exactly the kept pixels, in raster order, coloured by
    the input; the npz and the depth picture agree."""
    h, w = 27, 45
    image = _image(h, w, 1)
    path = _write(tmp_path / "in" / "scene.png", image)
    _, box = letterbox(image, 32)

    def fake(model, x, **kw):
        cam = _pinhole(32, 32, 30.0) - np.array([0.0, 0.0, 2.0])
        cam[:10] *= 4.0  # the top rows far away: "sky"
        cam[12, 3] = np.nan
        return torch.from_numpy(cam).permute(2, 0, 1)[None].float()

    monkeypatch.setattr(pr, "sample", fake)
    (ply,) = run_predict(
        PredictConfig(inputs=[str(path)], checkpoint=str(ckpt), out=str(tmp_path / "out"), device="cpu")
    )
    data = np.load(tmp_path / "out" / "scene.npz")
    pts, mask, cam = data["points"], data["mask"], data["camera_points"]
    assert pts.shape == (h, w, 3) and mask.shape == (h, w) and mask.dtype == bool
    norm_ok = np.isfinite(pts).all(-1) & (np.linalg.norm(pts, axis=-1) <= 2.9)
    np.testing.assert_array_equal(data["keep"], norm_ok)
    np.testing.assert_array_equal(mask, norm_ok & (cam[..., 2] > 0))
    assert 0 < mask.sum() < h * w
    xyz, rgb = read_ply(ply)
    assert xyz.shape == (int(mask.sum()), 3)
    np.testing.assert_array_equal(xyz, cam[mask])
    np.testing.assert_array_equal(rgb, image[mask])
    depth_png = cv2.imread(str(tmp_path / "out" / "scene_depth.png"))
    top = depth_png.shape[0] - h  # the caption naming the unit, above the picture
    assert top > 0 and depth_png.shape[1] > w  # the colour bar on the right
    assert (depth_png[top:, :w][~mask] == 0).all()  # dropped pixels are black
    index = json.loads((tmp_path / "out" / "predictions.json").read_text())
    assert index["images"][0]["kept_pixels"] == int(mask.sum()) and index["max_norm"] == 2.9


def test_ply_header_is_standard(tmp_path):
    pts = np.array([[0.0, 1.0, 2.0], [-1.5, 0.25, 3.0]], np.float32)
    pr.write_ply(tmp_path / "a.ply", pts, np.array([[1, 2, 3], [250, 128, 0]], np.uint8))
    data = (tmp_path / "a.ply").read_bytes()
    header = data[: data.index(b"end_header\n")].decode().splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    props = [line.split()[1:] for line in header if line.startswith("property")]
    assert props == [
        ["float", "x"],
        ["float", "y"],
        ["float", "z"],
        ["uchar", "red"],
        ["uchar", "green"],
        ["uchar", "blue"],
    ]
    assert len(data) - data.index(b"end_header\n") - 11 == 2 * 15
    vertex = PlyData.read(str(tmp_path / "a.ply"))["vertex"]  # the field's reader (plyfile, a dev dependency)
    np.testing.assert_array_equal(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1), pts)
    np.testing.assert_array_equal(vertex["red"], [1, 250])


def test_predict_ply_read_by_plyfile(tmp_path, ckpt, monkeypatch):
    """`pointdit predict`'s PLY as plyfile reads it: one vertex per kept pixel, float32 xyz equal to the
    predicted camera-frame points (the npz) in raster order, uchar colours equal to the input's pixels."""
    from pointdit.cli import main

    h, w = 21, 34
    image = _image(h, w, 3)
    path = _write(tmp_path / "in" / "room.png", image)

    def fake(model, x, **kw):  # a pinhole prediction with a far band (dropped as sky) and a NaN (dropped)
        cam = _pinhole(32, 32, 28.0) - np.array([0.0, 0.0, 2.0])
        cam[:9] *= 4.0
        cam[15, 7] = np.nan
        return torch.from_numpy(cam).permute(2, 0, 1)[None].float()

    monkeypatch.setattr(pr, "sample", fake)
    out = tmp_path / "out"
    assert main(["predict", str(path), "--checkpoint", str(ckpt), "--out", str(out), "--device", "cpu"]) == 0
    data = np.load(out / "room.npz")
    mask, cam = data["mask"], data["camera_points"]
    assert 0 < mask.sum() < h * w
    ply = PlyData.read(str(out / "room.ply"))
    assert [e.name for e in ply.elements] == ["vertex"] and ply["vertex"].count == int(mask.sum())
    vertex = ply["vertex"].data
    assert [vertex.dtype[k] for k in ("x", "red")] == [np.dtype("<f4"), np.dtype("u1")]
    np.testing.assert_array_equal(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1), cam[mask])
    np.testing.assert_array_equal(np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1), image[mask])


def test_real_model_on_a_folder_with_clashing_names(tmp_path, ckpt):
    """The real (tiny) network end to end: two inputs both called rgb.png get distinct outputs, and each PLY
    has one vertex per kept pixel."""
    a = _write(tmp_path / "s1" / "rgb.png", _image(24, 40, 2))
    b = _write(tmp_path / "s2" / "rgb.png", _image(50, 30, 3))
    plys = run_predict(
        PredictConfig(
            inputs=[str(a), str(b)], checkpoint=str(ckpt), out=str(tmp_path / "o"), steps=2, device="cpu"
        )
    )
    assert [p.name for p in plys] == ["s1_rgb.ply", "s2_rgb.ply"]
    for ply, (h, w) in zip(plys, [(24, 40), (50, 30)]):
        data = np.load(ply.with_suffix(".npz"))
        assert data["mask"].shape == (h, w) and np.isfinite(data["points"]).all()
        assert read_ply(ply)[0].shape[0] == int(data["mask"].sum())
        assert ply.with_name(ply.stem + "_depth.png").is_file()


def test_output_names_are_unique():
    paths = [Path("a/rgb.png"), Path("b/rgb.png"), Path("c/x.jpg"), Path("a/rgb.jpg")]
    assert pr.output_stems(paths) == ["a_rgb", "b_rgb", "x", "a_rgb_1"]


# ------------------------------------------------------------------------------------------------ bad inputs


def test_a_bad_image_is_an_error_naming_it(tmp_path, ckpt):
    good = _write(tmp_path / "imgs" / "good.png", _image(10, 12))
    (tmp_path / "imgs" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 definitely not a jpeg")
    (tmp_path / "imgs" / "empty.png").write_bytes(b"")
    (tmp_path / "imgs" / "notes.txt").write_text("ignored: not an image suffix")
    # fails before the model is loaded: the checkpoint does not even exist
    with pytest.raises(
        ValueError, match=r"(?s)2 of 3 inputs.*broken\.jpg: not a decodable.*empty\.png: the file is empty"
    ):
        run_predict(
            PredictConfig(
                inputs=[str(tmp_path / "imgs")], checkpoint=str(tmp_path / "no.pt"), out=str(tmp_path / "o")
            )
        )
    with pytest.raises(ValueError, match="broken.jpg"):
        pr.read_image(tmp_path / "imgs" / "broken.jpg")
    with pytest.raises(FileNotFoundError, match="missing.png"):
        run_predict(
            PredictConfig(
                inputs=[str(good), str(tmp_path / "missing.png")],
                checkpoint=str(ckpt),
                out=str(tmp_path / "o"),
            )
        )
    (tmp_path / "none").mkdir()
    with pytest.raises(FileNotFoundError, match="no images"):
        pr.collect_images([str(tmp_path / "none")])
    assert not (tmp_path / "o").exists()


def test_exif_orientation_and_grey_images(tmp_path):
    from PIL import Image

    rgb = _image(20, 30, 4)
    img = Image.fromarray(rgb)
    exif = img.getexif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    img.save(tmp_path / "rot.jpg", exif=exif.tobytes(), quality=95)
    assert pr.read_image(tmp_path / "rot.jpg").shape == (30, 20, 3)
    grey = np.arange(60, dtype=np.uint8).reshape(6, 10)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    out = pr.read_image(tmp_path / "g.png")
    assert out.shape == (6, 10, 3) and (out[..., 0] == grey).all()
    cv2.imwrite(str(tmp_path / "deep.png"), (grey.astype(np.uint16) * 256))
    assert pr.read_image(tmp_path / "deep.png").dtype == np.uint8


@pytest.mark.skipif(not PHOTOS.is_dir(), reason=missing_reason(PHOTOS))
def test_real_photographs(tmp_path, ckpt):
    photos = sorted(PHOTOS.glob("*.jpg"))[:2]
    plys = run_predict(
        PredictConfig(inputs=[str(p) for p in photos], checkpoint=str(ckpt), out=str(tmp_path), device="cpu")
    )
    for photo, ply in zip(photos, plys):
        h, w = pr.read_image(photo).shape[:2]
        data = np.load(ply.with_suffix(".npz"))
        assert data["points"].shape == (h, w, 3)
        assert read_ply(ply)[0].shape[0] == int(data["mask"].sum())


def test_cli_predict(tmp_path, ckpt, capsys):
    from pointdit.cli import main

    img = _write(tmp_path / "a.png", _image(20, 26))
    assert (
        main(
            ["predict", str(img), "--checkpoint", str(ckpt), "--out", str(tmp_path / "o"), "--device", "cpu"]
        )
        == 0
    )
    assert (tmp_path / "o" / "a.ply").is_file()
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    assert (
        main(["predict", str(tmp_path / "bad.png"), "--checkpoint", str(ckpt), "--out", str(tmp_path / "o")])
        == 2
    )
    assert "bad.png" in capsys.readouterr().err
