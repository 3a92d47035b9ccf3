"""Flow matching for point maps (paper Sec. 3.1 and 3.3): time sampling, the loss, the Euler sampler.

    z_t = t x + (1 - t) eps,   eps ~ N(0, noise_scale^2 I),   t = 0 noise, t = 1 data         (eq. 1)
    x_hat = F(z_t, t | c),     v_hat = (x_hat - z_t) / max(1 - t, t_eps)                      (eq. 5)
    L_fm  = 1/M sum_i w_i |v_hat_i - v_i|^2                                                   (eq. 6)
    L_rel = 1/M sum_i w_i |x_hat_i - x_i|_1 / (|x_i|_2 + xi)                                  (eq. 8)
    L = L_fm + lambda L_rel,  lambda = 0.1

The v target is JiT's v = (x - z_t) / max(1 - t, t_eps), which is exactly x - eps whenever 1 - t >= t_eps
(all t below 0.95, i.e. all but ~1e-6 of the logit-normal draws); above that it is the target for which
x_hat = x stays the minimiser (the literal x - eps would pull x_hat away from x there).

Per-pixel norms are over the 3 coordinates and the sums are over all M = H W pixels (invalid ones carry
weight 0), then averaged over the batch, as the paper's equations read.

|x_i| in L_rel is measured from ``rel_origin``: "camera" (default) = the camera centre, which the centroid
normalisation moves to c = -mu / s, so |x_i - c| = |X_i| / s, the metric distance from the camera in units of
the map's scale; "centroid" = the normalised frame's origin. The paper motivates L_rel with distant points
dominating and nearby detail being under-weighted, i.e. distance from the camera, and writes |x_i| for the
un-normalised point; measured from the centroid the largest weights (up to 1 / xi) fall on whatever lies at
the middle of the scene instead (docs/decisions.md).

Ablation switches: ``prediction="v"`` (the network outputs v; x_hat = z_t + (1 - t) v_hat), ``loss_space="x"``
(L_fm on x_hat - x), ``rel_weight=0`` (no relative loss), ``deterministic`` (t = 0 and no noise: a regressor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

REL_ORIGINS = ("camera", "centroid")


@dataclass
class FlowConfig:
    p_mean: float = -0.8  # logit-normal time: t = sigmoid(N(p_mean, p_std^2))
    p_std: float = 0.8
    p_zero: float = 0.1  # probability of replacing t by exactly 0 (pure noise; the one-step regime)
    t_eps: float = 0.05  # clip of 1 - t in v_hat
    rel_weight: float = 0.1  # lambda
    rel_xi: float = 0.01  # xi of eq. 8, in normalised units (1% of the map's mean distance from its centroid)
    prediction: str = "x"  # "x" (paper) | "v" (ablation a)
    loss_space: str = "v"  # "v" (paper) | "x" (ablation d's alternative)
    deterministic: bool = False  # t = 0 and eps = 0: the deterministic-regression baseline
    noise_scale: float = 1.0  # eps ~ N(0, I) as in the paper, at 256 and 512 alike
    rel_origin: str = "camera"  # where |x_i| of L_rel is measured from: "camera" | "centroid" (see above)

    def __post_init__(self) -> None:
        if self.prediction not in ("x", "v"):
            raise ValueError(f"FlowConfig.prediction must be 'x' or 'v', got {self.prediction!r}")
        if self.loss_space not in ("x", "v"):
            raise ValueError(f"FlowConfig.loss_space must be 'x' or 'v', got {self.loss_space!r}")
        if not 0.0 <= self.p_zero <= 1.0:
            raise ValueError(f"FlowConfig.p_zero must be in [0, 1], got {self.p_zero}")
        if self.rel_origin not in REL_ORIGINS:
            raise ValueError(f"FlowConfig.rel_origin must be one of {REL_ORIGINS}, got {self.rel_origin!r}")


def camera_in_normalized_frame(centroid: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """(B, 3) camera centre after x_tilde = (x - mu) / s: the metric origin 0 maps to -mu / s."""
    return -centroid.float() / scale.float().view(-1, 1)


def _device_of(generator: torch.Generator | None, device: Any) -> torch.device:
    return generator.device if generator is not None else torch.device(device or "cpu")


def sample_t(
    batch: int, cfg: FlowConfig, generator: torch.Generator | None = None, device: Any = None
) -> torch.Tensor:
    """(batch,) times: sigmoid(N(p_mean, p_std^2)), set to exactly 0 with probability p_zero."""
    device = torch.device(device) if device is not None else _device_of(generator, None)
    if cfg.deterministic:
        return torch.zeros(batch, device=device)
    g_dev = _device_of(generator, device)
    t = torch.sigmoid(torch.randn(batch, generator=generator, device=g_dev) * cfg.p_std + cfg.p_mean)  # (B,)
    zero = torch.rand(batch, generator=generator, device=g_dev) < cfg.p_zero  # (B,) bool
    return torch.where(zero, torch.zeros_like(t), t).to(device)  # (B,)


def sample_noise(
    shape: tuple[int, ...], cfg: FlowConfig, generator: torch.Generator | None = None, device: Any = None
) -> torch.Tensor:
    """eps ~ N(0, noise_scale^2 I) (zeros in deterministic mode)."""
    device = torch.device(device) if device is not None else _device_of(generator, None)
    if cfg.deterministic:
        return torch.zeros(shape, device=device)
    eps = torch.randn(shape, generator=generator, device=_device_of(generator, device))
    return (cfg.noise_scale * eps).to(device)


def predict(
    model: nn.Module, z: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, cfg: FlowConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's (x_hat, v_hat) at (z, t) in float32, whichever of them it parameterises."""
    out = model(z, t, cond=cond).float()  # (B, 3, H, W): x_hat or v_hat
    tt = t.float().view(-1, 1, 1, 1)  # (B, 1, 1, 1)
    if cfg.prediction == "x":
        return out, (out - z) / (1 - tt).clamp_min(cfg.t_eps)  # (B, 3, H, W) each
    return z + (1 - tt) * out, out  # (B, 3, H, W) each


