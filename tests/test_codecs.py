"""Tests for datakit.raw.codecs: lossless round trips, byte/channel order against independently built bytes, and
CodecError (naming the file) for missing, truncated and garbage inputs.

Byte-layout checks use a tiny pure-python PNG encoder/decoder below, so they do not trust OpenCV's channel
conventions, which are exactly what the codecs must get right.
"""

from __future__ import annotations

import gzip
import pickle
import struct
import zlib
from pathlib import Path

import cv2
import h5py
import numpy as np
import OpenEXR
import pytest
import scipy.io

from datakit.raw import codecs as C
from datakit.raw.codecs import CodecError
from pipelines.real_data import missing_reason, real_data_path

H, W = 6, 10
RNG = np.random.default_rng(0)
HYPERSIM_DEPTH = real_data_path(
    "hypersim/ai_037_002/images/scene_cam_00_geometry_hdf5/frame.0000.depth_meters.hdf5"
)


# ------------------------------------------------------------------------------------------ pure-python PNG


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def png_encode(pixels: np.ndarray) -> bytes:
    """Minimal PNG writer (filter 0). pixels: uint8/uint16 (H, W) or (H, W, C) with C in PNG's own order."""
    a = pixels if pixels.ndim == 3 else pixels[..., None]
    h, w, c = a.shape
    color_type = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    depth = 16 if a.dtype == np.uint16 else 8
    rows = a.astype(">u2" if depth == 16 else np.uint8).reshape(h, -1).view(np.uint8).reshape(h, -1)
    raw = b"".join(b"\x00" + rows[r].tobytes() for r in range(h))
    ihdr = struct.pack(">IIBBBBB", w, h, depth, color_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(raw))
        + _png_chunk(b"IEND", b"")
    )


def png_decode(data: bytes) -> np.ndarray:
    """Minimal PNG reader (non-interlaced, 8/16-bit, any filter): samples in the file's own channel order."""
    pos, idat, ihdr = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind, payload = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", payload)
        elif kind == b"IDAT":
            idat += payload
        pos += 12 + n
    w, h, depth, color_type, _, _, interlace = ihdr
    assert interlace == 0
    c = {0: 1, 4: 2, 2: 3, 6: 4}[color_type]
    bpp = c * depth // 8
    stride = w * bpp
    raw = zlib.decompress(idat)
    out = np.zeros((h, stride), dtype=np.int64)
    prev = np.zeros(stride, dtype=np.int64)
    for r in range(h):
        ftype = raw[r * (stride + 1)]
        line = np.frombuffer(raw, np.uint8, stride, r * (stride + 1) + 1).astype(np.int64)
        cur = np.zeros(stride, dtype=np.int64)
        for i in range(stride):
            a = cur[i - bpp] if i >= bpp else 0
            b = prev[i]
            cc = prev[i - bpp] if i >= bpp else 0
            if ftype == 0:
                pred = 0
            elif ftype == 1:
                pred = a
            elif ftype == 2:
                pred = b
            elif ftype == 3:
                pred = (a + b) // 2
            else:
                p = a + b - cc
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - cc)
                pred = a if pa <= pb and pa <= pc else b if pb <= pc else cc
            cur[i] = (line[i] + pred) & 0xFF
        out[r], prev = cur, cur
    u8 = out.astype(np.uint8)
    if depth == 16:
        return u8.view(">u2").reshape(h, w, c).astype(np.uint16)
    return u8.reshape(h, w, c)


def assert_names_file(err: pytest.ExceptionInfo[CodecError], path: Path) -> None:
    assert path.name in str(err.value)
    assert err.value.path == str(path)
    assert str(err.value) == f"{path}: {err.value.reason}"


# ------------------------------------------------------------------------------------------ CodecError


def test_codec_error_message_attrs_and_pickle(tmp_path: Path) -> None:
    e = CodecError(tmp_path / "x.png", "bad")
    assert isinstance(e, ValueError)
    assert str(e) == f"{tmp_path / 'x.png'}: bad" and e.reason == "bad"
    e2 = pickle.loads(pickle.dumps(e))  # crosses worker processes
    assert (e2.path, e2.reason, str(e2)) == (e.path, e.reason, str(e))


# ------------------------------------------------------------------------------------------ 8-bit PNG / JPEG


