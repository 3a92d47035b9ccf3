"""The trainer's side of the loader's batch contract: move a batch to the device, then widen it there.

``datakit.load.stream.PointMapStream`` sends ``image`` as uint8 (B,3,S,S) and ``points`` as float16 (B,3,S,S)
(float32 when a sample of the batch is stored as float32) across the DataLoader's process boundary:
11 bytes a pixel with the two bool masks instead of 26 for float32 image and points. Widening them is
one elementwise pass that belongs on the accelerator, not on a loader core, so it happens here, after the
copy: ``image`` -> float32 in [0, 1] (exactly ``image.float() / 255``), ``points`` -> float32 (exact: every
float16 is a float32). With CUDA the host tensors are page-locked (pinned) first, unless the DataLoader's
``pin_memory`` already did it, and copied with ``non_blocking=True``: the copy overlaps the previous step's
kernels and nothing here waits for the GPU.
"""

from __future__ import annotations

from typing import Any

import torch

TENSOR_KEYS = ("image", "points", "valid", "sky")
_POINT_DTYPES = (torch.float16, torch.float32)


def image_to_float(image: torch.Tensor) -> torch.Tensor:
    """uint8 image(s) -> float32 in [0, 1] on the tensor's own device (the one definition of that scaling)."""
    if image.dtype != torch.uint8:
        raise TypeError(f"image must be uint8 (the loader's batch contract), got {image.dtype}")
    return image.float().div_(255.0)


def _transfer(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    if device.type != "cuda":
        return t.to(device)
    if not t.is_pinned():
        t = t.pin_memory()
    return t.to(device, non_blocking=True)


def to_device(batch: dict[str, Any], device: torch.device | str) -> dict[str, Any]:
    """The batch on ``device`` with ``image`` float32 in [0, 1], ``points`` float32, ``valid``/``sky`` bool.

    The other keys (``id``, ``dataset``, ``step``, ``skipped``, ...) are passed through unchanged. A batch that
    does not follow the contract (a float image, float64 points, masks that are not bool) is an error naming
    the key, not something silently converted: it means a loader and a trainer of different versions.
    """
    device = torch.device(device)
    missing = [k for k in TENSOR_KEYS if k not in batch]
    if missing:
        raise KeyError(f"batch lacks {missing} (has {sorted(batch)})")
    if batch["image"].dtype != torch.uint8:
        raise TypeError(
            f"batch['image'] must be uint8 (the loader's batch contract), got {batch['image'].dtype}"
        )
    if batch["points"].dtype not in _POINT_DTYPES:
        raise TypeError(f"batch['points'] must be float16 or float32, got {batch['points'].dtype}")
    for key in ("valid", "sky"):
        if batch[key].dtype != torch.bool:
            raise TypeError(f"batch[{key!r}] must be bool, got {batch[key].dtype}")
    out = dict(batch)
    for key in TENSOR_KEYS:
        out[key] = _transfer(batch[key], device)
    out["image"] = image_to_float(out["image"])
    out["points"] = out["points"].float()
    return out


__all__ = ["TENSOR_KEYS", "image_to_float", "to_device"]
