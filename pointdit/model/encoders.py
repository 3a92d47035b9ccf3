"""Image encoders: the frozen 4-layer DINOv3 of the paper, and the learnable linear patch embedding (ablation c).

Both map an image (B, 3, H, W) in [0, 1] to patch tokens (B, (H/p)(W/p), C) in row-major grid order;
``patch_size`` and ``out_dim`` tell the model how to align and fuse them with the point-map tokens.

DINOv3 goes through ``transformers`` (``DINOv3ViTModel``) and is loaded only from a local directory written by
``save_pretrained`` (or a downloaded ``facebook/dinov3-*`` snapshot): nothing is ever fetched. It is frozen
for good: ``requires_grad`` is off, it stays in ``eval()`` even when the model trains (in train mode DINOv3
randomly rescales its RoPE coordinates, which would change the features), and it runs under ``no_grad``.
"""

from __future__ import annotations

import os
import warnings
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

if TYPE_CHECKING:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    from pointdit.model.configs import ModelConfig

# DINOv3ViTConfig kwargs of the released LVD-1689M backbones (facebookresearch/dinov3 hub/backbones.py and the
# HF conversions); used to build the encoder without weights (parameter counts, meta device, tests).
DINOV3_PRESETS: dict[str, dict[str, Any]] = {
    "vitb16": dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12),
    "vitl16": dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=24, num_attention_heads=16),
    "vith16plus": dict(
        hidden_size=1280,
        intermediate_size=5120,
        num_hidden_layers=32,
        num_attention_heads=20,
        hidden_act="silu",
        use_gated_mlp=True,
    ),
    # 4 layers of width 32: small enough to save_pretrained in a test.
    "tiny-test": dict(hidden_size=32, intermediate_size=64, num_hidden_layers=4, num_attention_heads=2),
}
_DINOV3_COMMON = dict(patch_size=16, num_register_tokens=4, rope_theta=100.0, key_bias=False)
HF_NAMES = {
    "vitb16": "facebook/dinov3-vitb16-pretrain-lvd1689m",
    "vitl16": "facebook/dinov3-vitl16-pretrain-lvd1689m",
    "vith16plus": "facebook/dinov3-vith16plus-pretrain-lvd1689m",
}


def dinov3_hf_config(spec: str | dict[str, Any]) -> DINOv3ViTConfig:
    """A ``DINOv3ViTConfig`` from a preset name or a dict of its kwargs."""
    from transformers import DINOv3ViTConfig

    if isinstance(spec, str):
        if spec not in DINOV3_PRESETS:
            raise KeyError(
                f"unknown DINOv3 preset {spec!r}; choose one of {list(DINOV3_PRESETS)} or pass a dict"
            )
        spec = dict(_DINOV3_COMMON, **DINOV3_PRESETS[spec])
    return DINOv3ViTConfig(**spec)


