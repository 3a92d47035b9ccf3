"""EDEN (Enclosed garDEN scenes, lhoangan.github.io/eden): synthetic garden stereo sequences under five lighting modes.

No official format documentation was found; everything below comes from CUT3R's converter (SINGLE) and one
other third-party loader that confirms L/R pairs in ``RGB`` and depth in metres (SINGLE), so most facts are options.

Layout: ``RGB/<scene>/<mode>/<basename>_{L,R}.png``, ``Depth/<scene>/<mode>/<basename>_{L,R}.mat``,
``cam_matrix/<scene>/<mode>/<basename>.mat`` with mode in clear, cloudy, overcast, sunset, twilight (any mode
folder is accepted). A sample is one depth file: ``_L`` gives the left camera, ``_R`` (UNVERIFIED, expected by
symmetry) the right; both cameras are separate samples. The scene id is ``<scene>/<mode>``.

Encoding: MATLAB ``.mat``, variable ``Depth`` (``depth_key``), a 3-D array whose channel 0 (``depth_channel``) is
the depth map (2-D arrays are accepted). The files may be MATLAB v5 (scipy) or v7.3 (HDF5); the version is read
from the header, never from the extension, and v7.3 arrays are transposed back from column-major (handled by
``datakit.raw.codecs.read_mat``). Units metres (UNVERIFIED, ``depth_scale`` = 1), planar z (UNVERIFIED, ``depth_kind``
= "z"; CUT3R treats it as metric planar depth).

Intrinsics: ``cam_matrix/.../<basename>.mat`` variable ``K_L`` (SINGLE), ``K_R`` for the right camera
(UNVERIFIED; when absent the left K is used -- rectified rendered rigs share K -- and the frames are counted in
``k_right_from_left``). A MATLAB ``cameraIntrinsics``-style transposed K ([fx 0 0; s fy 0; cx cy 1]) is detected
and fixed (``k_layout`` = "auto"). Pixel convention: UNVERIFIED; default corner, under which a K with cx = W/2,
cy = H/2 (the only K shape seen in a third-party loader: [[640, 0, 320], [0, 640, 240]] for 640x480) is an exactly
centred render camera; "int-centre" and MATLAB's "one-based" are available. The world/pose axes (``RT_L``,
UNVERIFIED) do not matter: points are built in the camera frame from K, hence in OpenCV axes by construction.

Sky: EDEN ships semantic maps but their ids are unknown, and no source says how EDEN stores sky depth. The one
public loader (CUT3R ``eden.py``) turns NaN / +-inf into 0, i.e. **invalid**; that is the default
(``nonfinite_is_sky`` = False, changed from True in version 2). ``nonfinite_is_sky`` = True makes them sky,
optionally also depth >= ``sky_min_depth`` (a renderer far value). depth <= 0 is invalid. Evidence that would
change the default: EDEN's own code or documentation saying sky is rendered at infinity, or a check on real
frames that the non-finite pixels are exactly the semantic map's sky class (once its ids are known) -- then
sky, not invalid, is what those pixels are.

Depth contract: EDEN's depth is float metres (CUT3R reads it as such), so a float array is accepted as stored
(``STORED_SPEC``) and an integer one only with an explicit ``depth_scale`` other than 1: an integer ``Depth`` is a
fixed-point encoding (uint16 millimetres, say), and read as metres every value would be 1000x too far while still
lying in the plausible range. The metric depth (after ``depth_scale``) is checked against ``DEPTH_SPEC`` (finite values 0 or 1 mm .. 10^5 m; NaN and +-inf allowed,
their meaning is the sky rule above): a wrong ``depth_scale`` or a corrupt file fails the frame with the values
found instead of converting.

Sources: CUT3R/CUT3R ``datasets_preprocess/preprocess_eden.py``, ``src/dust3r/datasets/eden.py``, ``docs/preprocess.md``;
a third-party ``EdenDataset`` loader (L/R pairs in RGB, ``RT_L`` poses, "Eden has depth in m").
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import DepthKind, corner_k, points_from_depth
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_mat, read_png_rgb
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources.base import NON_NEGATIVE, POSITIVE, Discovery, SampleRef, Source

_DEPTH_RE = re.compile(r"^(.+)_([LR])\.mat$")
CAMERA_NAMES = {"L": "left", "R": "right"}
DEPTH_SPEC = ArraySpec(
    "EDEN depth (metres, after depth_scale)",
    kinds="f",
    finite_range=(1e-3, 1e5),
    nan_ok=True,
    posinf_ok=True,
    neginf_ok=True,
    doc="MAT variable Depth, channel 0, metric planar depth (CUT3R)",
)
STORED_SPEC = ArraySpec(  # the stored array when depth_scale = 1 (metres as stored): float only
    "EDEN Depth as stored",
    kinds="f",
    ndim=(2, 3),
    nan_ok=True,
    posinf_ok=True,
    neginf_ok=True,
    doc="float metres; integer depth (e.g. uint16 mm) needs --option depth_scale=<metres per unit>",
)


@dataclass
class EdenOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    cameras: tuple[str, ...] = ("L", "R")  # file suffixes to convert: L = left, R = right (R files UNVERIFIED); each is its own sample
    depth_key: str = "Depth"  # MAT variable holding depth (SINGLE: CUT3R)
    depth_channel: int = 0  # channel of a 3-D Depth array that is the depth map (SINGLE: CUT3R takes [..., 0])
    depth_scale: float = 1.0  # metres per stored unit (UNVERIFIED: metres assumed, as CUT3R)
    depth_kind: DepthKind = "z"  # planar z or ray distance (UNVERIFIED: planar assumed, as CUT3R)
    k_key_left: str = "K_L"  # MAT variable of the left K in cam_matrix/.../<basename>.mat (SINGLE: CUT3R)
    k_key_right: str = "K_R"  # MAT variable of the right K (UNVERIFIED: by symmetry)
    right_k_fallback_left: bool = True  # use the left K when the right one is absent (counted: k_right_from_left)
    k_layout: Literal["auto", "standard", "transposed"] = "auto"  # auto: fix a MATLAB-style transposed K ([fx 0 0; s fy 0; cx cy 1])
    pixel_convention: Literal["corner", "int-centre", "one-based"] = "corner"  # of K's cx, cy (UNVERIFIED; corner + cx = W/2 = centred camera)
    nonfinite_is_sky: bool = False  # NaN / inf depth is sky (True) or invalid (False: what the one public loader, CUT3R, does; UNVERIFIED)
    sky_min_depth: float | None = None  # also sky: depth (after depth_scale) >= this (a renderer far value); None = off
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "depth_channel": NON_NEGATIVE,
        "depth_scale": POSITIVE,
        "sky_min_depth": POSITIVE,
    }


def standard_k(k: np.ndarray, layout: str, where: str) -> np.ndarray:
    """A 3x3 upper-triangular pinhole K; ``auto`` transposes MATLAB's row-vector layout when it sees it."""
    k = np.asarray(k, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"{where}: K must be 3x3, got shape {k.shape}")
    looks_transposed = abs(k[2, 0]) + abs(k[2, 1]) > 0 and abs(k[0, 2]) + abs(k[1, 2]) == 0
    if layout == "transposed" or (layout == "auto" and looks_transposed):
        k = k.T
    if abs(k[2, 2] - 1.0) > 1e-6 or abs(k[2, 0]) + abs(k[2, 1]) > 0 or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"{where}: not a pinhole K after layout {layout!r}: {k.tolist()}")
    return k


