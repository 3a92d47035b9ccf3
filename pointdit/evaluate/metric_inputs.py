"""Input conversion and validation shared by the alignment and the metric entry points.

The public functions of ``pointdit.evaluate.alignment`` and ``pointdit.evaluate.metrics`` accept numpy arrays or torch tensors and
check them here, once, before any computation; the formulas and the search behind them then assume clean input
(float64 tensors on one device, finite values inside the mask). Every error names the sample when one is given.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor

_NUMERIC_INT = (torch.int16, torch.int32, torch.int64, torch.uint8)


def where(sample_id: str | None) -> str:
    """The ``(sample ...)`` suffix of error messages; empty without a sample id."""
    return f" (sample {sample_id})" if sample_id else ""


def as_tensor(
    x: ArrayLike, name: str, sample_id: str | None, device: torch.device | None = None
) -> torch.Tensor:
    """numpy (zero-copy) or torch input as a detached tensor, moved to ``device`` when one is given."""
    if isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    elif isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        raise TypeError(
            f"{name} must be a numpy array or torch tensor, got {type(x).__name__}{where(sample_id)}"
        )
    if device is not None:
        t = t.to(device)
    return t


def as_float64(
    x: ArrayLike, name: str, sample_id: str | None, device: torch.device | None = None
) -> torch.Tensor:
    """Numeric input as float64: alignment and metrics are computed in double precision."""
    t = as_tensor(x, name, sample_id, device)
    if not (t.is_floating_point() or t.dtype in _NUMERIC_INT):
        raise TypeError(f"{name} must be numeric, got dtype {t.dtype}{where(sample_id)}")
    return t.to(torch.float64)


def as_mask(
    x: ArrayLike, shape: tuple[int, ...], sample_id: str | None, device: torch.device
) -> torch.Tensor:
    """A bool mask of the image's shape with at least one valid pixel."""
    m = as_tensor(x, "mask", sample_id, device)
    if m.dtype != torch.bool:
        raise TypeError(f"mask must be bool, got dtype {m.dtype}{where(sample_id)}")
    if tuple(m.shape) != tuple(shape):
        raise ValueError(f"mask has shape {tuple(m.shape)}, expected {tuple(shape)}{where(sample_id)}")
    if not bool(m.any()):
        raise ValueError(f"mask has no valid pixel{where(sample_id)}")
    return m


def check_points(pred: torch.Tensor, gt: torch.Tensor, sample_id: str | None) -> None:
    if gt.ndim != 3 or gt.shape[-1] != 3:
        raise ValueError(f"gt points must have shape (H, W, 3), got {tuple(gt.shape)}{where(sample_id)}")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred points shape {tuple(pred.shape)} != gt points shape {tuple(gt.shape)}{where(sample_id)}"
        )


def check_depth(pred: torch.Tensor, gt: torch.Tensor, sample_id: str | None) -> None:
    if gt.ndim != 2:
        raise ValueError(f"gt depth must have shape (H, W), got {tuple(gt.shape)}{where(sample_id)}")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred depth shape {tuple(pred.shape)} != gt depth shape {tuple(gt.shape)}{where(sample_id)}"
        )


def valid_values(mask: torch.Tensor, *maps: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Each (H, W, ...) map's values at the mask's pixels, in raster order (``x[mask]``, a gather ~3x faster)."""
    idx = mask.reshape(-1).nonzero().squeeze(1)
    return tuple(m.reshape(-1, *m.shape[2:]).index_select(0, idx) for m in maps)


def check_finite(x: torch.Tensor, name: str, sample_id: str | None) -> None:
    """``x`` holds the values inside the mask only. The sum is finite when every value is (one reduction, no
    temporary); only a non-finite sum, which overflow alone could also cause, runs the element-wise test."""
    if bool(torch.isfinite(x.sum())):
        return
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} has non-finite values inside the mask{where(sample_id)}")


def check_positive_depth(g: torch.Tensor, sample_id: str | None) -> None:
    """``g`` holds the ground-truth depths inside the mask only (the weights 1/g and the ratios need g > 0)."""
    if not bool((g > 0).all()):
        raise ValueError(f"gt depth <= 0 inside the mask{where(sample_id)}")


Select = Callable[..., tuple[torch.Tensor, ...]]


def checked_point_pair(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None, select: Select
) -> tuple[torch.Tensor, torch.Tensor]:
    """(pred, gt) points as float64 on gt's device, reduced by ``select(mask, p, q)`` (all valid pixels or the
    64x64 sample set) and checked finite there: the one entry check of every point alignment and metric."""
    q = as_float64(gt, "gt points", sample_id)
    p = as_float64(pred, "pred points", sample_id, q.device)
    check_points(p, q, sample_id)
    m = as_mask(mask, q.shape[:2], sample_id, q.device)
    p, q = select(m, p, q)
    check_finite(q, "gt points", sample_id)
    check_finite(p, "pred points", sample_id)
    return p, q


def checked_depth_pair(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike, sample_id: str | None, select: Select
) -> tuple[torch.Tensor, torch.Tensor]:
    """The depth counterpart of ``checked_point_pair``; ground truth must also be positive inside the mask."""
    g = as_float64(gt, "gt depth", sample_id)
    d = as_float64(pred, "pred depth", sample_id, g.device)
    check_depth(d, g, sample_id)
    m = as_mask(mask, g.shape, sample_id, g.device)
    d, g = select(m, d, g)
    check_finite(g, "gt depth", sample_id)
    check_finite(d, "pred depth", sample_id)
    check_positive_depth(g, sample_id)
    return d, g