def test_png_rgb_round_trip_and_channel_order(tmp_path: Path) -> None:
    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    p = tmp_path / "ünïcode ✓.png"  # non-ASCII path goes through np.fromfile/imdecode
    C.write_png_rgb(p, rgb)
    np.testing.assert_array_equal(C.read_png_rgb(p), rgb)
    np.testing.assert_array_equal(png_decode(p.read_bytes()), rgb)  # on disk in PNG R,G,B order
    q = tmp_path / "hand.png"
    q.write_bytes(png_encode(rgb))
    out = C.read_image_rgb(q)
    assert out.dtype == np.uint8 and out.shape == (H, W, 3) and out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb)
    np.testing.assert_array_equal(C.read_png_labels_rgb(q), rgb)


def test_png_rgb_gray_and_alpha(tmp_path: Path) -> None:
    g = RNG.integers(0, 256, (H, W), dtype=np.uint8)
    (tmp_path / "g.png").write_bytes(png_encode(g))
    np.testing.assert_array_equal(C.read_png_rgb(tmp_path / "g.png"), np.stack([g, g, g], -1))
    rgba = RNG.integers(0, 256, (H, W, 4), dtype=np.uint8)
    (tmp_path / "a.png").write_bytes(png_encode(rgba))
    np.testing.assert_array_equal(C.read_png_rgb(tmp_path / "a.png"), rgba[..., :3])
    np.testing.assert_array_equal(C.read_png_u8(tmp_path / "a.png"), rgba)  # RGBA order kept


def test_jpeg_accepted_but_not_as_labels(tmp_path: Path) -> None:
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[..., 0] = 200  # pure-ish red survives JPEG
    p = tmp_path / "photo.jpg"
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    p.write_bytes(buf.tobytes())
    out = C.read_image_rgb(p)
    assert out.shape == (16, 16, 3)
    assert np.abs(out.astype(int) - rgb).max() <= 4
    with pytest.raises(CodecError) as e:
        C.read_png_labels_rgb(p)
    assert_names_file(e, p)


def test_png_rgb_rejects_16_bit(tmp_path: Path) -> None:
    p = tmp_path / "deep.png"
    p.write_bytes(png_encode(np.ones((H, W, 3), np.uint16)))
    with pytest.raises(CodecError, match="8-bit") as e:
        C.read_png_rgb(p)
    assert_names_file(e, p)


def test_png_u8_round_trip_and_palette(tmp_path: Path) -> None:
    lab = RNG.integers(0, 256, (H, W), dtype=np.uint8)
    C.write_png_u8(tmp_path / "l.png", lab)
    out = C.read_png_u8(tmp_path / "l.png")
    assert out.shape == (H, W)
    np.testing.assert_array_equal(out, lab)
    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    C.write_png_u8(tmp_path / "c.png", rgb)
    np.testing.assert_array_equal(C.read_png_u8(tmp_path / "c.png"), rgb)
    np.testing.assert_array_equal(png_decode((tmp_path / "c.png").read_bytes()), rgb)

    from PIL import Image

    idx = RNG.integers(0, 5, (H, W), dtype=np.uint8)
    im = Image.fromarray(idx, mode="P")
    im.putpalette([10, 20, 30, 200, 0, 0, 0, 200, 0, 0, 0, 200, 90, 90, 90])
    im.save(tmp_path / "pal.png")
    np.testing.assert_array_equal(C.read_png_u8(tmp_path / "pal.png"), idx)  # indices, not colours


# ------------------------------------------------------------------------------------------ 16-bit PNG


def test_png_u16_round_trip(tmp_path: Path) -> None:
    d = RNG.integers(0, 65536, (H, W), dtype=np.uint16)
    d[0, 0], d[0, 1] = 0, 65535
    p = tmp_path / "d.png"
    C.write_png_u16(p, d)
    out = C.read_png_u16(p)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, d)
    np.testing.assert_array_equal(png_decode(p.read_bytes())[..., 0], d)


def test_png_u16_rejects_8_bit_and_multichannel(tmp_path: Path) -> None:
    p8 = tmp_path / "eight.png"
    g = RNG.integers(0, 256, (H, W), dtype=np.uint8)
    p8.write_bytes(png_encode(g))
    with pytest.raises(CodecError, match="16-bit") as e:
        C.read_png_u16(p8)
    assert_names_file(e, p8)
    out = C.read_png_u16(p8, allow_u8=True)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, g)  # values kept, not rescaled
    p3 = tmp_path / "three.png"
    p3.write_bytes(png_encode(np.ones((H, W, 3), np.uint16)))
    with pytest.raises(CodecError, match="single-channel") as e:
        C.read_png_u16(p3)
    assert_names_file(e, p3)