def training_loss(
    model: nn.Module,
    image: torch.Tensor,
    target_norm: torch.Tensor,
    weights: torch.Tensor,
    cfg: FlowConfig | None = None,
    generator: torch.Generator | None = None,
    camera: torch.Tensor | None = None,
    t: torch.Tensor | None = None,
    eps: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L = L_fm + lambda L_rel for a batch of images (B, 3, S, S), normalised targets (B, 3, S, S) and
    weights (B, S, S) from ``pointdit.model.normalize``.

    ``t`` (B,) and ``eps`` (B, 3, S, S), optional: draws made by the caller (e.g. per sample with
    ``sample_t`` / ``sample_noise``, which honour ``deterministic``); otherwise drawn here from ``generator``.
    ``camera`` (B, 3): the camera centre in the normalised frame (``camera_in_normalized_frame(centroid,
    scale)``), which |x_i| in L_rel is measured from when ``cfg.rel_origin`` is "camera" (required then: no
    silent fallback to the centroid); unused when it is "centroid".
    Returns the loss and detached terms {"loss", "fm", "rel"}."""
    cfg = cfg or FlowConfig()
    if cfg.rel_origin == "camera" and camera is None:
        raise ValueError(
            "training_loss: flow.rel_origin='camera' needs camera= the camera centre in the normalised frame "
            "(camera_in_normalized_frame(centroid, scale)); or set flow.rel_origin='centroid'"
        )
    x = target_norm.float()  # (B, 3, S, S)
    w = weights.float()  # (B, S, S)
    b = x.shape[0]
    # t (B,), eps (B, 3, S, S)
    t = sample_t(b, cfg, generator, x.device) if t is None else t.to(x.device, torch.float32).reshape(b)
    eps = sample_noise(tuple(x.shape), cfg, generator, x.device) if eps is None else eps.to(x.device).float()
    tt = t.view(-1, 1, 1, 1)  # (B, 1, 1, 1)
    z = tt * x + (1 - tt) * eps  # (B, 3, S, S), eq. 1
    cond = model.encode_image(image)  # (B, N, C), N = S * S / patch_size ** 2
    x_hat, v_hat = predict(model, z, t, cond, cfg)  # (B, 3, S, S) each

    if cfg.loss_space == "v":
        v = (x - z) / (1 - tt).clamp_min(cfg.t_eps)  # (B, 3, S, S)
        fm = ((v_hat - v) ** 2).sum(1)  # (B, S, S)
    else:
        fm = ((x_hat - x) ** 2).sum(1)  # (B, S, S)
    fm = (w * fm).mean((1, 2)).mean()  # scalar, eq. 6
    # (B, 3, S, S): each target point seen from rel_origin
    ref = x - camera.to(x.device).float().view(-1, 3, 1, 1) if cfg.rel_origin == "camera" else x
    rel = (x_hat - x).abs().sum(1) / (ref.norm(dim=1) + cfg.rel_xi)  # (B, S, S)
    rel = (w * rel).mean((1, 2)).mean()  # scalar, eq. 8
    loss = fm + cfg.rel_weight * rel if cfg.rel_weight else fm
    return loss, {"loss": loss.detach(), "fm": fm.detach(), "rel": rel.detach()}


@torch.no_grad()
def sample(
    model: nn.Module,
    image: torch.Tensor,
    steps: int = 1,
    init: str = "noise",
    generator: torch.Generator | None = None,
    cfg: FlowConfig | None = None,
    z0: torch.Tensor | None = None,
) -> torch.Tensor:
    """Euler from t = 0 to 1 in ``steps`` equal steps; returns x_hat (B, 3, H, W) in the normalised frame.

    ``z0`` (B, 3, H, W), optional: the starting state itself (e.g. per-sample noise drawn by the caller);
    it overrides ``init``.

    ``init``: "noise" (eps ~ N(0, noise_scale^2 I), seeded by ``generator``) or "zeros" (deterministic).
    The image is encoded once and its tokens reused at every step. The final step lands on t = 1, where the
    Euler update z + (1 - t) v_hat equals x_hat exactly, so x_hat is returned as is (1 step: F(z_0, 0 | c)).
    The model is run in eval mode and its previous mode restored.
    """
    cfg = cfg or FlowConfig()
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if init not in ("noise", "zeros"):
        raise ValueError(f"init must be 'noise' or 'zeros', got {init!r}")
    b, _, h, w = image.shape
    was_training = model.training
    model.eval()
    try:
        cond = model.encode_image(image)  # (B, N, C), once for every step
        if z0 is not None:
            z = z0.to(image.device, torch.float32)  # (B, 3, H, W)
        elif init == "zeros":
            z = torch.zeros(b, 3, h, w, device=image.device)  # (B, 3, H, W)
        else:
            g_dev = _device_of(generator, image.device)
            z = cfg.noise_scale * torch.randn(b, 3, h, w, generator=generator, device=g_dev).to(image.device)
        ts = torch.linspace(0.0, 1.0, steps + 1, dtype=torch.float64).tolist()  # steps + 1 python floats
        for i in range(steps):
            t = torch.full((b,), ts[i], device=image.device)  # (B,)
            x_hat, v_hat = predict(model, z, t, cond, cfg)  # (B, 3, H, W) each
            if i == steps - 1 and (cfg.prediction == "v" or 1.0 - ts[i] >= cfg.t_eps):
                return x_hat  # (B, 3, H, W)
            z = z + (ts[i + 1] - ts[i]) * v_hat  # (B, 3, H, W), one Euler step
        return z  # (B, 3, H, W)
    finally:
        model.train(was_training)
