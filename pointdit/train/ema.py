"""Exponential moving averages of the trainable weights (JiT keeps two: 0.9999 and 0.9996).

Only trainable parameters are averaged: the frozen DINOv3 never changes, and copying it twice would cost
2 x 840M fp32 values for PointDiT-H. The averages start as exact copies (no warm-up, no bias correction).

Under FSDP the parameters are ``DTensor`` shards and so are the averages (each rank averages its own shard);
``state_dict`` then gathers full tensors and ``load_state_dict`` keeps each rank's part of full ones, both
collectives that every rank must call.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.distributed.tensor import DTensor, distribute_tensor


class EMA:
    def __init__(self, named_params: list[tuple[str, nn.Parameter]], decay: float) -> None:
        self.decay = float(decay)
        self.names = [n for n, _ in named_params]
        self.shadow = [p.detach().clone().float() for _, p in named_params]

    @torch.no_grad()
    def update(self, params: list[nn.Parameter]) -> None:
        """ema = d * ema + (1 - d) * theta, for every tracked parameter at once."""
        current = [p.detach().float() for p in params]
        torch._foreach_lerp_(self.shadow, current, 1.0 - self.decay)

    def state_dict(self, keep: bool = True) -> dict[str, torch.Tensor]:
        """Full fp32 CPU copies by parameter name. Sharded averages are gathered (every rank must call);
        ``keep=False`` takes part in the gathers but returns {} (ranks that do not write the checkpoint)."""
        out = {}
        for n, t in zip(self.names, self.shadow):
            full = t.detach().full_tensor() if isinstance(t, DTensor) else t.detach()
            if keep:
                out[n] = full.cpu().clone()
        return out

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = [n for n in self.names if n not in state]
        if missing:
            raise KeyError(f"EMA state lacks {missing[:5]}")
        for i, n in enumerate(self.names):
            shadow, value = self.shadow[i], state[n]
            if tuple(value.shape) != tuple(shadow.shape):
                raise ValueError(f"EMA {n}: shape {tuple(value.shape)} vs {tuple(shadow.shape)}")
            value = value.to(shadow.device, shadow.dtype)
            if isinstance(shadow, DTensor):  # every rank holds the full value: keep its own slice, no traffic
                value = distribute_tensor(value, shadow.device_mesh, shadow.placements, src_data_rank=None)
            shadow.copy_(value)

    @torch.no_grad()
    def copy_to(self, params: list[nn.Parameter]) -> None:
        for p, s in zip(params, self.shadow):
            p.copy_(s.to(p.dtype))
