"""Photometry on the device (``data.photometric_on_device``): the loader's shipped draws, applied by
``pointdit.train.device_augment`` on CPU tensors, give the CPU path's images; geometry and the switch-off stream
are untouched. Compared after the same quantisation (grey levels 0..255, the CPU's uint8): exact, every op."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from datakit import PHOTO_COLUMNS, PointMapStream
from datakit.load import augment as A
from pointdit.train import device_augment as D
from pointdit.train.batch import to_device
from tests.fixtures.shards import write_dataset


def _images() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    every = np.repeat(np.arange(256, dtype=np.uint8), 3).reshape(1, 256, 3)
    full = np.concatenate([np.repeat(every, 8, axis=0), rng.integers(0, 256, (24, 256, 3), dtype=np.uint8)])
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (5, 5), 1.0)
    return [full, smooth]


def _levels(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].float()


def _back(t: torch.Tensor) -> np.ndarray:
    return t[0].numpy().transpose(1, 2, 0)


def _f(v: float) -> torch.Tensor:
    return torch.tensor([v], dtype=torch.float64)


EXACT = [
    ("brightness", lambda i: A.adjust_brightness(i, 1.0734), lambda x: D.brightness(x, _f(1.0734))),
    ("contrast", lambda i: A.adjust_contrast(i, 0.9123), lambda x: D.contrast(x, _f(0.9123))),
    ("saturation", lambda i: A.adjust_saturation(i, 0.9321), lambda x: D.saturation(x, _f(0.9321))),
    ("hue+", lambda i: A.adjust_hue(i, 0.0321), lambda x: D.hue(x, D.hue_steps(_f(0.0321)))),
    ("hue-", lambda i: A.adjust_hue(i, -0.0489), lambda x: D.hue(x, D.hue_steps(_f(-0.0489)))),
    ("autocontrast", A.autocontrast, D.autocontrast),
    ("equalize", A.equalize, D.equalize),
    (
        "permute",
        lambda i: A.permute_channels(i, np.array([2, 0, 1])),
        lambda x: D.permute(x, torch.tensor([[2, 0, 1]])),
    ),
    ("grayscale", A.grayscale, D.grayscale),
]


@pytest.mark.parametrize("name,cpu,dev", EXACT, ids=[e[0] for e in EXACT])
def test_each_device_op_is_its_cpu_definition_exactly(name, cpu, dev) -> None:
    for img in _images():
        np.testing.assert_array_equal(_back(dev(_levels(img))), cpu(img).astype(np.float32), err_msg=name)


def test_blur_is_cv2s_fixed_point_blur_and_flat_channels_are_left_alone() -> None:
    for img in _images():
        sigmas = [0.1, 0.77, 1.0, 1.37, 1.66, 2.0]
        for sigma in sigmas:
            got = _back(D.blur(_levels(img), D.gaussian_kernels([sigma])))
            np.testing.assert_array_equal(got, A.gaussian_blur(img, sigma), err_msg=str(sigma))
        # a batch of samples with their own kernels at once (the radius differs per sample)
        x = _levels(img).expand(len(sigmas), -1, -1, -1)
        got = D.blur(x, D.gaussian_kernels(sigmas))
        for k, sigma in enumerate(sigmas):
            np.testing.assert_array_equal(got[k].numpy().transpose(1, 2, 0), A.gaussian_blur(img, sigma))
    flat = np.full((8, 8, 3), 77, np.uint8)
    np.testing.assert_array_equal(_back(D.autocontrast(_levels(flat))), A.autocontrast(flat))
    np.testing.assert_array_equal(_back(D.equalize(_levels(flat))), A.equalize(flat))
    with pytest.raises(ValueError, match="blur_sigma"):
        D.gaussian_kernels([2.5])


# every op likely, JPEG included (those samples stay on the CPU)
BUSY = replace(
    A.AugmentConfig.stage2(),
    blur_p=0.4,
    autocontrast_p=0.4,
    equalize_p=0.4,
    channel_permute_p=0.5,
    jpeg_p=0.3,
    grayscale_p=0.3,
)


@pytest.mark.parametrize("cfg", [A.AugmentConfig.stage2(), BUSY], ids=["stage2", "busy"])
def test_shipped_draws_applied_on_the_device_give_the_cpu_images(cfg) -> None:
    rng = np.random.default_rng(7)
    h, w, size, n = 40, 56, 32, 48
    image = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (5, 5), 1.0)
    points = rng.standard_normal((h, w, 3)).astype(np.float16)
    mask = rng.integers(0, 4, (h, w), dtype=np.uint8)
    cpu_img, dev_img = np.empty((n, 3, size, size), np.uint8), np.empty((n, 3, size, size), np.uint8)
    rows = np.full((n, len(PHOTO_COLUMNS)), np.nan)
    for j in range(n):
        outs = []
        for img_out, row in ((cpu_img[j], None), (dev_img[j], rows[j])):
            pts, msk = np.empty((3, size, size), np.float16), np.empty((size, size), np.uint8)
            A.augment_into(image, points, mask, cfg, A.sample_rng(5, j, "s"), img_out, pts, msk, row)
            outs.append((pts.tobytes(), msk.tobytes()))
        assert outs[0] == outs[1]  # geometry is the same either way
    on_dev = rows[:, 0] == 1.0
    assert on_dev.sum() >= n // 3 and (~on_dev).sum() >= (1 if cfg is BUSY else 0)
    # JPEG samples: augmented whole on the CPU, the same image as the CPU path, nothing left to do
    np.testing.assert_array_equal(dev_img[~on_dev], cpu_img[~on_dev])
    assert np.all(rows[~on_dev] == 0.0)
    batch = {
        "image": torch.from_numpy(dev_img),
        "points": torch.zeros((n, 3, size, size), dtype=torch.float16),
        "valid": torch.ones((n, size, size), dtype=torch.bool),
        "sky": torch.zeros((n, size, size), dtype=torch.bool),
        "photometric": torch.from_numpy(rows),
    }
    on = D.augment_on_device(to_device(batch, "cpu"), batch)
    got = (on["image"] * 255.0).round()
    assert torch.equal(on["image"], got / 255.0)  # grey levels, as to_device makes them of a uint8 image
    np.testing.assert_array_equal(got.numpy(), cpu_img)  # the CPU path's images, bit for bit
    assert (got.numpy()[on_dev] != dev_img[on_dev]).any()  # the device did change the images it was given
    used = rows[on_dev]
    for col in ("blur", "autocontrast", "equalize", "permute", "grayscale"):  # every op took part
        assert cfg is not BUSY or used[:, D.COL[col]].any(), col


def test_stream_ships_draws_only_when_switched_on(tmp_path) -> None:
    ds = write_dataset(tmp_path / "d", "coords", 10, 48, 64, shard_size=4)
    kw = dict(seed=3, augment="stage2", batch_size=5, steps=3)
    off = list(PointMapStream(ds, 32, **kw))
    on = list(PointMapStream(ds, 32, photometric_on_device=True, **kw))
    for a, b in zip(off, on, strict=True):
        assert "photometric" not in a
        assert b["photometric"].shape == (5, len(PHOTO_COLUMNS)) and b["photometric"].dtype == torch.float64
        assert a["id"] == b["id"]
        for key in ("points", "valid", "sky"):
            assert torch.equal(a[key], b[key])
        # colour jitter runs on every sample: the images differ until the device applies the draws
        assert not torch.equal(a["image"], b["image"])
        dev = D.augment_on_device(to_device(b, "cpu"), b)["image"]
        assert torch.equal(dev, to_device(a, "cpu")["image"])  # ... and then they are the CPU path's
    ev = list(PointMapStream(ds, 32, train=False, photometric_on_device=True, seed=3, batch_size=5))
    assert all(torch.all(b["photometric"] == 0) for b in ev)  # evaluation: nothing random, nothing to do


def test_augment_on_device_leaves_a_batch_without_draws_alone_and_checks_shapes() -> None:
    on = {"image": torch.rand(2, 3, 8, 8)}
    assert D.augment_on_device(dict(on), {})["image"] is on["image"]
    with pytest.raises(ValueError, match="photometric params"):
        D.apply_photometric_batch(on["image"], torch.zeros(3, len(PHOTO_COLUMNS), dtype=torch.float64))
    from pointdit.train.config import TrainConfig

    assert TrainConfig().data.photometric_on_device is False  # off unless asked for
