"""Build a ready-to-run model from a training checkpoint (for evaluation and prediction).

A checkpoint carries everything needed to run it again: ``model_config`` (the network), ``config["flow"]``
(how it was trained to be sampled: x- or v-prediction, t_eps, noise scale) and the weights (raw and two EMAs).
Evaluation and prediction must sample with the *checkpoint's* flow settings, or a v-prediction run would be
decoded as if it predicted x.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any

import torch

from pointdit.model.configs import ModelConfig
from pointdit.model.flow import FlowConfig
from pointdit.model.network import PointDiT, build_model
from pointdit.train.export import checkpoint_identity as export_identity
from pointdit.train.export import locate, read_checkpoint


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but no CUDA device is visible")
    return torch.device(device)


def resolve_checkpoint_path(path: str | Path) -> str:
    """Where a checkpoint argument points: a ``.pt`` file, or a DCP step directory (a run dir: its newest
    checkpoint of either format, ``pointdit.train.export.locate``)."""
    return locate(path).where


def checkpoint_identity(path: str | Path) -> dict[str, Any]:
    """What changes whenever the weights behind ``path`` change (resolved file, size, mtime): for caches."""
    return export_identity(path)


def flow_config_from_state(state: dict[str, Any]) -> FlowConfig:
    """The FlowConfig the checkpoint was trained with (defaults where the checkpoint records none)."""
    flow = (state.get("config") or {}).get("flow") or {}
    names = {f.name for f in dataclasses.fields(FlowConfig)}
    return FlowConfig(**{k: v for k, v in flow.items() if k in names})


def load_model_from_checkpoint(
    path: str | Path,
    resolution: int | None = None,
    device: str | torch.device = "auto",
    use_ema: bool = True,
    encoder_weights: str | None = None,
) -> tuple[PointDiT, dict[str, Any]]:
    """The checkpoint's model (``path``: a ``.pt`` file, a DCP step directory or a run dir, local or s3://) at
    ``resolution`` (default: the one it was trained at) with EMA-1 weights.

    The paper evaluates the 0.9999 EMA; ``use_ema=False`` takes the raw weights. A frozen DINOv3 is loaded
    from ``encoder_weights`` or the directory named in the checkpoint's config (never downloaded).
    Returns the model (eval mode) and the checkpoint state (``flow_config_from_state`` reads its sampler).
    """
    dev = resolve_device(device) if isinstance(device, str) else device
    state = read_checkpoint(path)  # a .pt file or a DCP checkpoint, read safely either way
    mdict = dict(state.get("model_config") or {})
    if not mdict:
        raise RuntimeError(f"{path}: checkpoint has no model_config")
    mcfg = ModelConfig.from_dict(mdict)
    if resolution is not None and int(resolution) != mcfg.resolution:
        if int(resolution) % mcfg.patch_size:
            raise ValueError(
                f"resolution {resolution} is not a multiple of the checkpoint's patch size {mcfg.patch_size}"
            )
        mcfg = ModelConfig.from_dict({**mdict, "resolution": int(resolution)})
    config = state.get("config") if isinstance(state.get("config"), dict) else {}
    train_model = config.get("model") or {}
    weights_dir = encoder_weights or mcfg.dinov3_weights or train_model.get("encoder_weights")
    model = build_model(mcfg, device=dev, encoder_weights=weights_dir if mcfg.encoder == "dinov3" else None)
    if use_ema and not state.get("ema1"):
        warnings.warn(f"{path}: checkpoint has no EMA-1 weights; using the raw weights", stacklevel=2)
    weights = state["ema1"] if use_ema and state.get("ema1") else state["model"]
    missing = [n for n, _ in model.trainable_named_parameters() if n not in weights]
    if missing:
        raise RuntimeError(f"{path}: checkpoint weights lack {len(missing)} parameters, e.g. {missing[:4]}")
    model.load_trainable_state_dict({**model.trainable_state_dict(), **weights}, strict=True)
    model.eval()
    return model, state
