"""TartanAir v1 (CMU AirLab): AirSim-rendered stereo trajectories in ~30 environments, 640x480.

Official layout (FIRM, castacks/tartanair_tools README): ``ENV/{Easy,Hard}/P0XX/`` with ``image_left/000000_left.png``,
``image_right/000000_right.png``, ``depth_left/000000_left_depth.npy``, ``depth_right/...``, ``seg_*``, ``flow``,
``pose_{left,right}.txt``. Zips are per env/difficulty/modality and some extracted trees repeat the env folder
(DROID-SLAM: ``abandonedfactory/abandonedfactory/Easy/P011``), so trajectories are found as any ``P\\d{3}`` folder
whose parent is ``Easy`` or ``Hard``, at any depth (the env is the folder above the difficulty). Per-modality zips
extracted with different nesting spread one trajectory over several folders: each modality folder is taken from
wherever it is, and one present twice is read from the first copy (the other is listed as excluded).

Encoding: ``.npy`` H x W in **metres**, **planar z** (CORROBORATED: the official disparity = 80 / depth only holds
for z; issue tartanair_tools#67 "DepthPlanar"). The doc calls it "16-bit"; every loader loads it as float: any float
dtype is accepted (float16 would be the doc's "16-bit"), an **integer** array is refused -- read as metres, a uint16
file (millimetres, a disparity, a wrong folder) turns 99.8% of a frame into sky. Each decoded array is checked
against ``DEPTH_SPEC`` (float, H x W or H x W x 1, finite values 0 or 1 mm .. 10^7 m, +inf and NaN allowed because
the converter gives them a meaning); a frame that fails goes to failures naming the file and the values found.

Intrinsics (FIRM): fixed fx = fy = 320, cx = 320, cy = 240 for 640x480 (FoV 90 deg), both cameras. Pixel convention,
the evidence both ways (0.5 px either way):
- int-centre (pixel (c, r) has its centre at (c, r)): the dataset's own ground-truth optical flow was computed by
  its authors' generator (huyaoyu/ImageFlow, linked from ``data_type.md``), which back-projects the pixel grid
  ``u = 0 .. W-1`` with ``(u - cx) / f`` and cx = 320 -- the intrinsics used as int-centre numbers;
- corner (centre at (c + 0.5, r + 0.5)): AirSim / Unreal render a symmetric frustum, whose axis is the image
  centre W/2 = 320 in corner coordinates; TartanAir v2's official code (tartanairpy) builds K as 320 - 0.5 on an
  integer grid, i.e. corner.
Default **int-centre** (changed from corner in version 2): the v1 dataset's own code decides how its published
K is used, and the v1 flow labels agree with points built that way; v2's code is about v2 data
(``pixel_convention=corner`` reproduces the renderer-symmetry reading).

Sky: no semantic sky id (``seg`` ids are per-mesh and environment specific), so sky is a depth threshold (option
``sky_depth_m``, default 1000 m as CUT3R; the doc's example sky value is 10000): depth >= threshold (or +inf) is sky.
NaN and non-positive depth are invalid. CUT3R's extra 98th-percentile drop is not applied (an evaluation choice).
Cameras: left and right, each its own sample, when both the image and depth folders exist (an image folder without
its depth folder is listed as excluded).
Sources: datasets.md sec. 6 (castacks/tartanair_tools ``README.md``, ``data_type.md``; princeton-vl/DROID-SLAM
``droid_slam/data_readers/tartan.py``; CUT3R/CUT3R ``preprocess_tartanair.py``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datakit.geometry import PixelConvention, corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_npy, read_png_rgb
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._common_ii import (
    check_hw,
    group_by,
    list_files,
    natural_key,
    pick_modality_dir,
    rel,
    walk_dirs,
)
from datakit.sources.base import (
    FINITE,
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_OR_INF,
    Discovery,
    Excluded,
    SampleRef,
    Source,
)

TRAJ = re.compile(r"^P\d{3,}$")
DEPTH_SPEC = ArraySpec(
    "TartanAir depth",
    kinds="f",
    ndim=(2, 3),
    channels=(1,),
    finite_range=(1e-3, 1e7),
    nan_ok=True,
    posinf_ok=True,
    doc="float metres, planar z, sky a large value such as 10000",
)
DIFFICULTIES = {"easy": "Easy", "hard": "Hard"}


@dataclass
class TartanAirOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    fx: float = 320.0  # focal length in pixels, fixed for every image (FIRM, tartanair_tools README)
    fy: float = 320.0  # idem (FIRM)
    cx: float = 320.0  # principal point x (FIRM value), in pixel_convention
    cy: float = 240.0  # principal point y (FIRM value), in pixel_convention
    pixel_convention: PixelConvention = "int-centre"  # of cx, cy: v1's own flow generator (ImageFlow) indexes pixels from 0 with cx = 320; corner = renderer symmetry / v2 code
    sky_depth_m: float | None = 1000.0  # depth >= this (or +inf) = sky (CUT3R 1000 m; doc example 10000); None = no sky (+inf invalid, finite far values kept)
    max_depth_m: float | None = None  # optional cap below the sky threshold: beyond it -> invalid; None = no cap
    cameras: tuple[str, ...] = ("left", "right")  # stereo cameras to convert, each its own sample
    max_search_depth: int = 6  # how deep under the root trajectories (ENV/[ENV/]Easy/P000) are searched
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "fx": POSITIVE,
        "fy": POSITIVE,
        "cx": FINITE,
        "cy": FINITE,
        "sky_depth_m": POSITIVE_OR_INF,
        "max_depth_m": POSITIVE_OR_INF,
        "max_search_depth": NON_NEGATIVE,
    }


def _env_difficulty(traj: Path) -> tuple[str, str]:
    """(env, Easy|Hard) of a trajectory folder ``.../<env>/<difficulty>/P0XX``."""
    diff_dir = traj.parent
    env = diff_dir.parent.name if diff_dir.parent != diff_dir else "tartanair"
    return env, DIFFICULTIES[diff_dir.name.lower()]


@register
class TartanAirSource(Source):
    name = "tartanair"
    version = "2"  # 2: pixel_convention default int-centre
    description = (
        "TartanAir v1: AirSim stereo trajectories, 640x480, .npy planar depth in metres, fixed pinhole"
    )
    layout = """\
