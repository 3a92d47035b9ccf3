"""pointdit.train.batch.to_device: the trainer's side of the loader contract (uint8 / float16 in, float32 on the device)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointdit.train.batch import image_to_float, to_device


def _batch(points_dtype: torch.dtype = torch.float16) -> dict:
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (2, 3, 8, 8), generator=g, dtype=torch.uint8)
    image[0, 0, 0, 0], image[0, 0, 0, 1] = 0, 255  # both ends of the range
    points = (torch.randn(2, 3, 8, 8, generator=g) * 40).to(points_dtype)
    if points_dtype == torch.float32:
        points[1, 2, 3, 4] = 70000.0  # a float32-stored far point: beyond float16
    valid = torch.rand(2, 8, 8, generator=g) > 0.3
    return {"image": image, "points": points, "valid": valid, "sky": ~valid, "id": ["a", "b"], "step": 7}


@pytest.mark.parametrize("points_dtype", [torch.float16, torch.float32])
def test_to_device_widens_exactly(points_dtype: torch.dtype) -> None:
    batch = _batch(points_dtype)
    out = to_device(batch, "cpu")
    assert out["image"].dtype == torch.float32 and out["points"].dtype == torch.float32
    # image / 255 exactly, in [0, 1] with both ends reached; every 0..255 value maps to its own float
    assert torch.equal(out["image"], batch["image"].to(torch.float32) / 255)
    assert float(out["image"].min()) == 0.0 and float(out["image"].max()) == 1.0
    # the stored values exactly (float16 -> float32 is a widening, float32 passes through)
    np.testing.assert_array_equal(out["points"].numpy(), batch["points"].numpy().astype(np.float32))
    if points_dtype == torch.float32:
        assert float(out["points"][1, 2, 3, 4]) == 70000.0
    assert torch.equal(out["valid"], batch["valid"]) and torch.equal(out["sky"], batch["sky"])
    assert out["id"] == ["a", "b"] and out["step"] == 7  # the rest passes through
    assert batch["image"].dtype == torch.uint8  # the input batch is not modified
    ramp = torch.arange(256, dtype=torch.uint8)
    assert torch.unique(image_to_float(ramp)).numel() == 256


def test_to_device_refuses_batches_outside_the_contract() -> None:
    with pytest.raises(TypeError, match=r"batch\['image'\] must be uint8.*float32"):
        to_device({**_batch(), "image": torch.zeros(2, 3, 8, 8)}, "cpu")
    with pytest.raises(TypeError, match=r"batch\['points'\] must be float16 or float32.*float64"):
        to_device({**_batch(), "points": torch.zeros(2, 3, 8, 8, dtype=torch.float64)}, "cpu")
    with pytest.raises(TypeError, match=r"batch\['valid'\] must be bool"):
        to_device({**_batch(), "valid": torch.zeros(2, 8, 8, dtype=torch.uint8)}, "cpu")
    with pytest.raises(KeyError, match="sky"):
        to_device({k: v for k, v in _batch().items() if k != "sky"}, "cpu")


def test_cuda_path_pins_copies_non_blocking_and_casts_after_the_copy(monkeypatch) -> None:
    """The CUDA branch without a GPU: record what would cross the bus and how.

    What is copied must still be uint8 / float16 (the cast happens on the device, after the copy), from
    pinned memory, with non_blocking=True; tensors the DataLoader already pinned are not pinned again."""
    calls: list[tuple] = []
    pinned: set[int] = set()

    def fake_is_pinned(self: torch.Tensor) -> bool:
        return self.data_ptr() in pinned

    def fake_pin(self: torch.Tensor) -> torch.Tensor:
        calls.append(("pin", self.dtype))
        t = self.clone()
        pinned.add(t.data_ptr())
        return t

    real_to = torch.Tensor.to

    def fake_to(self: torch.Tensor, *args, **kwargs):
        dev = args[0] if args else kwargs.get("device")
        if isinstance(dev, torch.device) and dev.type == "cuda":
            calls.append(("copy", self.dtype, self.data_ptr() in pinned, kwargs.get("non_blocking", False)))
            return self
        return real_to(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "is_pinned", fake_is_pinned)
    monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    monkeypatch.setattr(torch.Tensor, "to", fake_to)
    batch = _batch()
    pinned.add(batch["valid"].data_ptr())  # as if DataLoader(pin_memory=True) had pinned it
    out = to_device(batch, "cuda")
    copies = [c for c in calls if c[0] == "copy"]
    assert [c[1] for c in copies] == [torch.uint8, torch.float16, torch.bool, torch.bool]
    assert all(c[2] and c[3] for c in copies)  # from pinned memory, non-blocking
    assert [c for c in calls if c[0] == "pin"] == [
        ("pin", torch.uint8),
        ("pin", torch.float16),
        ("pin", torch.bool),
    ]
    assert out["image"].dtype == torch.float32 and out["points"].dtype == torch.float32
