"""Surface appearance: procedural materials (textures in surface metres, box-filtered by the pixel footprint)
and the sky's radiance.

Why textures in metres: they foreshorten like real ones, which is the cue a model learns depth from, and the
box filter over each pixel's footprint keeps them from aliasing at grazing angles. Lighting (Lambert,
hemispherical ambient, Blinn-Phong, shadows, fog) is composed per pixel in ``datakit.synth.render``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from datakit.synth.maths import F32, _hsv


@dataclass
class Material:
    pattern: str  # "solid" | "checker" | "stripes" | "tiles" | "bricks" | "noise"
    c1: np.ndarray
    c2: np.ndarray
    scale: float = 0.5  # pattern period in metres
    angle: float = 0.0  # rotation of the pattern in its surface plane
    duty: float = 0.5  # stripes: fraction of c2; tiles/bricks: grout width fraction
    noise_amp: float = 0.1  # multiplicative value-noise amplitude
    noise_freq: float = 2.0  # cycles per metre
    cell_var: float = 0.0  # per-cell brightness variation (checker, tiles, bricks)
    spec: float = 0.0  # Blinn-Phong strength
    lattice: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))  # value-noise lattice


def _random_material(
    rng: np.random.Generator, palette: str = "any", patterns: tuple[str, ...] | None = None
) -> Material:
    hues = {
        "any": rng.random(),
        "warm": rng.uniform(0.0, 0.15),
        "green": rng.uniform(0.2, 0.4),
        "grey": rng.random(),
        "wood": rng.uniform(0.05, 0.11),
    }
    h = hues.get(palette, rng.random())
    sat = rng.uniform(0.0, 0.15) if palette == "grey" else rng.uniform(0.25, 0.85)
    v1 = rng.uniform(0.35, 0.95)
    c1 = _hsv(h, sat, v1)
    if rng.random() < 0.5:  # second colour: same hue, other brightness, or a different hue
        c2 = _hsv(h, sat * rng.uniform(0.3, 1.0), v1 * rng.uniform(0.2, 0.7))
    else:
        c2 = _hsv((h + rng.uniform(0.1, 0.9)) % 1.0, rng.uniform(0.2, 0.9), rng.uniform(0.2, 0.9))
    if patterns is None:
        patterns = ("solid", "checker", "stripes", "tiles", "bricks", "noise")
    pattern = str(rng.choice(patterns))
    return Material(
        pattern=pattern,
        c1=c1.astype(F32),
        c2=c2.astype(F32),
        scale=float(np.exp(rng.uniform(np.log(0.08), np.log(2.0)))),
        angle=float(rng.uniform(0, np.pi)) if rng.random() < 0.4 else 0.0,
        duty=float(rng.uniform(0.05, 0.12) if pattern in ("tiles", "bricks") else rng.uniform(0.2, 0.6)),
        noise_amp=float(rng.uniform(0.05, 0.35)),
        noise_freq=float(np.exp(rng.uniform(np.log(0.5), np.log(8.0)))),
        cell_var=float(rng.uniform(0.0, 0.25)),
        spec=float(rng.uniform(0.1, 0.5)) if rng.random() < 0.3 else 0.0,
        lattice=rng.random((32, 32), dtype=F32),
    )


def _box_square(x: np.ndarray, w: np.ndarray, duty: float) -> np.ndarray:
    """Box-filtered square wave (1 on [0, duty) of each unit period) over a window of width ``w`` around ``x``."""

    def integral(t: np.ndarray) -> np.ndarray:
        return np.floor(t) * duty + np.minimum(t - np.floor(t), duty)

    w = np.maximum(w, 1e-4)
    return (integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w


def _value_noise(lat: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smooth periodic value noise in [0, 1] at lattice coordinates (u, v); the lattice side is a power of 2."""
    g = lat.shape[0]
    flat = np.pad(lat, ((0, 1), (0, 1)), mode="wrap").ravel()  # wrapped border: no modulo for the +1 corner
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    idx = (iu.astype(np.int64) & (g - 1)) * (g + 1) + (iv.astype(np.int64) & (g - 1))
    c00, c01 = flat.take(idx), flat.take(idx + 1)
    c10, c11 = flat.take(idx + g + 1), flat.take(idx + g + 2)
    a = c00 + (c10 - c00) * fu
    b = c01 + (c11 - c01) * fu
    return a + (b - a) * fv


