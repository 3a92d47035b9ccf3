"""Small maths helpers of the renderer: rotations, HSV colours, unit vectors, the float32 shading dtype.

Why a module of its own: the primitives, the scene builders and the shading all use them, and none of those
should import another just for a rotation matrix.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-7  # smallest ray parameter counted as a hit (keeps a ray from hitting the surface it starts on)
F32 = np.float32  # shading runs in float32 (half the memory traffic); geometry (z) stays float64


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    """HSV (all in [0, 1]) to an RGB float array."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i], dtype=np.float64)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _yaw_rot(yaw: float) -> np.ndarray:
    """World -> local rotation of an object turned by ``yaw`` about the vertical axis."""
    return _ry(yaw).T


def _tilt_rot(yaw: float, tilt: float) -> np.ndarray:
    """World -> local rotation whose local y axis leans by ``tilt`` from vertical towards azimuth ``yaw``."""
    return (_ry(yaw) @ _rx(tilt)).T


# ---------------------------------------------------------------------------------------------------------------
# scene construction
