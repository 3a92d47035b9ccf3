"""What the renderer is asked for (``SynthConfig``) and what it returns (``RenderedScene``).

Why apart from the renderer: the writer, the scene builders and the tests all name these types, and a type
module imports nothing heavier than numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from datakit.synth.layout import encode_depth_mm

SceneKind = Literal["indoor", "outdoor", "plane"]
OUTDOOR_MAX_DISTANCE = (30.0, 60.0)  # fog / sky cut-off range along the ray, metres (< layout.MAX_DEPTH_M)


@dataclass
class SynthConfig:
    """What ``write_raw`` renders. Angles in degrees, lengths in metres."""

    n: int = 256  # number of scenes
    size: int | tuple[int, int] = 256  # S (square S x S) or (H, W)
    seed: int = 0
    outdoor_fraction: float = 0.5  # probability that a scene is outdoor (else indoor)
    fov_deg: tuple[float, float] = (40.0, 100.0)  # horizontal field of view range (uniform)
    principal_jitter: float = 0.03  # max |cx - W/2| / W and |cy - H/2| / H
    pitch_indoor_deg: tuple[float, float] = (-30.0, 25.0)  # positive looks up
    pitch_outdoor_deg: tuple[float, float] = (-25.0, 10.0)
    roll_deg: tuple[float, float] = (-12.0, 12.0)
    aspect_range: tuple[float, float] | None = None  # optional per-scene W / H range (H from size, W varies)
    shadows: bool = True
    noise_std: float = 0.01  # sensor noise (fraction of full scale)
    split: str = "train"  # part of the per-sample seed and of the scene id: another name = disjoint scenes
    start_index: int = 0
    workers: int = 1  # processes used by write_raw (the output does not depend on it)

    def hw(self) -> tuple[int, int]:
        if isinstance(self.size, int):
            return int(self.size), int(self.size)
        h, w = self.size
        return int(h), int(w)


@dataclass
class RenderedScene:
    """One render. ``z`` is planar depth in metres (inf on sky); ``instance`` the index of the hit object in
    ``meta["objects"]`` (-1 on sky); ``normal`` the unit surface normal in camera coordinates, facing the camera.

    ``meta["objects"][i]`` = {type, name, center (world), size, rot (world -> local)} with the meaning of
    ``Prim``'s fields, so a test can check every hit against its analytic surface."""

    image: np.ndarray  # uint8 (H, W, 3)
    z: np.ndarray  # float64 (H, W)
    sky: np.ndarray  # bool (H, W)
    k: np.ndarray  # float64 (3, 3), corner convention
    meta: dict[str, Any]
    instance: np.ndarray  # int16 (H, W)
    normal: np.ndarray  # float32 (H, W, 3)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsics matrix
        return self.k

    @property
    def depth_mm(self) -> np.ndarray:
        """The uint16 millimetre encoding of ``z`` written to depth.png (0 on sky)."""
        return encode_depth_mm(self.z, self.sky)