def uniform_layers(depth: int) -> tuple[int, ...]:
    """DPT's four evenly spaced blocks, 0-based: i * depth / 4 - 1 (12 -> 2,5,8,11; 24 -> 5,11,17,23)."""
    if depth < 4 or depth % 4:
        raise ValueError(f"cannot pick four uniform layers from a depth of {depth}; give dinov3_layers")
    return tuple(i * depth // 4 - 1 for i in range(1, 5))


def load_dinov3(path: str | os.PathLike, preset: str | dict[str, Any] | None = None) -> DINOv3ViTModel:
    """``DINOv3ViTModel.from_pretrained`` on a local directory only; clear errors instead of a download."""
    from transformers import DINOv3ViTModel

    path = os.fspath(path)
    hint = (
        "Put the weights there first: a directory holding config.json and model.safetensors, e.g. a snapshot of "
        f"the gated Hugging Face repo {HF_NAMES.get(preset, 'facebook/dinov3-<arch>-pretrain-lvd1689m')} "
        "(accept the licence, then `huggingface-cli download <repo> --local-dir DIR`), or any model written "
        "with DINOv3ViTModel.save_pretrained(DIR). Nothing is downloaded at run time."
        if isinstance(preset, str | None)
        else "Put a directory written by DINOv3ViTModel.save_pretrained(DIR) there."
    )
    if not os.path.isdir(path):
        raise FileNotFoundError(f"DINOv3 weights directory {path!r} does not exist. {hint}")
    if not os.path.isfile(os.path.join(path, "config.json")):
        raise FileNotFoundError(f"DINOv3 weights directory {path!r} has no config.json. {hint}")
    try:
        model = DINOv3ViTModel.from_pretrained(path, local_files_only=True)
    except OSError as err:
        raise FileNotFoundError(f"could not load DINOv3 weights from {path!r}: {err}. {hint}") from err
    if preset is not None:
        want = dinov3_hf_config(preset)
        for key in ("hidden_size", "num_hidden_layers", "num_attention_heads", "patch_size"):
            if getattr(model.config, key) != getattr(want, key):
                raise ValueError(
                    f"DINOv3 weights in {path!r} have {key}={getattr(model.config, key)}, but the model config "
                    f"asks for {preset!r} with {key}={getattr(want, key)}"
                )
    return model


class DINOv3Encoder(nn.Module):
    """Frozen DINOv3: four blocks' patch tokens, each final-normed, concatenated along channels (N x 4D)."""

    frozen = True

    def __init__(
        self,
        model: DINOv3ViTModel,
        layers: tuple[int, ...],
        apply_norm: bool = True,
        mean: tuple[float, float, float] = (0.485, 0.456, 0.406),
        std: tuple[float, float, float] = (0.229, 0.224, 0.225),
    ) -> None:
        super().__init__()
        depth = model.config.num_hidden_layers
        if not layers or any(not 0 <= k < depth for k in layers):
            raise ValueError(f"DINOv3 layers {tuple(layers)} must be 0-based block indices below {depth}")
        self.model = model
        self.layers = tuple(layers)
        self.apply_norm = apply_norm
        self.patch_size = int(model.config.patch_size)
        self.num_prefix = 1 + int(model.config.num_register_tokens)  # CLS + registers, dropped
        self.out_dim = len(self.layers) * int(model.config.hidden_size)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.model.requires_grad_(False)
        self.model.eval()

    def train(self, mode: bool = True) -> DINOv3Encoder:
        super().train(mode)
        self.model.eval()  # always: train mode would jitter DINOv3's RoPE coordinates
        return self

    @torch.no_grad()
    def forward(self, image: torch.Tensor) -> torch.Tensor:
        _, _, h, w = image.shape
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"DINOv3 input {h}x{w} is not a multiple of its patch size {self.patch_size}")
        pixels = (image - self.mean) / self.std
        # Block k's output (HF hidden_states[k + 1]) is captured by a hook instead of output_hidden_states,
        # so that only the four selected layers are kept alive, not all depth + 1 of them.
        captured: dict[int, torch.Tensor] = {}
        blocks = self.model.model.layer
        hooks = [
            blocks[k].register_forward_hook(
                lambda _m, _i, out, k=k: captured.__setitem__(k, out[0] if isinstance(out, tuple) else out)
            )
            for k in self.layers
        ]
        try:
            self.model(pixel_values=pixels)
        finally:
            for hook in hooks:
                hook.remove()
        feats = [captured[k] for k in self.layers]
        if self.apply_norm:
            feats = [self.model.norm(f) for f in feats]
        return torch.cat([f[:, self.num_prefix :] for f in feats], dim=-1)


class LinearEncoder(nn.Module):
    """ViT's learnable linear patch embedding of the image (paper ablation (c), "Linear"); trainable."""

    frozen = False

    def __init__(self, patch_size: int, out_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.out_dim = out_dim
        self.proj = nn.Conv2d(3, out_dim, kernel_size=patch_size, stride=patch_size)
        nn.init.xavier_uniform_(self.proj.weight.view(out_dim, -1))  # like a Linear, as JiT's patch embed
        nn.init.zeros_(self.proj.bias)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        _, _, h, w = image.shape
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image {h}x{w} is not a multiple of the patch size {self.patch_size}")
        return self.proj(image * 2.0 - 1.0).flatten(2).transpose(1, 2)  # [0, 1] -> [-1, 1]


def build_encoder(config: ModelConfig, weights: str | None = None, device: Any = None) -> nn.Module:
    """The configured encoder. DINOv3 is loaded from ``weights`` (or ``config.dinov3_weights``) when given,
    otherwise built from its config with random weights (only meaningful for counts and tests)."""
    if config.encoder == "linear":
        return LinearEncoder(config.patch_size, config.linear_dim or config.hidden)
    from transformers import DINOv3ViTModel

    weights = weights or config.dinov3_weights
    hf_config = dinov3_hf_config(config.dinov3)
    if weights is not None:
        model = load_dinov3(weights, config.dinov3)
    else:
        if torch.device(device or "cpu").type != "meta":
            warnings.warn(
                f"DINOv3 {config.dinov3!r} built without weights: its features are random. Pass "
                "encoder_weights (or set dinov3_weights) to a local save_pretrained directory.",
                stacklevel=3,
            )
        model = DINOv3ViTModel(hf_config)
    layers = config.dinov3_layers or uniform_layers(model.config.num_hidden_layers)
    return DINOv3Encoder(model, layers, config.dinov3_norm, config.image_mean, config.image_std)
