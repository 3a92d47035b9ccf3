"""Model: the network and the flow -- what a checkpoint's weights mean.

Owns ``network`` (PointDiT: patchify, token fusion, JiT blocks, head), ``configs`` (B / L / H and tiny),
``encoders`` (frozen DINOv3 or the linear patch embedding), ``normalize`` (point-map normalisation, the sky
sphere, loss weights) and ``flow`` (flow-matching time, noise, loss and the Euler sampler).
May import: torch and ``datakit`` (the face) only. Used by the trainer, evaluation and prediction.
"""

from __future__ import annotations

from datakit import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "PointDiT": ("pointdit.model.network", "PointDiT"),
    "build_model": ("pointdit.model.network", "build_model"),
    "ModelConfig": ("pointdit.model.configs", "ModelConfig"),
    "get_config": ("pointdit.model.configs", "get_config"),
    "config_names": ("pointdit.model.configs", "config_names"),
    "FlowConfig": ("pointdit.model.flow", "FlowConfig"),
    "training_loss": ("pointdit.model.flow", "training_loss"),
    "sample": ("pointdit.model.flow", "sample"),
    "normalize_points": ("pointdit.model.normalize", "normalize_points"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
