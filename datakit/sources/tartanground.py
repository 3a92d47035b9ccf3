"""TartanGround (CMU AirLab, TartanAir-v2 format): ground-robot trajectories, 12 pinhole cameras, 640x640.

Official layout (FIRM, castacks/tartanairpy docs): ``<Env>/seg_label_map.json`` and
``<Env>/Data_<robot>/P<nnnn>/{image,depth,seg}_<cam>/`` with ``000000_<cam>.png``, ``000000_<cam>_depth.png``,
``000000_<cam>_seg.png`` (seg name pattern UNVERIFIED), robots ``omni``, ``diff``, ``anymal``, cameras
``{lcam,rcam}_{front,left,right,back,top,bottom}``. TartanAir v2 proper uses ``Data_easy``/``Data_hard`` with the same
structure, so any ``Data_*`` folder is accepted, found at any depth; every camera folder of every robot and
trajectory is its own sample. A trajectory spread over several copies (zips extracted with different nesting) takes
each modality folder from wherever it is; one present twice is read once (the copy is listed as excluded).

Encoding (FIRM): depth is float32 metres packed into a 4-channel 8-bit PNG, **planar z**. Byte order trap: the
official reader views OpenCV's B, G, R, A buffer as little-endian float32, so on disk B = byte 0, G = 1, R = 2, A = 3
(option ``depth_channel_order`` = "bgra"; reading the PNG's R, G, B, A as bytes 0..3 gives garbage).

Intrinsics (FIRM): pinhole f = 320, principal point (320, 320) for 640x640, FoV 90 deg. Pixel convention, the
evidence both ways (0.5 px either way):
- corner: this dataset's own code (castacks/tartanairpy, written for the v2 format) builds K with 320 - 0.5 on an
  integer pixel grid in its customizer, and its point-cloud example back-projects ``u + 0.5`` with 320; the
  Unreal renderer's symmetric frustum has its axis at W/2 in corner coordinates;
- int-centre: TartanAir v1's flow generator (huyaoyu/ImageFlow) used the same 320 on the grid ``u = 0 .. W-1``
  -- but that is v1's code, for v1's data.
Default **corner**: the dataset's own code decides it (unchanged).

Encoding check: every decoded depth is checked against ``DEPTH_SPEC`` (float32, finite values 0 or 1 mm .. 10^7 m,
+inf and NaN allowed); bytes that decode to implausible floats (a wrong channel order, a PNG of another kind)
send the frame to failures with the values found.

Sky: ``seg_label_map.json`` ``{"name_map": {class: value}}`` per environment; the sky value differs per environment
(e.g. 64, 160, 7, 208) and is the entry named ``sky`` (some envs ``skysphere``, ``sky0``: option ``sky_names``). Depth
itself is "very large" on sky: depth >= ``sky_depth_m`` (1000 m, UNVERIFIED threshold) or +inf is a second signal.
With a seg map and a sky entry the class map wins: disagreements are counted (``sky_sentinel_disagree_px``),
far non-sky pixels are invalid, class-sky pixels are sky whatever their depth. Without either (indoor envs have no sky
entry; seg not downloaded) the depth threshold gives sky (``frames_sky_from_depth`` counts those frames).
NaN / non-positive depth -> invalid.
Sources: datasets.md sec. 12 (castacks/tartanairpy ``docs/tartanground.rst``, ``docs/modalities.rst``,
``tartanair/reader.py``, ``tartanair/customizer.py``, ``examples/accumulate_pointcloud.py``, ``tartanair/visualizer.py``).
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datakit.geometry import PixelConvention, corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_json, read_png_float32_rgba, read_png_rgb, read_png_u8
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

TRAJ = re.compile(r"^P\d+$")
LABEL_MAP = "seg_label_map.json"
DEPTH_SPEC = ArraySpec(
    "TartanGround depth",
    kinds="f",
    finite_range=(1e-3, 1e7),
    nan_ok=True,
    posinf_ok=True,
    doc="float32 metres in the 4 bytes of an RGBA8 PNG, planar z, sky a very large value",
)


@dataclass
class TartanGroundOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    fx: float = 320.0  # focal length in pixels for the 640x640 images (FIRM, tartanairpy docs)
    fy: float = 320.0  # idem (FIRM)
    cx: float = 320.0  # principal point x, corner convention (FIRM)
    cy: float = 320.0  # principal point y, corner convention (FIRM)
    pixel_convention: PixelConvention = "corner"  # of cx, cy (FIRM: customizer uses 319.5 on an integer grid)
    depth_channel_order: str = "bgra"  # PNG channel holding float byte 0,1,2,3 (FIRM: OpenCV BGRA buffer viewed as '<f4')
    sky_names: tuple[str, ...] = ("sky", "skysphere", "sky0")  # seg_label_map.json class names that mean sky (case-insensitive)
    sky_depth_m: float | None = 1000.0  # depth >= this (or +inf) = sky sentinel (UNVERIFIED: docs say "very large value"); None = off
    cameras: tuple[str, ...] = ()  # restrict to these cameras (e.g. lcam_front); empty = every image_<cam> folder
    max_search_depth: int = 6  # how deep under the root <Env>/Data_<robot>/P<nnnn> folders are searched
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "fx": POSITIVE,
        "fy": POSITIVE,
        "cx": FINITE,
        "cy": FINITE,
        "sky_depth_m": POSITIVE_OR_INF,
        "max_search_depth": NON_NEGATIVE,
    }


@functools.lru_cache(maxsize=64)
def _sky_values(path: str, names: tuple[str, ...]) -> tuple[int, ...]:
    """Seg values of the sky classes of one environment's ``seg_label_map.json`` (empty: no sky entry)."""
    data = read_json(path)
    name_map = data.get("name_map", data) if isinstance(data, dict) else None
    if not isinstance(name_map, dict):
        raise ValueError(f"{path}: expected {{'name_map': {{class: value}}}}")
    wanted = {n.lower() for n in names}
    values: list[int] = []
    for cls, value in name_map.items():
        if str(cls).lower() not in wanted:
            continue
        for v in value if isinstance(value, list) else [value]:
            try:
                values.append(int(v))
            except (TypeError, ValueError):
                raise ValueError(f"{path}: non-integer value {v!r} for class {cls!r}") from None
    return tuple(sorted(set(values)))


