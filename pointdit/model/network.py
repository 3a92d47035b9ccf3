"""PointDiT: a plain pixel-space Diffusion Transformer over point-map patches (paper Sec. 3.2).

    T_z  = phi(Patchify(z_t))                      point-map tokens, N x D   (3 p^2 -> D, linear)
    T_c  = Concat_l DINOv3_l(c)                    image tokens, N x 4D      (frozen, 4 layers)
    T_in = Linear(Concat(T_c, T_z)) + pos          N x 5D -> N x D
    T_out = JiT blocks(T_in | t)                   RMSNorm, qk-norm, SwiGLU, adaLN-Zero on t, 2-D RoPE
    x_hat = Unpatchify(Linear(T_out))              D -> 3 p^2 -> (3, H, W), zero-initialised

The blocks, t-embedder, final layer and initialisation follow JiT (Li & He 2025, ``model_jit.py``), minus its
class label, CFG and in-context class tokens. Positions: a fixed 2-D sin-cos table added once, plus 2-D RoPE
in every attention layer; at a resolution other than the reference one the table is bicubically interpolated
from the reference grid and RoPE takes the same fractional positions (``pos_mode="interpolate"``).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from pointdit.model.configs import ModelConfig
from pointdit.model.encoders import build_encoder, dinov3_hf_config

# ----------------------------------------------------------------------------------------------------------
# Patches and positions
# ----------------------------------------------------------------------------------------------------------


def patchify(x: torch.Tensor, p: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, (H/p)(W/p), p*p*C), row-major patches, each flattened as (p, p, C)."""
    b, c, h, w = x.shape
    x = x.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(b, (h // p) * (w // p), p * p * c)


def unpatchify(x: torch.Tensor, p: int, gh: int, gw: int) -> torch.Tensor:
    """(B, gh*gw, p*p*C) -> (B, C, gh*p, gw*p); the exact inverse of ``patchify``."""
    b, c = x.shape[0], x.shape[-1] // (p * p)
    x = x.reshape(b, gh, gw, p, p, c).permute(0, 5, 1, 3, 2, 4)
    return x.reshape(b, c, gh * p, gw * p)


def sincos_1d(dim: int, pos: torch.Tensor) -> torch.Tensor:
    """MAE/DiT 1-D sin-cos embedding of positions ``pos`` (M,) -> (M, dim): [sin, cos], base 10000."""
    omega = 1.0 / 10000 ** (torch.arange(dim // 2, dtype=torch.float64, device=pos.device) / (dim / 2.0))
    out = pos.double().reshape(-1, 1) * omega
    return torch.cat([out.sin(), out.cos()], dim=1)


def sincos_2d(dim: int, gh: int, gw: int, device: Any = None) -> torch.Tensor:
    """The fixed 2-D table on an integer gh x gw grid, (gh*gw, dim), float32. As in MAE/JiT, the first half
    encodes the column index and the second half the row index."""
    rows = torch.arange(gh, dtype=torch.float64, device=device).repeat_interleave(gw)
    cols = torch.arange(gw, dtype=torch.float64, device=device).repeat(gh)
    return torch.cat([sincos_1d(dim // 2, cols), sincos_1d(dim // 2, rows)], dim=1).float()


def interpolate_pos_embed(pos_embed: torch.Tensor, new_grid: int | tuple[int, int]) -> torch.Tensor:
    """Bicubic resize of a square (1, g*g, D) or (g*g, D) table to ``new_grid`` (align_corners=False, as
    DeiT / MAE do when fine-tuning at a higher resolution); returns (1, gh*gw, D)."""
    table = pos_embed.reshape(-1, pos_embed.shape[-1])
    g = math.isqrt(table.shape[0])
    if g * g != table.shape[0]:
        raise ValueError(f"positional table with {table.shape[0]} rows is not a square grid")
    gh, gw = (new_grid, new_grid) if isinstance(new_grid, int) else new_grid
    if (gh, gw) == (g, g):
        return table.unsqueeze(0).clone()
    grid = table.float().T.reshape(1, -1, g, g)
    grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False)
    return grid.reshape(-1, gh * gw).T.unsqueeze(0).to(pos_embed.dtype)


def interpolated_positions(n: int, n_ref: int, device: Any = None) -> torch.Tensor:
    """Source coordinates that bicubic (align_corners=False) samples when resizing n_ref -> n: (i+0.5) n_ref/n
    - 0.5. Equal to 0..n-1 when n == n_ref; RoPE uses them so both position signals agree."""
    return (torch.arange(n, dtype=torch.float64, device=device) + 0.5) * (n_ref / n) - 0.5


class RoPE2D(nn.Module):
    """JiT's 2-D rotary embedding (``VisionRotaryEmbeddingFast``): head_dim/4 frequencies 1/10000^(4i/head_dim)
    per axis, each used for an adjacent (interleaved) pair; rows rotate the first half of the head, columns
    the second. Tables are non-persistent buffers, rebuilt by ``set_grid``."""

    def __init__(self, head_dim: int, theta: float = 10000.0) -> None:
        super().__init__()
        self.head_dim, self.theta = head_dim, theta
        self.register_buffer("cos", torch.empty(0), persistent=False)
        self.register_buffer("sin", torch.empty(0), persistent=False)

    def set_grid(self, rows: torch.Tensor, cols: torch.Tensor) -> None:
        """Positions (float) of the gh rows and gw columns; tokens are row-major."""
        half = self.head_dim // 2
        freqs = 1.0 / self.theta ** (torch.arange(0, half, 2, dtype=torch.float64, device=rows.device) / half)
        fr = (rows.double()[:, None] * freqs).repeat_interleave(2, dim=-1)  # (gh, half)
        fc = (cols.double()[:, None] * freqs).repeat_interleave(2, dim=-1)  # (gw, half)
        gh, gw = fr.shape[0], fc.shape[0]
        angles = torch.cat([fr[:, None].expand(gh, gw, half), fc[None].expand(gh, gw, half)], dim=-1)
        angles = angles.reshape(gh * gw, self.head_dim)
        self.cos, self.sin = angles.cos().float(), angles.sin().float()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, heads, N, head_dim)."""
        x1, x2 = x.float().unflatten(-1, (-1, 2)).unbind(-1)
        rotated = torch.stack([-x2, x1], dim=-1).flatten(-2)
        return (x.float() * self.cos + rotated * self.sin).to(x.dtype)


# ----------------------------------------------------------------------------------------------------------
# JiT building blocks
# ----------------------------------------------------------------------------------------------------------


class RMSNorm(nn.Module):
    """RMSNorm computed in float32 (as JiT's), eps 1e-6, learned scale."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return (self.weight * h).to(x.dtype)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class TimestepEmbedder(nn.Module):
    """Sinusoidal features of raw t in [0, 1] ([cos, sin], 256-d, max period 10000) -> MLP -> D."""

    def __init__(self, hidden: int, freq_dim: int = 256) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
        args = t.float()[:, None] * freqs[None]
        return self.mlp(torch.cat([args.cos(), args.sin()], dim=-1))


class Attention(nn.Module):
    """Multi-head self-attention with qkv bias, qk-norm (RMSNorm on each head, before RoPE) and SDPA."""

    def __init__(self, dim: int, heads: int, attn_drop: float = 0.0, proj_drop: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = RMSNorm(dim // heads)
        self.k_norm = RMSNorm(dim // heads)
        self.attn_drop = attn_drop
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(proj_drop)

    def forward(self, x: torch.Tensor, rope: RoPE2D) -> torch.Tensor:
        b, n, d = x.shape
        # q, k, v: each (B, heads, N, head_dim)
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k = rope(self.q_norm(q)), rope(self.k_norm(k))  # (B, heads, N, head_dim)
        x = F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop if self.training else 0.0)
        return self.proj_drop(self.proj(x.transpose(1, 2).reshape(b, n, d)))  # (B, N, D)


class SwiGLU(nn.Module):
    """w3(silu(x1) * x2) with [x1, x2] = w12(x); dropout on the hidden layer."""

    def __init__(self, dim: int, hidden: int, drop: float = 0.0) -> None:
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(self.drop(F.silu(x1) * x2))


class JiTBlock(nn.Module):
    """Pre-norm transformer block; adaLN-Zero: x + gate * branch(modulate(norm(x), shift, scale))."""

    def __init__(self, dim: int, heads: int, ffn_hidden: int, attn_drop: float, proj_drop: float) -> None:
        super().__init__()
        self.norm1 = RMSNorm(dim)
        self.attn = Attention(dim, heads, attn_drop, proj_drop)
        self.norm2 = RMSNorm(dim)
        self.mlp = SwiGLU(dim, ffn_hidden, proj_drop)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x: torch.Tensor, c: torch.Tensor, rope: RoPE2D) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaLN_modulation(c).chunk(6, dim=-1)  # 6 x (B, D)
        x = x + gate1.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift1, scale1), rope)  # (B, N, D)
        return x + gate2.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift2, scale2))  # (B, N, D)


class FinalLayer(nn.Module):
    """RMSNorm, adaLN shift/scale on t, then the linear head D -> 3 p^2."""

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.norm_final = RMSNorm(dim)
        self.linear = nn.Linear(dim, out_dim)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


# ----------------------------------------------------------------------------------------------------------
# PointDiT
# ----------------------------------------------------------------------------------------------------------


class PointDiT(nn.Module):
    """x_hat = F(z_t, t | image). ``forward`` takes the image or its precomputed tokens (``encode_image``),
    so a sampler runs the encoder once per image, not once per step."""

    def __init__(self, config: ModelConfig, encoder: nn.Module) -> None:
        super().__init__()
        self.config = config
        d, p = config.hidden, config.patch_size
        self.patch_size = p
        self.encoder = encoder
        if config.point_embed_bottleneck:  # JiT's bottleneck patch embedding (option)
            b = config.point_embed_bottleneck
            self.point_embed = nn.Sequential(nn.Linear(3 * p * p, b, bias=False), nn.Linear(b, d))
        else:  # the paper's linear projection phi
            self.point_embed = nn.Linear(3 * p * p, d)
        self.fuse = nn.Linear(encoder.out_dim + d, d)  # Concat(T_c, T_z): N x 5D -> N x D
        self.global_cond = nn.Linear(encoder.out_dim, d) if config.global_cond else None
        self.t_embedder = TimestepEmbedder(d)
        lo, hi = config.depth // 4, 3 * config.depth // 4  # JiT: dropout only in the middle half
        self.blocks = nn.ModuleList(
            JiTBlock(
                d,
                config.heads,
                config.ffn_hidden,
                config.attn_drop if lo <= i < hi else 0.0,
                config.proj_drop if lo <= i < hi else 0.0,
            )
            for i in range(config.depth)
        )
        self.final_layer = FinalLayer(d, 3 * p * p)
        self.rope = RoPE2D(config.head_dim)
        self.register_buffer("pos_embed", torch.empty(0), persistent=False)
        self.grid: tuple[int, int] = (0, 0)
        self.set_resolution(config.resolution)
        self.initialize_weights()

    # -- setup ---------------------------------------------------------------------------------------------

    def initialize_weights(self) -> None:
        """JiT's init: xavier-uniform Linears with zero bias, N(0, 0.02) t-MLP, zero adaLN and zero head (so a
        fresh model predicts x_hat = 0). The encoder is left alone (pretrained, or initialised by itself)."""
        for name, module in self.named_modules():
            if not name.startswith("encoder") and isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        for layer in (self.final_layer.adaLN_modulation[-1], self.final_layer.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def set_resolution(self, resolution: int | tuple[int, int]) -> None:
        """Rebuild the fixed positional table and the RoPE tables for a new input size (e.g. 256 -> 512).

        With ``pos_mode="interpolate"`` the sin-cos table of the reference grid (``pos_ref_resolution / p``)
        is bicubically interpolated (paper, stage 2) and RoPE uses the matching fractional positions; with
        ``"extend"`` both are regenerated on the new integer grid. No learned weight changes, so a stage-1
        ``trainable_state_dict`` loads unchanged into a stage-2 model."""
        h, w = (resolution, resolution) if isinstance(resolution, int) else resolution
        p, cfg = self.patch_size, self.config
        if h % p or w % p:
            raise ValueError(f"resolution {h}x{w} is not a multiple of the patch size {p}")
        gh, gw = h // p, w // p
        g0 = cfg.pos_ref_resolution // p
        device = self.pos_embed.device
        if cfg.pos_mode == "interpolate":
            self.pos_embed = interpolate_pos_embed(sincos_2d(cfg.hidden, g0, g0, device), (gh, gw))
            rows, cols = interpolated_positions(gh, g0, device), interpolated_positions(gw, g0, device)
        else:
            self.pos_embed = sincos_2d(cfg.hidden, gh, gw, device).unsqueeze(0)
            rows = torch.arange(gh, dtype=torch.float64, device=device)
            cols = torch.arange(gw, dtype=torch.float64, device=device)
        self.rope.set_grid(rows, cols)
        self.grid = (gh, gw)
        if h == w:
            cfg.resolution = h  # so that a checkpoint written now records the resolution in use

    # -- parameters and checkpoints ------------------------------------------------------------------------

    def _frozen_prefixes(self) -> tuple[str, ...]:
        return ("encoder.",) if getattr(self.encoder, "frozen", False) else ()

    def trainable_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        frozen = self._frozen_prefixes()
        return [(n, p) for n, p in self.named_parameters() if not n.startswith(frozen) and p.requires_grad]

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What the optimiser and the EMAs see: everything but the frozen encoder."""
        return [p for _, p in self.trainable_named_parameters()]

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """The state dict without the frozen encoder (and without the derived position tables)."""
        frozen = self._frozen_prefixes()
        return {k: v for k, v in self.state_dict().items() if not k.startswith(frozen)}

    def load_trainable_state_dict(self, state: dict[str, torch.Tensor], strict: bool = True) -> None:
        """Load a ``trainable_state_dict`` (from any resolution); the frozen encoder keeps its weights."""
        own = self.trainable_state_dict()
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        if strict and (missing or unexpected):
            raise KeyError(
                f"PointDiT state dict mismatch: missing {missing[:8]}, unexpected {unexpected[:8]}"
            )
        bad = [k for k in own if k in state and own[k].shape != state[k].shape]
        if bad:
            raise ValueError(
                "PointDiT state dict shape mismatch: "
                + ", ".join(f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in bad[:8])
            )
        self.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)

    # -- forward -------------------------------------------------------------------------------------------

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """Image (B, 3, H, W) in [0, 1] -> T_c (B, N, C) on the trunk's token grid."""
        tokens = self.encoder(image)  # (B, H * W / ep ** 2, C) on the encoder's own patch grid
        ep = self.encoder.patch_size
        src = (image.shape[-2] // ep, image.shape[-1] // ep)
        dst = (image.shape[-2] // self.patch_size, image.shape[-1] // self.patch_size)
        if src != dst:  # e.g. trunk patch 32 on DINOv3's 16: average the 2x2 encoder tokens of each patch
            grid = tokens.transpose(1, 2).reshape(tokens.shape[0], -1, *src)  # (B, C, H / ep, W / ep)
            mode = "area" if src[0] >= dst[0] else "nearest"
            tokens = F.interpolate(grid, size=dst, mode=mode).flatten(2).transpose(1, 2)  # (B, N, C)
        return tokens  # (B, N, C), N = H * W / p ** 2

    def forward(
        self,
        z_t: torch.Tensor,
        t: torch.Tensor,
        image: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """z_t (B, 3, H, W), t (B,) or scalar in [0, 1], and the image or its tokens -> x_hat (B, 3, H, W)."""
        b, _, h, w = z_t.shape
        p = self.patch_size
        if (h // p, w // p) != self.grid or h % p or w % p:
            raise ValueError(
                f"input {h}x{w} does not match the model's {self.grid[0] * p}x{self.grid[1] * p} grid; "
                "call set_resolution first"
            )
        if cond is None:
            if image is None:
                raise ValueError("PointDiT.forward needs the image or its precomputed tokens (cond)")
            cond = self.encode_image(image)
        t = torch.as_tensor(t, dtype=torch.float32, device=z_t.device).expand(b)  # (B,)
        x = self.point_embed(patchify(z_t, p))  # T_z (B, N, D), where N = H * W / p ** 2
        x = self.fuse(torch.cat([cond.to(x.dtype), x], dim=-1)) + self.pos_embed  # (B, N, C + D) -> (B, N, D)
        c = self.t_embedder(t)  # (B, D)
        if self.global_cond is not None:
            c = c + self.global_cond(cond.mean(dim=1).to(c.dtype))  # (B, D)
        for block in self.blocks:
            if self.config.grad_checkpoint and self.training:
                x = checkpoint(block, x, c, self.rope, use_reentrant=False)  # (B, N, D)
            else:
                x = block(x, c, self.rope)  # (B, N, D)
        return unpatchify(self.final_layer(x, c), p, h // p, w // p)  # (B, N, 3 p^2) -> (B, 3, H, W)


def build_model(config: ModelConfig, device: Any = None, encoder_weights: str | None = None) -> PointDiT:
    """The whole model, encoder included. Without weights the DINOv3 encoder is built from its config, so
    ``device="meta"`` gives shapes and parameter counts with no memory and no files."""
    if device is not None and torch.device(device).type == "meta":
        with torch.device("meta"):
            return PointDiT(config, build_encoder(config, None, device="meta"))
    encoder = build_encoder(config, encoder_weights, device=device)
    if device is None:
        return PointDiT(config, encoder)
    with torch.device(device):  # initialise the trunk where it will live (fast for H on a GPU)
        model = PointDiT(config, encoder)
    return model.to(device)


def parameter_counts(model: PointDiT) -> dict[str, int]:
    """trainable (optimiser / EMA), encoder (all its parameters) and total. Position tables are buffers."""
    total = sum(p.numel() for p in model.parameters())
    return {
        "trainable": sum(p.numel() for p in model.trainable_parameters()),
        "encoder": sum(p.numel() for p in model.encoder.parameters()),
        "total": total,
    }


# ----------------------------------------------------------------------------------------------------------
# Analytic compute
# ----------------------------------------------------------------------------------------------------------


def _trunk_macs(cfg: ModelConfig, n: int, cond_dim: int) -> float:
    d, p, h = cfg.hidden, cfg.patch_size, cfg.ffn_hidden
    per_token = 3 * p * p * d + (cond_dim + d) * d + d * 3 * p * p  # point embed, fuse, head
    if cfg.point_embed_bottleneck:
        per_token += cfg.point_embed_bottleneck * (3 * p * p + d) - 3 * p * p * d
    block = n * (4 * d * d + 3 * d * h) + 2 * n * n * d  # qkv + proj, SwiGLU, QK^T and AV
    per_sample = 256 * d + d * d + cfg.depth * 6 * d * d + 2 * d * d  # t-embedder, adaLN
    if cfg.global_cond:
        per_sample += cond_dim * d
    return n * per_token + cfg.depth * block + per_sample


def _encoder_macs(cfg: ModelConfig, height: int, width: int) -> tuple[float, int]:
    if cfg.encoder == "linear":
        d = cfg.linear_dim or cfg.hidden
        n = (height // cfg.patch_size) * (width // cfg.patch_size)
        return float(n * 3 * cfg.patch_size**2 * d), d
    hf = dinov3_hf_config(cfg.dinov3)
    d, p, i = hf.hidden_size, hf.patch_size, hf.intermediate_size
    patches = (height // p) * (width // p)
    n = patches + 1 + hf.num_register_tokens
    ffn = (3 if hf.use_gated_mlp else 2) * d * i
    layer = n * (4 * d * d + ffn) + 2 * n * n * d
    layers = len(cfg.dinov3_layers) if cfg.dinov3_layers else 4
    return float(patches * 3 * p * p * d + hf.num_hidden_layers * layer), layers * d


def flops_breakdown(config: ModelConfig, resolution: int | tuple[int, int] | None = None) -> dict[str, float]:
    """Real FLOPs (2 x multiply-accumulates of every matmul and of attention) per sample: ``trunk`` per
    network evaluation, ``encoder`` once per image, ``forward`` = both (one-step inference) and ``train`` =
    3 x trunk (forward + backward) + encoder (forward only, frozen). Matches model.md section 4.1."""
    res = resolution or config.resolution
    h, w = (res, res) if isinstance(res, int) else res
    enc, cond_dim = _encoder_macs(config, h, w)
    trunk = _trunk_macs(config, (h // config.patch_size) * (w // config.patch_size), cond_dim)
    if config.encoder == "linear":  # trained: its backward counts too
        train = 3 * (trunk + enc)
    else:
        train = 3 * trunk + enc
    return {"trunk": 2 * trunk, "encoder": 2 * enc, "forward": 2 * (trunk + enc), "train": 2 * train}


def flops_per_sample(config: ModelConfig, resolution: int | tuple[int, int] | None = None) -> float:
    """Real FLOPs of one forward pass (encoder + one trunk evaluation) for one sample."""
    return flops_breakdown(config, resolution)["forward"]