def _cell_hash(iu: np.ndarray, iv: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer cell."""
    h = (iu.astype(np.int64) * 73856093) ^ (iv.astype(np.int64) * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 0xFFFF).astype(F32) * F32(1.0 / 65536.0)


def _albedo(mat: Material, uv: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Albedo (M, 3) of surface coordinates ``uv`` (M, 2, metres) seen with pixel footprint (M,) metres."""
    ca, sa = math.cos(mat.angle), math.sin(mat.angle)
    u = (ca * uv[:, 0] + sa * uv[:, 1]) / mat.scale
    v = (-sa * uv[:, 0] + ca * uv[:, 1]) / mat.scale
    w = footprint / mat.scale
    cell = np.zeros_like(u)
    if mat.pattern == "checker":
        a, b = _box_square(u, w, 0.5), _box_square(v, w, 0.5)
        t = a + b - 2 * a * b
        cell = _cell_hash(np.floor(u), np.floor(v))
    elif mat.pattern == "stripes":
        t = _box_square(u, w, mat.duty)
    elif mat.pattern in ("tiles", "bricks"):
        if mat.pattern == "bricks":  # half-height rows, every other row shifted by half a brick
            v = 2.0 * v
            u = u + 0.5 * (np.floor(v) % 2)
            wv = 2.0 * w
        else:
            wv = w
        # Grout lines sit at the start of each period; shift so they are centred on cell borders.
        gu = _box_square(u + 0.5 * mat.duty, w, mat.duty)
        gv = _box_square(v + 0.5 * mat.duty, wv, mat.duty)
        t = 1.0 - (1.0 - gu) * (1.0 - gv)
        cell = _cell_hash(np.floor(u + 0.5 * mat.duty), np.floor(v + 0.5 * mat.duty)) * (1.0 - t)
    elif mat.pattern == "noise":
        t = np.zeros_like(u)
        amp, freq, total = 1.0, 1.0, 0.0
        for _ in range(3):
            fade = np.clip(1.5 - 2.0 * w * freq, 0.0, 1.0)
            t += amp * (0.5 + fade * (_value_noise(mat.lattice, u * freq + 7.3 * amp, v * freq) - 0.5))
            total += amp
            amp, freq = amp * 0.5, freq * 2.0
        t = np.clip((t / total - 0.5) * 2.5 + 0.5, 0.0, 1.0)
    else:
        t = np.zeros_like(u)
    c1, c2 = np.asarray(mat.c1, F32), np.asarray(mat.c2, F32)
    col = c1[None, :] + (c2 - c1)[None, :] * t[:, None]
    if mat.cell_var > 0:
        col = col * (1.0 + mat.cell_var * (cell[:, None] - 0.5))
    if mat.noise_amp > 0:  # fine multiplicative grain in metres, faded out where a pixel covers many cycles
        nu, nv = uv[:, 0] * mat.noise_freq, uv[:, 1] * mat.noise_freq
        fade = np.clip(1.5 - 2.0 * footprint * mat.noise_freq, 0.0, 1.0)
        n = _value_noise(mat.lattice, nu, nv) - 0.5
        col = col * (1.0 + mat.noise_amp * fade * n)[:, None]
    return np.clip(col, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------------------------
# primitives


def _sky_color(sky: dict[str, Any], dirs: np.ndarray, clouds: bool = True) -> np.ndarray:
    """Linear sky radiance (M, 3) of unit world directions: blue gradient, faint clouds, sun glow."""
    elev = np.clip(-dirs[:, 1], 0.0, 1.0)
    t = np.sqrt(elev)
    col = sky["horizon"][None] * (1 - t[:, None]) + sky["zenith"][None] * t[:, None]
    if clouds and sky["clouds"] > 0:
        e = np.maximum(elev, 0.04)
        cu, cv = dirs[:, 0] / e * 1.5, dirs[:, 2] / e * 1.5
        c = (
            _value_noise(sky["lattice"], cu, cv) * 0.6
            + _value_noise(sky["lattice"], 2.1 * cu + 3.3, 2.1 * cv) * 0.4
        )
        cover = np.clip((c - (1.0 - sky["clouds"])) * 3.0, 0.0, 1.0) * np.clip(elev * 8.0, 0.0, 1.0)
        col = col * (1 - cover[:, None]) + 0.95 * cover[:, None]
    cos_sun = np.clip(dirs @ sky["sun"], 0.0, 1.0)
    c2 = cos_sun * cos_sun
    c8 = (c2 * c2) ** 2
    glow = 0.25 * (c8 * c8) ** 2 + np.where(cos_sun > 0.99995, F32(2.0), F32(0.0))  # cos^32 glow + the disc
    col = col + glow[:, None]
    return col