def _env_robot(traj: Path) -> tuple[str, str]:
    """(env, robot) of a trajectory folder ``.../<Env>/Data_<robot>/P<nnnn>``."""
    data_dir = traj.parent
    env = data_dir.parent.name if data_dir.parent != data_dir else "tartanground"
    return env, data_dir.name[len("Data_") :]


@register
class TartanGroundSource(Source):
    name = "tartanground"
    version = "1"
    description = (
        "TartanGround (TartanAir-v2 format): ground robots, 12 cameras, float32-in-RGBA8 PNG planar depth"
    )
    layout = """\
<Env>/seg_label_map.json        {"name_map": {"sky": <value>, ...}}  (per environment)
<Env>/Data_<robot>/P<nnnn>/     (robot: omni, diff, anymal; TartanAir v2: Data_easy, Data_hard)
  image_<cam>/000000_<cam>.png
  depth_<cam>/000000_<cam>_depth.png   float32 bytes in RGBA8 (B=byte0 ... A=byte3)
  seg_<cam>/000000_<cam>_seg.png       uint8 class values (optional)
cam in {lcam,rcam}_{front,left,right,back,top,bottom}"""
    sky_rule = "seg value of the env's 'sky' entry (seg_label_map.json); else depth >= 1000 m; far non-sky -> invalid"
    Options = TartanGroundOptions

    def _trajectories(self) -> list[Path]:
        def is_traj(d: Path) -> bool:
            return bool(TRAJ.match(d.name)) and d.parent.name.startswith("Data_")

        return [d for d, _ in walk_dirs(self.root, self.options.max_search_depth, stop=is_traj) if is_traj(d)]

    def _label_map(self, env_dir: Path) -> Path | None:
        d = env_dir
        if not d.is_relative_to(self.root):  # the root itself is a Data_<robot> folder
            return None
        while True:
            if (d / LABEL_MAP).is_file():
                return d / LABEL_MAP
            if d == self.root or d.parent == d:
                return None
            d = d.parent

    def discover(self) -> Discovery:
        self.check_root()
        refs: list[SampleRef] = []
        excluded: list[Excluded] = []
        groups = group_by(self._trajectories(), lambda t: "_".join(_env_robot(t) + (t.name,)))
        for scene, copies in groups.items():
            traj = copies[0]
            env, robot = _env_robot(traj)
            label_map = self._label_map(traj.parent.parent)
            cams = sorted(
                {
                    d.name[len("image_") :]
                    for c in copies
                    for d in c.iterdir()
                    if d.is_dir() and d.name.startswith("image_")
                }
            )
            for cam in cams:
                if self.options.cameras and cam not in self.options.cameras:
                    continue
                img_dir = pick_modality_dir(copies, f"image_{cam}", self.root, excluded)
                depth_dir = pick_modality_dir(copies, f"depth_{cam}", self.root, excluded)
                seg_dir = pick_modality_dir(copies, f"seg_{cam}", self.root, excluded)
                if img_dir is None:
                    continue
                if depth_dir is None:
                    excluded.append(
                        Excluded(rel(self.root, img_dir), f"camera {cam} has no depth_{cam} folder")
                    )
                    continue
                seg_names = set(list_files(seg_dir)) if seg_dir is not None else set()
                suffix = f"_{cam}.png"
                for name in list_files(img_dir):
                    if not name.endswith(suffix):
                        continue
                    frame = name[: -len(suffix)]
                    files = [
                        ("rgb", rel(self.root, img_dir / name)),
                        ("depth", rel(self.root, depth_dir / f"{frame}_{cam}_depth.png")),
                    ]
                    if f"{frame}_{cam}_seg.png" in seg_names:
                        files.append(("seg", rel(self.root, seg_dir / f"{frame}_{cam}_seg.png")))  # type: ignore[operator]
                    if label_map is not None:
                        files.append(("labels", rel(self.root, label_map)))
                    refs.append(
                        SampleRef(
                            scene=scene,
                            frame=frame,
                            camera=cam,
                            files=tuple(files),
                            extra=(("env", env), ("robot", robot), ("trajectory", traj.name)),
                        )
                    )
        refs.sort(key=lambda r: (natural_key(r.scene), r.camera, natural_key(r.frame)))
        return Discovery(refs, excluded)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        depth_path = self.path(ref.file("depth"))
        depth = read_png_float32_rgba(depth_path, channel_order=o.depth_channel_order)
        depth = DEPTH_SPEC.check(depth_path, depth).astype(np.float64)
        # the stored (float32) K; the points are back-projected through it
        k = corner_k(intrinsics_matrix(o.fx, o.fy, o.cx, o.cy), o.pixel_convention).astype(np.float32)

        with np.errstate(invalid="ignore"):
            far = np.zeros(depth.shape, bool)
            if o.sky_depth_m is not None:
                far = np.isposinf(depth) | (depth >= o.sky_depth_m)
        sky_values = (
            _sky_values(str(self.path(ref.file("labels"))), o.sky_names) if ref.has_file("labels") else ()
        )
        counters: dict[str, int] = {}
        if ref.has_file("seg") and sky_values:
            seg = read_png_u8(self.path(ref.file("seg")))
            if seg.ndim == 3:
                seg = seg[..., 0]
            check_hw(ref, self.root, rgb=image, depth=depth, seg=seg)
            sky = np.isin(seg, sky_values)
            counters["sky_sentinel_disagree_px"] = int(np.count_nonzero(sky ^ far))
            sky_source = "seg"
        else:
            check_hw(ref, self.root, rgb=image, depth=depth)
            sky = far
            counters["frames_sky_from_depth"] = 1
            sky_source = "depth"
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(depth) & (depth > 0) & ~far & ~sky
        points = points_from_depth(depth, valid, k, "z")
        meta = self.meta(
            ref,
            env=ref.get("env"),
            robot=ref.get("robot"),
            trajectory=ref.get("trajectory"),
            sky_source=sky_source,
            sky_values=list(sky_values),
            counters=counters,
        )
        return Sample(image, points, valid, sky, k, meta).validate()
