"""Attention kernels and dtypes: which SDPA backends one training step reaches, and the dtypes inside the
frozen encoder and the trunk."""

from __future__ import annotations

from collections import Counter
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from pipelines.gpu_check.train_step import TrainStep, _sync, host_batch


class OpRecorder(TorchDispatchMode):
    """Which aten ops run (and the dtype of each SDPA call's query)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: Counter[str] = Counter()
        self.sdpa_dtypes: Counter[str] = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        self.ops[name] += 1
        if "scaled_dot_product" in name and "backward" not in name and args:
            self.sdpa_dtypes[str(args[0].dtype).replace("torch.", "")] += 1
        return func(*args, **(kwargs or {}))


def check_attention(model, dev: torch.device, res: int, bf16: bool) -> dict[str, Any]:
    """SDPA backends and dtypes of one training step (forward + backward) of ``model``."""
    model.set_resolution(res)
    model.train()
    enc_layers = model.encoder.model.model.layer if hasattr(model.encoder, "model") else []
    dtypes: dict[str, str] = {}

    def note_dtype(key: str):
        def hook(_module, _inputs, output) -> None:  # returns None: a hook's return value replaces the output
            dtypes.setdefault(key, str(output.dtype).replace("torch.", ""))

        return hook

    watched = [(model.encoder, "encoder_tokens"), (model.blocks[0].attn.qkv, "trunk_block0_qkv_out")]
    if len(enc_layers):
        watched.append((enc_layers[0].mlp, "encoder_block0_mlp_out"))
    hooks = [module.register_forward_hook(note_dtype(key)) for module, key in watched]
    step = TrainStep(model, dev, bf16)
    hb = host_batch(2, res, dev.type == "cuda")
    step(hb)  # warm-up outside the recorder
    rec = OpRecorder()
    try:
        with rec:
            step(hb)
        _sync(dev)
    finally:
        for h in hooks:
            h.remove()
        step.close()
    sdpa = {k: v for k, v in rec.ops.items() if "scaled_dot_product" in k or "flash_attention" in k}
    forward = {k: v for k, v in sdpa.items() if "backward" not in k}
    backends = sorted({_backend(k) for k in forward})
    expected = model.config.depth + (len(enc_layers) if len(enc_layers) else 0)
    attn_impl = getattr(
        getattr(getattr(model.encoder, "model", None), "config", None), "_attn_implementation", None
    )
    return {
        "resolution": res,
        "sdpa_ops": sdpa,
        "backends": backends or ["math (decomposed: no fused SDPA op seen)"],
        "sdpa_forward_calls": sum(forward.values()),
        "attention_layers": expected,
        "all_layers_fused": sum(forward.values()) == expected and "math" not in backends,
        "sdpa_query_dtypes": dict(rec.sdpa_dtypes),
        "softmax_ops": rec.ops.get("_softmax", 0),
        "encoder_attn_implementation": attn_impl,
        "dtypes": dtypes,
    }


def _backend(op: str) -> str:
    for key, label in (("flash", "flash"), ("efficient", "efficient"), ("cudnn", "cudnn"), ("math", "math")):
        if key in op:
            return label
    return op