def test_png_float16_round_trip_and_bit_pattern(tmp_path: Path) -> None:
    z = RNG.uniform(0.1, 30.0, (H, W)).astype(np.float32)
    z[0, 0], z[0, 1] = 2.0, 0.0
    p = tmp_path / "x_0000.geometric.png"
    C.write_png_float16(p, z)
    out = C.read_png_float16(p)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, z.astype(np.float16).astype(np.float32))
    np.testing.assert_allclose(out, z, rtol=1e-3)
    raw = png_decode(p.read_bytes())[..., 0]
    assert raw[0, 0] == 0x4000 and raw[0, 1] == 0  # float16 2.0 bit pattern stored as the uint16 value
    # the dataset's own reading: uint16 values reinterpreted as float16
    q = tmp_path / "hand.png"
    q.write_bytes(png_encode(np.array([[0x3C00, 0x4200]], np.uint16)))
    np.testing.assert_array_equal(C.read_png_float16(q), [[1.0, 3.0]])


# ------------------------------------------------------------------------------------------ float32 in RGBA8


def test_png_float32_rgba_round_trip_exact(tmp_path: Path) -> None:
    z = RNG.uniform(0.0, 1e4, (H, W)).astype(np.float32)
    z[0] = 1e6
    z[1, 0], z[1, 1], z[1, 2] = np.inf, np.nan, -0.0
    for order in ("bgra", "rgba", "argb"):
        p = tmp_path / f"d_{order}.png"
        C.write_png_float32_rgba(p, z, channel_order=order)
        out = C.read_png_float32_rgba(p, channel_order=order)
        assert out.dtype == np.float32 and out.shape == (H, W)
        np.testing.assert_array_equal(out.view(np.uint32), z.view(np.uint32))  # bit exact, NaN included


def test_png_float32_rgba_byte_layout(tmp_path: Path) -> None:
    # float32 1.5 = 0x3FC00000 -> little-endian bytes 00 00 C0 3F
    assert np.array([1.5], "<f4").tobytes() == b"\x00\x00\xc0\x3f"
    z = np.full((2, 3), 1.5, np.float32)
    p = tmp_path / "tartan_depth.png"
    C.write_png_float32_rgba(p, z)
    # TartanAir/TartanGround's convention: OpenCV's B,G,R,A buffer is the byte sequence, so on disk R=C0, A=3F
    np.testing.assert_array_equal(png_decode(p.read_bytes())[0, 0], [0xC0, 0x00, 0x00, 0x3F])
    # ... which is what the dataset's own reader (imread unchanged, .view('<f4')) decodes
    np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).view("<f4")[..., 0], z)
    q = tmp_path / "rgba_order.png"
    C.write_png_float32_rgba(q, z, channel_order="rgba")
    np.testing.assert_array_equal(png_decode(q.read_bytes())[0, 0], [0x00, 0x00, 0xC0, 0x3F])
    # hand-made files, independent of our writer; datasets.md byte check: 5.0 -> PNG pixel (R,G,B,A)=(160,0,0,64)
    h = tmp_path / "hand.png"
    h.write_bytes(png_encode(np.array([[[0xC0, 0, 0, 0x3F], [160, 0, 0, 64]]], np.uint8)))
    np.testing.assert_array_equal(C.read_png_float32_rgba(h), [[1.5, 5.0]])
    h2 = tmp_path / "hand_rgba.png"
    h2.write_bytes(png_encode(np.array([[[0, 0, 0xC0, 0x3F], [0, 0, 160, 64]]], np.uint8)))
    np.testing.assert_array_equal(C.read_png_float32_rgba(h2, channel_order="rgba"), [[1.5, 5.0]])


def test_png_float32_rgba_rejects(tmp_path: Path) -> None:
    p = tmp_path / "rgb3.png"
    p.write_bytes(png_encode(np.zeros((H, W, 3), np.uint8)))
    with pytest.raises(CodecError, match="4-channel") as e:
        C.read_png_float32_rgba(p)
    assert_names_file(e, p)
    C.write_png_float32_rgba(p, np.zeros((H, W), np.float32))
    with pytest.raises(CodecError, match="permutation") as e:
        C.read_png_float32_rgba(p, channel_order="rgbb")
    assert_names_file(e, p)