<ENV>[/<ENV>]/{Easy,Hard}/P0XX/   (any nesting depth; the env folder may repeat)
  image_left/000000_left.png     depth_left/000000_left_depth.npy
  image_right/000000_right.png   depth_right/000000_right_depth.npy   (optional)"""
    sky_rule = "depth >= 1000 m (option sky_depth_m) -> sky; NaN / non-positive -> invalid"
    Options = TartanAirOptions

    def _trajectories(self) -> list[Path]:
        def is_traj(d: Path) -> bool:
            return bool(TRAJ.match(d.name)) and d.parent.name.lower() in DIFFICULTIES

        return [d for d, _ in walk_dirs(self.root, self.options.max_search_depth, stop=is_traj) if is_traj(d)]

    def discover(self) -> Discovery:
        self.check_root()
        refs: list[SampleRef] = []
        excluded: list[Excluded] = []
        groups = group_by(self._trajectories(), lambda t: "_".join(_env_difficulty(t) + (t.name,)))
        for scene, copies in groups.items():
            env, diff = _env_difficulty(copies[0])
            traj = copies[0]
            for cam in self.options.cameras:
                img_dir = pick_modality_dir(copies, f"image_{cam}", self.root, excluded)
                depth_dir = pick_modality_dir(copies, f"depth_{cam}", self.root, excluded)
                if img_dir is None:
                    continue
                if depth_dir is None:
                    excluded.append(
                        Excluded(rel(self.root, img_dir), f"camera {cam} has no depth_{cam} folder")
                    )
                    continue
                suffix = f"_{cam}.png"
                for name in list_files(img_dir):
                    if not name.endswith(suffix):
                        continue
                    frame = name[: -len(suffix)]
                    files = (
                        ("rgb", rel(self.root, img_dir / name)),
                        ("depth", rel(self.root, depth_dir / f"{frame}_{cam}_depth.npy")),
                    )
                    refs.append(
                        SampleRef(
                            scene=scene,
                            frame=frame,
                            camera=cam,
                            files=files,
                            extra=(("env", env), ("difficulty", diff), ("trajectory", traj.name)),
                        )
                    )
        refs.sort(key=lambda r: (natural_key(r.scene), r.camera, natural_key(r.frame)))
        return Discovery(refs, excluded)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        depth_path = self.path(ref.file("depth"))
        depth = DEPTH_SPEC.check(depth_path, read_npy(depth_path))
        if depth.ndim == 3:
            depth = depth[..., 0]
        depth = depth.astype(np.float32).astype(np.float64)
        check_hw(ref, self.root, rgb=image, depth=depth)
        # the stored (float32) K; the points are back-projected through it
        k = corner_k(intrinsics_matrix(o.fx, o.fy, o.cx, o.cy), o.pixel_convention).astype(np.float32)

        with np.errstate(invalid="ignore"):
            sky = np.zeros(depth.shape, bool)
            if o.sky_depth_m is not None:
                sky = np.isposinf(depth) | (depth >= o.sky_depth_m)
            valid = np.isfinite(depth) & (depth > 0) & ~sky
            if o.max_depth_m is not None:
                valid &= depth <= o.max_depth_m
        points = points_from_depth(depth, valid, k, "z")
        meta = self.meta(
            ref, env=ref.get("env"), difficulty=ref.get("difficulty"), trajectory=ref.get("trajectory")
        )
        return Sample(image, points, valid, sky, k, meta).validate()
