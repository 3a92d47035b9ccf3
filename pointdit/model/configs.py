"""Model configurations: the paper's PointDiT-B / L / H and a CPU-sized ``tiny``.

B / L / H are the JiT-B/16, JiT-L/16 and JiT-H/16 trunks (depth, width, heads, SwiGLU size from JiT's
``model_jit.py``) paired with the frozen DINOv3 ViT-B/16, ViT-L/16 and ViT-H+/16 encoders; with those pairs
the parameter counts reproduce the paper's 223M / 771M / 1,807M (docs/model.md section 3).

Every choice the paper leaves open is a field here, with the default we settled on (model.md section 5):

* ``dinov3_layers``: the DPT-style uniform picks, 0-based block indices: B (2,5,8,11), L (5,11,17,23),
  H+ (7,15,23,31). For L, (4,11,17,23) (DINOv3 / Depth-Anything-V2 / VGGT) is the common alternative.
* ``dinov3_norm``: the final LayerNorm is applied to every selected layer (DPT / DINOv3 default).
* ``point_embed_bottleneck``: None = the paper's linear point-patch projection; an int = JiT's bottleneck.
* ``pos_mode``: "interpolate" = at a resolution other than ``pos_ref_resolution`` the fixed sin-cos table is
  bicubically interpolated from the reference grid (paper, appendix) and RoPE uses the same fractional
  positions; "extend" = both are regenerated on the integer grid of the new resolution.
* ``global_cond``: off; the optional image-global term for the 4*D^2 parameter residual.
* ``proj_drop`` / ``attn_drop``: JiT's README values, 0.0 for B and L, 0.2 for H (middle half of the blocks).

``python -m pointdit.bench`` prints the parameter table (built on the meta device, no weights needed).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

ENCODERS = ("dinov3", "linear")
POS_MODES = ("interpolate", "extend")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ModelConfig:
    """Everything needed to build a PointDiT; serialisable with ``to_dict`` / ``from_dict``."""

    name: str = "custom"
    # JiT trunk
    depth: int = 12
    hidden: int = 768
    heads: int = 12
    mlp_hidden: int | None = None  # SwiGLU hidden size; None = JiT's int(int(4 * hidden) * 2 / 3)
    patch_size: int = 16
    resolution: int = 256  # working resolution (square side, pixels)
    pos_ref_resolution: int = 256  # resolution whose grid defines the fixed sin-cos table (stage 1)
    pos_mode: str = "interpolate"
    point_embed_bottleneck: int | None = None
    attn_drop: float = 0.0
    proj_drop: float = 0.0
    global_cond: bool = False
    grad_checkpoint: bool = False
    # image encoder
    encoder: str = "dinov3"
    dinov3: str | dict[str, Any] = "vitb16"  # preset name (encoders.DINOV3_PRESETS) or DINOv3ViTConfig kwargs
    dinov3_layers: tuple[int, ...] | None = None  # 0-based blocks; None = uniform rule i * depth / 4 - 1
    dinov3_norm: bool = True
    dinov3_weights: str | None = None  # local directory written by save_pretrained; never downloaded
    image_mean: tuple[float, float, float] = IMAGENET_MEAN
    image_std: tuple[float, float, float] = IMAGENET_STD
    linear_dim: int | None = None  # output width of the linear image embedding; None = hidden
    # bookkeeping
    paper_params_m: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.dinov3_layers is not None:
            self.dinov3_layers = tuple(int(i) for i in self.dinov3_layers)
        self.image_mean = tuple(float(v) for v in self.image_mean)
        self.image_std = tuple(float(v) for v in self.image_std)
        problems = []
        if self.hidden % self.heads:
            problems.append(f"hidden {self.hidden} is not divisible by heads {self.heads}")
        elif (self.hidden // self.heads) % 4:
            problems.append(f"head dim {self.hidden // self.heads} must be a multiple of 4 (2-D RoPE)")
        if self.hidden % 4:
            problems.append(f"hidden {self.hidden} must be a multiple of 4 (2-D sin-cos embedding)")
        for what in ("resolution", "pos_ref_resolution"):
            if getattr(self, what) % self.patch_size:
                problems.append(f"{what} {getattr(self, what)} is not a multiple of patch {self.patch_size}")
        if self.encoder not in ENCODERS:
            problems.append(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.pos_mode not in POS_MODES:
            problems.append(f"pos_mode must be one of {POS_MODES}, got {self.pos_mode!r}")
        if problems:
            raise ValueError(f"ModelConfig {self.name!r}: " + "; ".join(problems))

    @property
    def head_dim(self) -> int:
        return self.hidden // self.heads

    @property
    def ffn_hidden(self) -> int:
        """SwiGLU hidden width: JiT computes int(int(D * mlp_ratio) * 2 / 3) with mlp_ratio 4, no rounding."""
        return self.mlp_hidden if self.mlp_hidden is not None else int(int(self.hidden * 4.0) * 2 / 3)

    @property
    def grid(self) -> int:
        return self.resolution // self.patch_size

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"ModelConfig.from_dict: unknown fields {unknown}")
        return cls(**d)


_PRESETS: dict[str, dict[str, Any]] = {
    # JiT-B/16 + DINOv3 ViT-B/16
    "B": dict(
        depth=12, hidden=768, heads=12, dinov3="vitb16", dinov3_layers=(2, 5, 8, 11), paper_params_m=223.0
    ),
    # JiT-L/16 + DINOv3 ViT-L/16 (literal DPT hooks; (4, 11, 17, 23) is the common alternative)
    "L": dict(
        depth=24, hidden=1024, heads=16, dinov3="vitl16", dinov3_layers=(5, 11, 17, 23), paper_params_m=771.0
    ),
    # JiT-H/16 + DINOv3 ViT-H+/16; JiT's README trains H with proj dropout 0.2
    "H": dict(
        depth=32,
        hidden=1280,
        heads=16,
        dinov3="vith16plus",
        dinov3_layers=(7, 15, 23, 31),
        proj_drop=0.2,
        paper_params_m=1807.0,
    ),
    # CPU-sized: an 8x8 token grid at 64x64 with the weight-free linear image embedding; 3 p^2 = D as in B.
    # encoder="dinov3" pairs it with the 4-layer "tiny-test" DINOv3 (layers 0..3), e.g. for tests.
    "tiny": dict(
        depth=4,
        hidden=192,
        heads=4,
        patch_size=8,
        resolution=64,
        pos_ref_resolution=64,
        encoder="linear",
        dinov3="tiny-test",
    ),
}


def config_names() -> list[str]:
    return list(_PRESETS)


def get_config(name: str, **overrides: Any) -> ModelConfig:
    """The named configuration with ``overrides`` applied (derived sizes such as mlp_hidden follow them).

    Changing ``resolution`` alone keeps ``pos_ref_resolution`` (stage 2 = stage-1 model at 512, positions
    interpolated); pass both to define a model natively at another resolution.
    """
    if name not in _PRESETS:
        raise KeyError(f"unknown model config {name!r}; choose one of {config_names()}")
    kwargs = dict(_PRESETS[name], name=name)
    if "dinov3" in overrides and "dinov3_layers" not in overrides:
        kwargs.pop("dinov3_layers", None)  # a different encoder gets its own uniform layer rule
    kwargs.update(overrides)
    return ModelConfig(**kwargs)