# ------------------------------------------------------------------------------------------ EXR


def test_exr_rgb_channels_are_separate(tmp_path: Path) -> None:
    r, g, b = (RNG.standard_normal((H, W)).astype(np.float32) for _ in range(3))
    p = tmp_path / "rgb.exr"
    C.write_exr(p, {"R": r, "G": g, "B": b})
    assert C.exr_channels(p) == ["B", "G", "R"]  # not the package's packed "RGB" view
    out = C.read_exr(p)
    assert set(out) == {"R", "G", "B"}
    for name, ref in zip("RGB", (r, g, b), strict=True):
        assert out[name].dtype == np.float32 and out[name].shape == (H, W)
        np.testing.assert_array_equal(out[name], ref)
    np.testing.assert_array_equal(C.read_exr_channel(p, "G"), g)
    # a file written through the package's packed RGB view reads the same, per channel
    q = tmp_path / "packed.exr"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": np.stack([r, g, b], -1)}).write(str(q))
    np.testing.assert_array_equal(C.read_exr(q, ["R", "B"])["B"], b)
    C.write_exr(tmp_path / "split.exr", {"RGB": np.stack([r, g, b], -1)})
    assert C.exr_channels(tmp_path / "split.exr") == ["B", "G", "R"]


def test_exr_z_only_layered_and_half(tmp_path: Path) -> None:
    z = RNG.uniform(0.5, 80.0, (H, W)).astype(np.float32)
    z[0, 0] = np.inf  # MVS-Synth sky
    p = tmp_path / "synscapes_depth.exr"
    C.write_exr(p, {"Z": z})
    assert C.exr_channels(p) == ["Z"]
    np.testing.assert_array_equal(C.read_exr_channel(p, "Z"), z)
    q = tmp_path / "layers.exr"
    C.write_exr(q, {"depth.V": z, "Y": 2 * z})
    assert C.exr_channels(q) == ["Y", "depth.V"]
    np.testing.assert_array_equal(C.read_exr(q, ["depth.V"])["depth.V"], z)
    hq = tmp_path / "half.exr"
    C.write_exr(hq, {"Y": z}, half=True)
    y = C.read_exr_channel(hq, "Y")
    assert y.dtype == np.float32
    np.testing.assert_array_equal(y, z.astype(np.float16).astype(np.float32))
    np.testing.assert_allclose(y[np.isfinite(z)], z[np.isfinite(z)], rtol=1e-3)
    ids = np.arange(H * W, dtype=np.uint32).reshape(H, W) + (1 << 25)  # not exact in float32
    C.write_exr(tmp_path / "ids.exr", {"id": ids})
    np.testing.assert_array_equal(C.read_exr_channel(tmp_path / "ids.exr", "id"), ids)


def test_exr_missing_channel_names_file_and_available(tmp_path: Path) -> None:
    p = tmp_path / "urbansyn_depth.exr"
    C.write_exr(p, {"Y": np.ones((H, W), np.float32)})
    with pytest.raises(CodecError, match=r"missing EXR channel.*'Z'.*available: \['Y'\]") as e:
        C.read_exr(p, ["Z"])
    assert_names_file(e, p)
    with pytest.raises(CodecError) as e:
        C.read_exr_channel(p, "R")
    assert_names_file(e, p)
    with pytest.raises(CodecError, match="shape"):
        C.write_exr(tmp_path / "bad.exr", {"A": np.ones((2, 3)), "B": np.ones((3, 2))})


# ------------------------------------------------------------------------------------------ HDF5


def test_hdf5_round_trip_and_float16(tmp_path: Path) -> None:
    d = RNG.uniform(0.0, 10.0, (H, W)).astype(np.float32)
    d[0, 0] = np.nan  # Hypersim: NaN where no geometry
    p = tmp_path / "frame.0000.depth_meters.hdf5"
    C.write_hdf5(p, d)
    np.testing.assert_array_equal(C.read_hdf5(p), d)
    C.write_hdf5(p, d.astype(np.float16))
    with h5py.File(p) as f:
        assert f["dataset"].dtype == np.float16
    out = C.read_hdf5(p)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, d.astype(np.float16).astype(np.float32))
    C.write_hdf5(p, np.arange(6, dtype=np.int32).reshape(2, 3), key="other")
    assert C.read_hdf5(p, key="other").dtype == np.int32