@register
class EdenSource(Source):
    name = "eden"
    version = "2"  # 2: non-finite depth invalid by default
    description = "EDEN synthetic gardens: MATLAB .mat (v5 or v7.3) depth 'Depth' and K 'K_L'/'K_R', left and right cameras"
    layout = """<src>/RGB/<scene>/<mode>/<basename>_{L,R}.png
<src>/Depth/<scene>/<mode>/<basename>_{L,R}.mat        variable Depth (H, W, C), channel 0 = depth
<src>/cam_matrix/<scene>/<mode>/<basename>.mat         variables K_L (and K_R)
mode in clear, cloudy, overcast, sunset, twilight; every Depth file is a sample (camera from _L / _R)"""
    sky_rule = "none by default: non-finite depth (NaN/inf) is invalid as in CUT3R (option nonfinite_is_sky); depth <= 0 is invalid"
    Options = EdenOptions

    def discover(self) -> Discovery:
        self.check_root()
        depth_root = self.root / "Depth"
        if not depth_root.is_dir():
            raise FileNotFoundError(
                f"{self.name}: no Depth/ folder under {self.root}. Expected layout:\n{self.layout}"
            )
        wanted = set(self.options.cameras)
        refs: list[SampleRef] = []
        for dirpath, dirnames, filenames in os.walk(depth_root, followlinks=True):
            # a directory named like a depth file is a sample (it fails on load), not a folder to enter
            frames = filenames + [d for d in dirnames if _DEPTH_RE.match(d)]
            dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and not _DEPTH_RE.match(d))
            rel = Path(dirpath).relative_to(depth_root).as_posix()
            for name in sorted(frames):
                m = _DEPTH_RE.match(name)
                if not m or m.group(2) not in wanted:
                    continue
                base, side = m.group(1), m.group(2)
                sub = "" if rel == "." else f"{rel}/"
                refs.append(
                    SampleRef(
                        scene=rel,
                        frame=base,
                        camera=CAMERA_NAMES[side],
                        files=(
                            ("depth", f"Depth/{sub}{name}"),
                            ("rgb", f"RGB/{sub}{base}_{side}.png"),
                            ("cam", f"cam_matrix/{sub}{base}.mat"),
                        ),
                        extra=(("side", side),),
                    )
                )
        refs.sort(key=lambda r: (r.scene, r.frame, r.camera))
        return Discovery(refs=refs)

    def read_depth(self, path: Path) -> np.ndarray:
        """Depth (H, W) float64 in stored units from a Depth .mat file."""
        arr = np.asarray(read_mat(path, self.options.depth_key))
        if self.options.depth_scale == 1.0 and np.issubdtype(arr.dtype, np.number):
            STORED_SPEC.check(path, arr)  # integers as metres: a fixed-point file read 1000x too far
        if arr.ndim == 3:
            c = self.options.depth_channel
            if not 0 <= c < arr.shape[2]:
                raise ValueError(
                    f"{path}: depth_channel {c} out of range for {self.options.depth_key} of shape {arr.shape}"
                )
            arr = arr[..., c]
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
            raise ValueError(
                f"{path}: {self.options.depth_key} must be a numeric (H, W[, C]) array, got {arr.dtype} {arr.shape}"
            )
        return arr.astype(np.float64)

    def read_k(self, path: Path, side: str) -> tuple[np.ndarray, bool]:
        """(K as stored, in ``pixel_convention``; whether the left K stood in for a missing right one)."""
        opts = self.options
        variables = read_mat(path)
        assert isinstance(variables, dict)
        key = opts.k_key_left if side == "L" else opts.k_key_right
        fell_back = False
        if (
            key not in variables
            and side == "R"
            and opts.right_k_fallback_left
            and opts.k_key_left in variables
        ):
            key, fell_back = opts.k_key_left, True
        if key not in variables:
            raise ValueError(f"{path}: missing MAT variable {key!r}; available: {sorted(variables)}")
        return standard_k(variables[key], opts.k_layout, f"{path} {key}"), fell_back

    def load(self, ref: SampleRef) -> Sample:
        opts = self.options
        depth_path, rgb_path, cam_path = (self.path(ref.file(r)) for r in ("depth", "rgb", "cam"))
        depth = DEPTH_SPEC.check(depth_path, self.read_depth(depth_path) * opts.depth_scale)
        image = read_png_rgb(rgb_path)
        if image.shape[:2] != depth.shape:
            raise ValueError(
                f"sample {ref.id}: RGB {rgb_path} is {list(image.shape[:2])} but depth {depth_path} is {list(depth.shape)}"
            )
        k_stored, fell_back = self.read_k(cam_path, ref.get("side"))
        k = corner_k(k_stored, opts.pixel_convention)
        sky = ~np.isfinite(depth) if opts.nonfinite_is_sky else np.zeros(depth.shape, dtype=bool)
        if opts.sky_min_depth is not None:
            with np.errstate(invalid="ignore"):
                sky |= depth >= opts.sky_min_depth
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(depth) & (depth > 0) & ~sky
        points = points_from_depth(depth, valid, k, opts.depth_kind)
        meta = self.meta(ref)
        if fell_back:
            meta["counters"] = {"k_right_from_left": 1}
        return Sample(
            image=image, points=points, valid=valid, sky=sky, intrinsics=k.astype(np.float32), meta=meta
        ).validate()
