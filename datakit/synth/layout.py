"""The raw on-disk layout of the ``procedural`` dataset, described once: ``RAW_LAYOUT`` below.

Why one place: the writer (``datakit.synth.writer``) and the reader (``datakit.sources.procedural``) must agree
on every file name and on the depth encoding. Both take the names and constants from here; ``README.txt`` of
every tree ``datakit synth`` writes is this text, and ``datakit sources procedural`` prints it. Change the
layout here and nowhere else.
"""

from __future__ import annotations

import zlib

import numpy as np

from datakit.seeding import seed_sequence

README_FILE = "README.txt"
CONFIG_FILE = "synth.json"
SCENES_DIR = "scenes"
# (role, file name) of the files every scene folder has; the converter finds them by role
SCENE_FILES = (
    ("rgb", "rgb.png"),
    ("depth", "depth.png"),
    ("sky", "sky.png"),
    ("intrinsics", "intrinsics.json"),
)
META_FILE = "meta.json"  # optional scene description
DEPTH_SCALE = 0.001  # metres per unit of depth.png
MAX_DEPTH_M = 65.535  # the largest depth a uint16 millimetre PNG can hold
SKY_VALUE = 255  # sky.png on sky pixels (0 elsewhere)

RAW_LAYOUT = """\
Layout
  README.txt                          this text
  synth.json                          the SynthConfig used (provenance)
  scenes/<split>_<index:06d>/
    rgb.png          8-bit RGB image, H x W
    depth.png        16-bit grayscale: planar depth z (distance along the optical axis, NOT along the ray)
                     in millimetres, z_m = value / 1000 (0.5 mm rounding); 0 = no depth (sky). Max 65.535 m:
                     outdoor scenes are cut off (fog, then sky) at a ray length of at most 60 m, so nothing
                     valid is clipped.
    sky.png          8-bit grayscale: 255 = sky, 0 = not sky (indoor scenes have no sky)
    intrinsics.json  {"fx", "fy", "cx", "cy", "width", "height", "convention": "corner"}: pinhole K in pixels;
                     "corner" = pixel (row r, col c) has its centre at (c + 0.5, r + 0.5). Camera axes: x right,
                     y down, z forward (OpenCV). Point of pixel (r, c): z * ((c + 0.5 - cx) / fx, (r + 0.5 - cy) / fy, 1).
    meta.json        optional scene description: kind (indoor/outdoor), fov, camera yaw/pitch/roll (degrees),
                     R_world_from_cam (world = level camera frame, y down), ground/floor plane in camera
                     coordinates [nx, ny, nz, d] (n . p = d), light, object list.

Sample <index> of split <split> with seed <seed> is rendered from SeedSequence([seed, crc32(split), index]):
the same whatever n or start_index is; another split name gives disjoint scenes. A rerun overwrites the scenes
it renders and leaves any other folder under scenes/ alone.
"""

README_TEXT = f"""\
Procedural RGB-D scenes written by `datakit synth` (datakit/synth/); read them with
`datakit convert procedural --src THIS_FOLDER --out SHARDS`.

{RAW_LAYOUT}"""


def scene_id(split: str, index: int) -> str:
    """The folder name of sample ``index`` of ``split`` under ``scenes/``."""
    return f"{split}_{index:06d}"


def sample_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    """The seed of one sample: a pure function of (seed, split, index). Derived by ``datakit.seeding`` from
    the words this layout documents (the split as its CRC-32), so raw sets regenerate byte-identically."""
    return seed_sequence(seed, zlib.crc32(split.encode("utf-8")), int(index))


def encode_depth_mm(z: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """Planar z (metres) -> uint16 millimetres, 0 on sky; refuses depths a uint16 cannot hold."""
    zz = np.where(sky | ~np.isfinite(z), 0.0, z)
    if np.any(zz > MAX_DEPTH_M) or np.any(zz < 0):
        raise ValueError(f"depth outside [0, {MAX_DEPTH_M}] m cannot be stored as uint16 millimetres")
    mm = np.rint(zz / DEPTH_SCALE)
    if np.any((mm == 0) & ~sky):
        raise ValueError("a non-sky pixel has depth below 0.5 mm and would read back as invalid")
    return mm.astype(np.uint16)