def test_hdf5_missing_key(tmp_path: Path) -> None:
    p = tmp_path / "k.hdf5"
    C.write_hdf5(p, np.zeros((2, 2)), key="wrong")
    with pytest.raises(CodecError, match=r"missing HDF5 key 'dataset'.*wrong") as e:
        C.read_hdf5(p)
    assert_names_file(e, p)


@pytest.mark.skipif(not HYPERSIM_DEPTH.is_file(), reason=missing_reason(HYPERSIM_DEPTH))
def test_hdf5_real_hypersim_frame() -> None:
    d = C.read_hdf5(HYPERSIM_DEPTH)
    assert d.dtype == np.float32 and d.shape == (768, 1024)
    assert np.isfinite(d).all() and 0.1 < np.median(d) < 50.0  # metres, indoor room


# ------------------------------------------------------------------------------------------ npy


def test_npy_round_trip_and_refusals(tmp_path: Path) -> None:
    d = RNG.standard_normal((H, W)).astype(np.float32)
    p = tmp_path / "000000_left_depth.npy"
    C.write_npy(p, d)
    out = C.read_npy(p)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, d)
    np.testing.assert_array_equal(C.read_npy(p, mmap=True), d)
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(CodecError) as e:
        C.read_npy(obj)
    assert_names_file(e, obj)
    z = tmp_path / "arch.npz"
    np.savez(z, a=d)
    with pytest.raises(CodecError, match="npz") as e:
        C.read_npy(z)
    assert_names_file(e, z)


# ------------------------------------------------------------------------------------------ MATLAB


def test_mat_v5_and_v73_same_orientation(tmp_path: Path) -> None:
    depth = np.arange(15, dtype=np.float64).reshape(3, 5) * 0.5  # non-square: a transposition would show
    k = np.array([[3.0, 0, 2.5], [0, 3.0, 1.5], [0, 0, 1]], np.float32)
    vol = np.arange(24, dtype=np.int16).reshape(2, 3, 4)
    mask = np.array([[True, False, True]])
    variables = {"Depth": depth, "K_L": k, "vol": vol, "mask": mask}
    v5, v73 = tmp_path / "a_L.mat", tmp_path / "b_L.mat"
    C.write_mat_v5(v5, variables)
    C.write_mat_v73(v73, variables)
    # v7.3 looks like the real thing: MATLAB text header, version 0x0200, HDF5 at 512, column-major storage
    head = v73.read_bytes()[:128]
    assert head.startswith(b"MATLAB 7.3 MAT-file") and head[124:128] == b"\x00\x02IM"
    assert scipy.io.matlab.matfile_version(str(v73)) == (2, 0)
    with h5py.File(v73) as f:
        assert f["Depth"].shape == (5, 3) and f["Depth"].attrs["MATLAB_class"] == b"double"
    for p in (v5, v73):
        out = C.read_mat(p)
        assert set(out) == set(variables)
        np.testing.assert_array_equal(C.read_mat(p, "Depth"), depth)
        assert C.read_mat(p, "Depth").shape == (3, 5)
        assert C.read_mat(p, "K_L").dtype == np.float32
        np.testing.assert_array_equal(C.read_mat(p, "K_L"), k)
        np.testing.assert_array_equal(out["vol"], vol)
        np.testing.assert_array_equal(out["mask"].astype(bool), mask)
        assert out["Depth"][0, 4] == 2.0 and out["Depth"][2, 0] == 5.0


def test_mat_version_from_header_not_extension(tmp_path: Path) -> None:
    a = RNG.standard_normal((2, 7))
    v73_named_h5 = tmp_path / "really_v73.dat"
    v5_named_h5 = tmp_path / "really_v5.h5"
    C.write_mat_v73(v73_named_h5, {"x": a})
    C.write_mat_v5(v5_named_h5, {"x": a}, compress=True)
    np.testing.assert_array_equal(C.read_mat(v73_named_h5, "x"), a)
    np.testing.assert_array_equal(C.read_mat(v5_named_h5, "x"), a)
    # a plain HDF5 file (no MATLAB userblock) is read as v7.3 layout
    plain = tmp_path / "plain.mat"
    with h5py.File(plain, "w") as f:
        f["x"] = a.T
    np.testing.assert_array_equal(C.read_mat(plain, "x"), a)


