"""The photometric augmentations of appendix A.3 on the device, on the widened batch, from the loader's draws.

With ``data.photometric_on_device`` the loader (``datakit.load.augment.augment_into``) makes each sample's
photometric draws from the sample's own generator, exactly as on the CPU, and ships them as
``batch["photometric"]`` (float64 (B, 19), columns ``PHOTO_COLUMNS``) instead of applying them; this module
applies them after ``pointdit.train.batch.to_device``, as batched torch ops, in the CPU path's order: colour
jitter (its four ops in the sample's drawn order), blur, autocontrast, equalisation, channel permutation,
grayscale. JPEG re-encoding cannot run here: a sample whose JPEG draw fired was augmented whole on the CPU and
ships ``device`` = 0, so the distribution is the CPU path's.

Each op works on the grey levels 0..255 in float32 and rounds and saturates after itself, as the CPU's uint8
pipeline does, reproducing cv2's arithmetic (its integer grey and HSV tables, float32 products, the
fixed-point Gaussian blur), so the output is the CPU path's bit for bit on the same draws
(``tests/test_device_augment.py``; checked against cv2 5.1, the pinned build). The sample subsets are chosen on the host from the host copy of
the draws, so nothing here waits for the device.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from datakit import PHOTO_COLUMNS

COL = {name: k for k, name in enumerate(PHOTO_COLUMNS)}
MAX_BLUR_RADIUS = 6  # blur_sigma <= 2.0 (A.3): kernel 2 ceil(3 sigma) + 1 <= 13


def _q(x: torch.Tensor) -> torch.Tensor:
    """Back to uint8 levels: round half to even and saturate (cv2's ``saturate_cast<uchar>``)."""
    return x.round_().clamp_(0.0, 255.0)


def gray(x: torch.Tensor) -> torch.Tensor:
    """cv2's RGB2GRAY on uint8 levels, exactly: (9798 R + 19235 G + 3735 B + 2^14) >> 15, (n,1,H,W)."""
    y = x[:, 0:1] * 9798.0 + x[:, 1:2] * 19235.0 + x[:, 2:3] * 3735.0 + 16384.0  # < 2^24: exact in float32
    return torch.floor(y / 32768.0)


def brightness(x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    return _q(x * f.float().view(-1, 1, 1, 1))


def contrast(x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Blend with the mean grey level (exact integer sum / n in float64, as ``cv2.sumElems``)."""
    n = x.shape[2] * x.shape[3]
    mean = gray(x).double().sum(dim=(1, 2, 3)) / n
    offset = ((1.0 - f) * mean).float().view(-1, 1, 1, 1)
    return _q(x * f.float().view(-1, 1, 1, 1) + offset)


def saturation(x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    f32 = f.float().view(-1, 1, 1, 1)
    return _q(x * f32 + gray(x) * (1.0 - f).float().view(-1, 1, 1, 1))


def _rgb_to_hsv_full(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """cv2's RGB2HSV_FULL for uint8 (integer tables, shift 12), on int32: H in 0..255, S, V."""
    r, g, b = (x[:, c].to(torch.int32) for c in range(3))
    v = torch.maximum(torch.maximum(r, g), b)
    diff = v - torch.minimum(torch.minimum(r, g), b)
    idx = torch.arange(256, device=x.device, dtype=torch.float64)
    sdiv = torch.where(idx > 0, torch.round((255 << 12) / idx.clamp(min=1)), 0).to(torch.int32)
    hdiv = torch.where(idx > 0, torch.round((256 << 12) / (6.0 * idx.clamp(min=1))), 0).to(torch.int32)
    s = torch.div(diff * sdiv[v] + 2048, 4096, rounding_mode="floor")
    h = torch.where(v == r, g - b, torch.where(v == g, b - r + 2 * diff, r - g + 4 * diff))
    h = torch.div(h * hdiv[diff] + 2048, 4096, rounding_mode="floor")
    h = torch.where(h < 0, h + 256, h).clamp(0, 255)
    return h, s, v


def _hsv_full_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """cv2's HSV2RGB_FULL for uint8: float32 sectors, then ``saturate_cast`` of 255 x value."""
    hf = h.float() * (6.0 / 255.0)  # cv2 uses hrange 255 on the way back (256 on the way there)
    sf, vf = s.float() * (1.0 / 255.0), v.float() * (1.0 / 255.0)
    hf = torch.where(hf >= 6.0, hf - 6.0, hf)  # H = 255 is 6.0 sectors: cv2 wraps it to 0
    sector = torch.floor(hf)
    frac = hf - sector
    sector = sector.long().clamp(0, 5)
    tab = torch.stack([vf, vf * (1.0 - sf), vf * (1.0 - sf * frac), vf * (1.0 - sf * (1.0 - frac))])
    # cv2's sector_data gives (b, g, r) table indices per sector; RGB output takes them as r, g, b
    data = torch.tensor([[1, 3, 0], [1, 0, 2], [3, 0, 1], [0, 2, 1], [0, 1, 3], [2, 1, 0]], device=h.device)
    pick = data[sector]  # (n,H,W,3): b, g, r
    out = torch.stack([torch.gather(tab, 0, pick[..., c].unsqueeze(0)).squeeze(0) for c in (2, 1, 0)], dim=1)
    grey = (sf == 0).unsqueeze(1)
    out = torch.where(grey, vf.unsqueeze(1).expand_as(out), out)
    return _q(out * 255.0)


def hue_steps(shift: torch.Tensor) -> torch.Tensor:
    """A shift of a turn as the CPU rounds it: ``round(shift * 256) % 256`` steps (Python's round)."""
    return torch.tensor([int(round(float(t) * 256)) % 256 for t in shift.tolist()], dtype=torch.int32)


def hue(x: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """Rotate H by ``steps`` of 256 (``hue_steps``), mod 256 (as the CPU's uint8 addition)."""
    h, s, v = _rgb_to_hsv_full(x)
    h = (h + steps.view(-1, 1, 1).to(torch.int32)) % 256
    return _hsv_full_to_rgb(h, s, v)


def gaussian_kernels(sigmas: list[float]) -> torch.Tensor:
    """(n, 13) cv2's 8-bit fixed-point Gaussian taps (units of 1/256, summing to 256) for kernel
    2 ceil(3 sigma) + 1, zero beyond its radius: ``getGaussianKernelBitExact`` rounded with error diffusion
    (``getGaussianKernelFixedPoint_ED``), in float64 where cv2 uses soft floats."""
    r = MAX_BLUR_RADIUS
    out = torch.zeros(len(sigmas), 2 * r + 1, dtype=torch.float64)
    for i, sigma in enumerate(sigmas):
        k = math.ceil(3 * sigma)
        if k > r:
            raise ValueError(f"blur_sigma={sigma}: expected at most {r / 3} (kernel radius {r})")
        n = 2 * k + 1
        scale2 = -0.125 / (sigma * sigma)
        values = [math.exp(float(x * x) * scale2) for x in range(1 - n, -1, 2)]  # x = 2 (i - k), i < k
        total = sum(values) * 2.0 + 1.0  # cv2 sums in this order
        taps, err, acc = [0] * n, 0.0, 0
        for j, v in enumerate(values):
            adj = (v / total) * 256.0 + err
            q = round(adj)  # cvRound: half to even, as Python's round
            err = adj - q
            taps[j] = taps[n - 1 - j] = q
            acc += q
        taps[k] = 256 - 2 * acc
        out[i, r - k : r + k + 1] = torch.tensor(taps, dtype=torch.float64)
    return out


def blur(x: torch.Tensor, kernels: torch.Tensor) -> torch.Tensor:
    """cv2's bit-exact 8-bit Gaussian blur per sample: a row pass to 1/256 units, a column pass to 1/65536,
    rounded; reflect-101 borders (cv2's default). Integer sums below 2^24, so exact in float32; written as
    shifted slices, not a convolution, so no TF32 kernel can round them."""
    n, c, hgt, wid = x.shape
    r = MAX_BLUR_RADIUS
    w = kernels.to(x.device, torch.float32).view(n, 1, 1, 1, 2 * r + 1)
    pad = torch.nn.functional.pad(x, (r, r, 0, 0), mode="reflect")
    rows = sum(pad[..., t : t + wid] * w[..., t] for t in range(2 * r + 1))
    pad = torch.nn.functional.pad(rows, (0, 0, r, r), mode="reflect")
    cols = sum(pad[:, :, t : t + hgt, :] * w[..., t] for t in range(2 * r + 1))
    return torch.floor((cols + 32768.0) / 65536.0).clamp_(0.0, 255.0)


def autocontrast(x: torch.Tensor) -> torch.Tensor:
    """Each channel's [min, max] to [0, 255] (float32 as the CPU's table); a flat channel is left alone."""
    lo = x.amin(dim=(2, 3), keepdim=True)
    hi = x.amax(dim=(2, 3), keepdim=True)
    scale = torch.where(hi > lo, 255.0 / (hi - lo).double().clamp(min=1), 1.0).float()
    lo = torch.where(hi > lo, lo, 0.0)
    return _q((x - lo) * scale)


def equalize(x: torch.Tensor) -> torch.Tensor:
    """cv2's equalizeHist per channel: lut[j] = round(sum(hist[i0+1..j]) * (255 / (total - hist[i0])))."""
    n, c, hgt, wid = x.shape
    total = hgt * wid
    flat = x.reshape(n * c, total).long()
    base = torch.arange(n * c, device=x.device).view(-1, 1) * 256
    hist = torch.zeros(n * c * 256, device=x.device, dtype=torch.long)
    hist.scatter_add_(0, (flat + base).reshape(-1), torch.ones_like(flat).reshape(-1))
    hist = hist.view(n * c, 256)
    i0 = (hist > 0).long().argmax(dim=1, keepdim=True)
    h0 = hist.gather(1, i0)
    cs = hist.cumsum(dim=1)
    cum = (cs - cs.gather(1, i0)).float()  # sum of hist[i0 + 1 .. j]; below i0 negative, clipped to 0
    scale = 255.0 / (total - h0).clamp(min=1).float()
    lut = _q(cum * scale)
    lut = torch.where(h0 == total, i0.float().expand(-1, 256), lut)  # one value only: cv2 sets it to i0
    return lut.gather(1, flat).to(x.dtype).view(n, c, hgt, wid)


def permute(x: torch.Tensor, orders: torch.Tensor) -> torch.Tensor:
    idx = orders.to(x.device, torch.long).view(-1, 3, 1, 1).expand(-1, -1, x.shape[2], x.shape[3])
    return torch.gather(x, 1, idx)


def grayscale(x: torch.Tensor) -> torch.Tensor:
    return gray(x).expand(-1, 3, -1, -1).contiguous()


def _where(params: torch.Tensor, cond: torch.Tensor) -> list[int]:
    return torch.nonzero(cond & (params[:, COL["device"]] == 1.0)).flatten().tolist()


def _to(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A small host tensor on ``device``; pinned and non-blocking on CUDA, so the host never waits."""
    return t.pin_memory().to(device, non_blocking=True) if device.type == "cuda" else t.to(device)


def _apply(x: torch.Tensor, rows: list[int], fn: Any, *args: torch.Tensor) -> None:
    """x[rows] = fn(x[rows], *args) in place: rows chosen on the host, ``args`` host tensors moved along."""
    if not rows:
        return
    idx = _to(torch.tensor(rows, dtype=torch.long), x.device)
    x.index_copy_(0, idx, fn(x.index_select(0, idx), *(_to(a, x.device) for a in args)))


def apply_photometric_batch(image: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
    """The loader's draws applied to a float32 image batch in [0, 1] (B,3,S,S) on any device; returns a new
    batch in [0, 1]. ``params``: the host tensor ``batch["photometric"]`` (float64 (B, 19))."""
    if params.shape != (image.shape[0], len(PHOTO_COLUMNS)):
        raise ValueError(
            f"photometric params {tuple(params.shape)}: expected ({image.shape[0]}, {len(PHOTO_COLUMNS)})"
        )
    p = params.detach().to("cpu", torch.float64)
    x = (image * 255.0).round_()  # exact levels: k / 255 * 255 rounds back to k
    jitter = p[:, COL["jitter"]] == 1.0
    ops = (brightness, contrast, saturation, hue)
    identity = (1.0, 1.0, 1.0, 0.0)
    for slot in range(4):
        order = p[:, COL[f"order{slot}"]]
        for k, op in enumerate(ops):
            value = p[:, COL["brightness"] + k]
            rows = _where(p, jitter & (order == k) & (value != identity[k]))
            _apply(x, rows, op, value[rows] if k < 3 else hue_steps(value[rows]))
    rows = _where(p, p[:, COL["blur"]] == 1.0)
    _apply(x, rows, blur, gaussian_kernels(p[rows, COL["blur_sigma"]].tolist()))
    _apply(x, _where(p, p[:, COL["autocontrast"]] == 1.0), autocontrast)
    _apply(x, _where(p, p[:, COL["equalize"]] == 1.0), equalize)
    rows = _where(p, p[:, COL["permute"]] == 1.0)
    _apply(x, rows, permute, p[rows][:, COL["perm0"] : COL["perm2"] + 1])
    _apply(x, _where(p, p[:, COL["grayscale"]] == 1.0), grayscale)
    return x.div_(255.0)


def augment_on_device(on: dict[str, Any], batch: dict[str, Any]) -> dict[str, Any]:
    """``on`` (``to_device``'s output) with its image augmented when the loader shipped draws (else as is)."""
    if "photometric" in batch:
        on["image"] = apply_photometric_batch(on["image"], batch["photometric"])
    return on


__all__ = ["COL", "apply_photometric_batch", "augment_on_device", "gaussian_kernels", "hue_steps"]