@pytest.mark.parametrize("writer", [C.write_mat_v5, C.write_mat_v73])
def test_mat_missing_key_and_truncated(tmp_path: Path, writer) -> None:
    p = tmp_path / "eden_depth.mat"
    writer(p, {"Depth": RNG.standard_normal((20, 30))})
    with pytest.raises(CodecError, match=r"missing MAT variable 'K_L'.*Depth") as e:
        C.read_mat(p, "K_L")
    assert_names_file(e, p)
    data = p.read_bytes()
    t = tmp_path / "eden_trunc.mat"
    t.write_bytes(data[: len(data) // 2])
    with pytest.raises(CodecError) as e:
        C.read_mat(t, "Depth")
    assert_names_file(e, t)


# ------------------------------------------------------------------------------------------ PFM


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("shape", [(H, W), (H, W, 3)])
def test_pfm_round_trip(tmp_path: Path, little: bool, shape: tuple[int, ...]) -> None:
    a = RNG.standard_normal(shape).astype(np.float32)
    p = tmp_path / "disp.pfm"
    C.write_pfm(p, a, little_endian=little)
    out = C.read_pfm(p)
    assert out.dtype == np.float32 and out.shape == shape
    np.testing.assert_array_equal(out, a)


def test_pfm_byte_order_and_row_flip_hand_made(tmp_path: Path) -> None:
    # 2 wide, 2 tall; file stores the bottom row first
    top, bottom = (1.0, 2.0), (3.0, -4.5)
    be = tmp_path / "be.pfm"
    be.write_bytes(b"Pf\n2 2\n1.0\n" + struct.pack(">4f", *bottom, *top))
    le = tmp_path / "le.pfm"
    le.write_bytes(b"Pf\r\n2 2\r\n-1.0\r\n" + struct.pack("<4f", *bottom, *top))  # CRLF writer
    for p in (be, le):
        np.testing.assert_array_equal(C.read_pfm(p), [top, bottom])
    C.write_pfm(tmp_path / "w.pfm", np.array([top, bottom], np.float32), little_endian=False)
    assert (tmp_path / "w.pfm").read_bytes().endswith(struct.pack(">4f", *bottom, *top))
    assert (tmp_path / "w.pfm").read_bytes().startswith(b"Pf\n2 2\n1.0\n")


def test_pfm_size_mismatch(tmp_path: Path) -> None:
    p = tmp_path / "long.pfm"
    p.write_bytes(b"Pf\n2 2\n-1.0\n" + b"\x00" * 20)
    with pytest.raises(CodecError, match="mismatch") as e:
        C.read_pfm(p)
    assert_names_file(e, p)


# ------------------------------------------------------------------------------------------ JSON


def test_json_round_trips(tmp_path: Path) -> None:
    obj = [{"sequence_name": "abc-3_obj", "image": {"size": [4, 6]}, "f": 1.5, "ü": None}]
    C.write_json(tmp_path / "a.json", obj)
    assert C.read_json(tmp_path / "a.json") == obj
    C.write_json_gz(tmp_path / "frame_annotations_valid.jgz", obj)
    assert C.read_json_gz(tmp_path / "frame_annotations_valid.jgz") == obj
    p = tmp_path / "notgz.jgz"
    C.write_json(p, obj)
    with pytest.raises(CodecError, match="gzip") as e:
        C.read_json_gz(p)
    assert_names_file(e, p)
    q = tmp_path / "badinner.jgz"
    q.write_bytes(gzip.compress(b"{not json"))
    with pytest.raises(CodecError, match="JSON") as e:
        C.read_json_gz(q)
    assert_names_file(e, q)


# ------------------------------------------------------------------------------------------ corrupt inputs, all readers


def _good_file(kind: str, p: Path) -> None:
    z = RNG.uniform(1.0, 5.0, (24, 40)).astype(np.float32)
    if kind == "png_rgb":
        C.write_png_rgb(p, RNG.integers(0, 256, (24, 40, 3), dtype=np.uint8))
    elif kind == "png_u8":
        C.write_png_u8(p, RNG.integers(0, 256, (24, 40), dtype=np.uint8))
    elif kind == "png_u16":
        C.write_png_u16(p, RNG.integers(0, 65536, (24, 40), dtype=np.uint16))
    elif kind == "png_f16":
        C.write_png_float16(p, z)
    elif kind == "png_f32":
        C.write_png_float32_rgba(p, z)
    elif kind == "exr":
        C.write_exr(p, {"Z": RNG.standard_normal((24, 40)).astype(np.float32)})
    elif kind == "hdf5":
        C.write_hdf5(p, z, compression=None)
    elif kind == "npy":
        C.write_npy(p, z)
    elif kind == "mat5":
        C.write_mat_v5(p, {"Depth": z})
    elif kind == "mat73":
        C.write_mat_v73(p, {"Depth": z})
    elif kind == "pfm":
        C.write_pfm(p, z)
    elif kind == "json":
        C.write_json(p, {"a": list(range(50))})
    elif kind == "json_gz":
        C.write_json_gz(p, {"a": list(range(50))})
    else:
        raise AssertionError(kind)


READERS = {
    "png_rgb": (".png", C.read_png_rgb),
    "png_u8": (".png", C.read_png_u8),
    "png_u16": (".png", C.read_png_u16),
    "png_f16": (".png", C.read_png_float16),
    "png_f32": (".png", C.read_png_float32_rgba),
    "exr": (".exr", lambda p: C.read_exr(p, ["Z"])),
    "hdf5": (".hdf5", C.read_hdf5),
    "npy": (".npy", C.read_npy),
    "mat5": (".mat", lambda p: C.read_mat(p, "Depth")),
    "mat73": (".mat", lambda p: C.read_mat(p, "Depth")),
    "pfm": (".pfm", C.read_pfm),
    "json": (".json", C.read_json),
    "json_gz": (".jgz", C.read_json_gz),
}


@pytest.mark.parametrize("kind", sorted(READERS))
def test_reader_good_then_truncated_garbage_missing(tmp_path: Path, kind: str) -> None:
    ext, reader = READERS[kind]
    good = tmp_path / f"good_{kind}{ext}"
    _good_file(kind, good)
    reader(good)  # sanity: the untouched file reads
    data = good.read_bytes()
    cases = {
        f"trunc_{kind}{ext}": data[: len(data) // 2],
        f"trunc_tail_{kind}{ext}": data[:-7],
        f"garbage_{kind}{ext}": bytes(RNG.integers(0, 256, 300, dtype=np.uint8)),
        f"empty_{kind}{ext}": b"",
    }
    for name, payload in cases.items():
        p = tmp_path / name
        p.write_bytes(payload)
        with pytest.raises(CodecError) as e:
            reader(p)
        assert_names_file(e, p)
    missing = tmp_path / f"missing_{kind}{ext}"
    with pytest.raises(CodecError, match="not found") as e:
        reader(missing)
    assert_names_file(e, missing)
    # a directory where the file should be is reported as that, not as "file not found"
    folder = tmp_path / f"folder_{kind}{ext}"
    folder.mkdir()
    with pytest.raises(CodecError, match="is a directory, expected a file") as e:
        reader(folder)
    assert_names_file(e, folder)
    dangling = tmp_path / f"link_{kind}{ext}"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(CodecError, match="dangling symbolic link") as e:
        reader(dangling)


def test_writers_validate_input(tmp_path: Path) -> None:
    with pytest.raises(CodecError, match="uint8"):
        C.write_png_rgb(tmp_path / "x.png", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(CodecError, match="uint16"):
        C.write_png_u16(tmp_path / "x.png", np.zeros((2, 2), np.int32))
    with pytest.raises(CodecError, match="float"):
        C.write_png_float32_rgba(tmp_path / "x.png", np.zeros((2, 2), np.int32))
    with pytest.raises(CodecError, match="dtype"):
        C.write_mat_v73(tmp_path / "x.mat", {"s": np.array(["a"])})


# ------------------------------------------------------------------------------------------ .npy payload size


def test_npy_payload_must_match_header(tmp_path: Path) -> None:
    d = RNG.uniform(1.0, 5.0, (H, W)).astype(np.float32)
    p = tmp_path / "d.npy"
    C.write_npy(p, d)
    data = p.read_bytes()
    appended = tmp_path / "appended.npy"
    appended.write_bytes(data + bytes(range(32)))  # np.load alone reads this without complaint
    np.testing.assert_array_equal(np.load(appended), d)
    with pytest.raises(CodecError, match="32 bytes after its float32 \\[6, 10\\] array") as e:
        C.read_npy(appended)
    assert_names_file(e, appended)
    with pytest.raises(CodecError, match="32 bytes after"):
        C.read_npy(appended, mmap=True)
    short = tmp_path / "short.npy"
    short.write_bytes(data[:-32])
    with pytest.raises(
        CodecError, match="truncated .npy: header promises float32 \\[6, 10\\] = 240 bytes, file has 208"
    ):
        C.read_npy(short)
    C.write_npy(tmp_path / "v2.npy", d)  # exact size still reads
    np.testing.assert_array_equal(C.read_npy(tmp_path / "v2.npy"), d)


def test_require_file_names_the_real_cause(tmp_path: Path) -> None:
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(CodecError, match="a_file is a file, not a directory"):
        C.require_file(tmp_path / "a_file" / "depth.npy")
    with pytest.raises(CodecError, match="file not found$"):
        C.require_file(tmp_path / "no" / "such.npy")
    assert C.require_file(tmp_path / "a_file") == tmp_path / "a_file"


# ------------------------------------------------------------------------------------------ ArraySpec


def test_array_spec_dtype_rank_and_values(tmp_path: Path) -> None:
    from datakit.raw.arrayspec import ArraySpec

    spec = ArraySpec(
        "depth",
        kinds="f",
        ndim=(2,),
        finite_range=(1e-3, 1e5),
        nan_ok=True,
        posinf_ok=True,
        doc="float metres",
    )
    good = np.array([[0.0, 1.5, np.nan], [np.inf, 1e-3, 1e5]], np.float32)
    assert spec.check("f.npy", good) is good
    cases = {
        "dtype uint16 is not float": np.nan_to_num(good, posinf=0).astype(np.uint16),
        "has 3 dimensions": good[..., None],
        "values are -inf": np.where(np.isposinf(good), -np.inf, good),
        "1 of 6 values lie outside the plausible 0.001..100000 or 0": np.where(good == 1.5, 2e5, good),
        "lie outside.*e.g. -1.5": np.where(good == 1.5, -1.5, good),
        "lie outside.*e.g. 1e-05": np.where(good == 1.5, 1e-5, good),
        "empty array": np.zeros((0, 3), np.float32),
    }
    for message, arr in cases.items():
        with pytest.raises(CodecError, match=message) as e:
            spec.check(tmp_path / "d.npy", arr)
        assert str(tmp_path / "d.npy") in str(e.value) and "float metres" in str(e.value)
    with pytest.raises(CodecError, match="NaN"):
        ArraySpec("depth").check("x", good)
    ints = ArraySpec("depth", kinds="u", itemsizes=(2,), finite_range=(0, 20000))
    ints.check("x", np.array([[0, 20000]], np.uint16))
    with pytest.raises(CodecError, match="not unsigned integer of 16 bits"):
        ints.check("x", np.array([[0, 1]], np.uint8))
    with pytest.raises(CodecError, match="outside"):
        ints.check("x", np.array([[0, 30000]], np.uint16))
    rgb = ArraySpec("image", kinds="u", ndim=(3,), channels=(3,))
    with pytest.raises(CodecError, match="4 channels"):
        rgb.check("x", np.zeros((2, 2, 4), np.uint8))


def test_array_spec_catches_overwritten_bytes(tmp_path: Path) -> None:
    """32 overwritten data bytes in a float32 depth .npy keep its size and header: only the values can tell."""
    from datakit.raw.arrayspec import ArraySpec

    spec = ArraySpec("depth", finite_range=(1e-3, 1e7), nan_ok=True, posinf_ok=True)
    d = RNG.uniform(0.5, 80.0, (24, 40)).astype(np.float32)
    p = tmp_path / "d.npy"
    caught = 0
    for trial in range(50):
        C.write_npy(p, d)
        data = bytearray(p.read_bytes())
        at = len(data) - 4 * 200 - 32 * (trial % 7)
        data[at : at + 32] = np.random.default_rng(trial).integers(0, 256, 32, dtype=np.uint8).tobytes()
        p.write_bytes(bytes(data))
        arr = C.read_npy(p)  # structurally valid: the reader cannot know
        try:
            spec.check(p, arr)
        except CodecError as e:
            assert str(p) in str(e)
            caught += 1
    assert caught == 50
