"""MVS-Synth (GTA V): 120 sequences x 100 frames of urban game captures with per-frame pinhole cameras.

Official layout (FIRM, DeepMVS download script): three archives ``GTAV_540`` (960x540), ``GTAV_720`` (1280x720) and
``GTAV_1080`` (1920x1080), each ``GTAV_<res>/num_images.json`` plus ``GTAV_<res>/<seq>/{images/NNNN.png,
depths/NNNN.exr, poses/NNNN.json}``. ``--src`` may be one archive folder, a folder holding several archives
(``archives`` picks some), or a flat folder of sequences (map-anything's layout). Scene id: ``<archive>/<seq>``
(or ``<seq>`` for a flat folder of sequences), so the three resolutions never collide.

Encoding: ``depths/NNNN.exr`` is a float32 single-channel EXR (channel ``Y`` per a third-party conversion report,
SINGLE: ``depth_channel``; a file with one channel of another name is read as well). **Planar z** (CORROBORATED:
DeepMVS back-projects ((u - c_x) / f_x * z, (v - c_y) / f_y * z, z); map-anything treats it as z-depth). Sky is
**+inf** (map-anything). 0 is invalid (DeepMVS); NaN and -inf are invalid too.

Units: GTA game units. map-anything divides depth by 10 to get metres ("checked on car lengths and people") --
SINGLE; DeepMVS and CUT3R use raw values (CUT3R marks the dataset non-metric). Default, per datasets.md sec. 11:
raw values (``depth_scale`` = 1.0); ``depth_scale=0.1`` follows map-anything. The scale is recorded in meta
(``depth_scale``) so a mixture can tell. CUT3R also drops depth above 1000 and above the 98th percentile; that
is a training choice, off by default (``max_depth``).

Intrinsics (FIRM, DeepMVS): per frame ``poses/NNNN.json`` with ``f_x``, ``f_y``, ``c_x``, ``c_y`` (pixels) and
``extrinsic`` (4x4 world->camera). The camera frame is OpenCV-like (z forward, image y down: DeepMVS projection);
the left-handed GTA world frame does not matter for camera-space points.

Pixel convention, the evidence both ways (0.5 px either way):
- int-centre: the dataset author's own code (DeepMVS ``generate_volume_train.py``) back-projects the pixel grid
  ``np.mgrid`` (0 .. W-1) with ``(x - c_x) / f_x``, i.e. uses the published numbers as int-centre;
- corner: a game renders a symmetric frustum, whose axis lies at W/2 in corner coordinates; if the published c_x
  is exactly W/2, corner is what the renderer did.
Default **int-centre** (changed from corner in version 2): the dataset's own code decides how its numbers are used.

Intrinsics check (every frame): a GTA V render has square pixels and a centred principal point, so a K with
|c_x - W/2| > ``k_centre_tol`` * W (likewise c_y), or |f_x / f_y - 1| > ``k_aspect_tol``, does not belong to its
image. Known cause: **older GTAV_540 downloads** (the archive was re-uploaded in 2025) carry JSON numbers whose
c_x is for an 810-px-wide frame and whose f_x is for a 960-px-wide one (DeepMVS issue 13; nianticlabs' mvsanywhere
hard-codes ``f_x * 2 * 810 / 1920`` with 810 as the width that scales c_x; a public MASt3R-style loader does the
same). Whether those old images are 960 or 810 px wide, the true pixel values are f_x * W / 960 and c_x * W / 810
(W = the image's width): for W = 960 only c_x moves (405 -> 480), for W = 810 only f_x (1.185x too long).
``k_check``: "fail" (default) sends the frame to failures with the numbers and the fix; "correct_gtav540" applies
that correction to a 540-px-high frame that fails, keeps it only if the corrected K passes, and counts it
(``k_corrected_gtav540``); "off" trusts the JSON. Default fail, not correct: the correction comes from peer loaders,
not from the dataset's author, and a re-downloaded archive needs none -- a wrong K must never pass silently, and
the failure message names the option.

Sources: phuang17/DeepMVS ``python/download_training_datasets.py``, ``python/generate_volume_train.py``;
facebookresearch/map-anything ``data_processing/wai_processing/scripts/conversion/mvs_synth.py``; CUT3R/CUT3R
``datasets_preprocess/preprocess_mvs_synth.py``; HF ``ZhengGuangze/MVS-Synth_vlbm`` report (channel Y).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import PixelConvention, intrinsics_matrix, points_from_depth, to_corner_intrinsics
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import exr_channels, read_exr_channel, read_json, read_png_rgb
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources.base import POSITIVE, POSITIVE_OR_INF, Discovery, SampleRef, Source

# FIRM (DeepMVS); only a grouping hint for shards (old GTAV_540 downloads may hold 810-px-wide images)
ARCHIVE_HW = {"GTAV_540": (540, 960), "GTAV_720": (720, 1280), "GTAV_1080": (1080, 1920)}
DEPTH_SPEC = ArraySpec(
    "MVS-Synth depth",
    kinds="f",
    finite_range=(1e-3, 1e6),
    nan_ok=True,
    posinf_ok=True,
    neginf_ok=True,
    doc="float32 planar z in GTA units, +inf = sky, 0 = invalid",
)
GTAV540_F_WIDTH, GTAV540_C_WIDTH = 960.0, 810.0  # the widths the old GTAV_540 JSON's f_x and c_x are for


@dataclass
class MVSSynthOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    depth_scale: float = 1.0  # metres per GTA unit: 1 = raw (DeepMVS, CUT3R; datasets.md default); 0.1 = map-anything's metric claim (SINGLE)
    depth_channel: str = "Y"  # EXR channel of depths/NNNN.exr (SINGLE: third-party report); a lone channel of another name is used too
    pixel_convention: PixelConvention = "int-centre"  # of c_x, c_y: DeepMVS (the author's code) uses them on the 0-based pixel grid; corner = frustum symmetry
    max_depth: float | None = None  # depth (after depth_scale) beyond this -> invalid, not sky; None = no cap (CUT3R: 1000 raw)
    archives: tuple[str, ...] = ()  # archive folders to convert (GTAV_540, GTAV_720, GTAV_1080); empty = all found
    k_check: Literal["fail", "correct_gtav540", "off"] = "fail"  # a K that does not fit its image: fail the frame, fix the old GTAV_540 numbers, or trust it
    k_centre_tol: float = 0.02  # |c - side/2| allowed, as a fraction of the side (broken GTAV_540: 7.8%)
    k_aspect_tol: float = 0.02  # |f_x / f_y - 1| allowed (square game pixels; broken GTAV_540 at 810 px: 18.5%)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "depth_scale": POSITIVE,
        "max_depth": POSITIVE_OR_INF,
        "k_centre_tol": POSITIVE,
        "k_aspect_tol": POSITIVE,
    }


def _is_sequence(d: Path) -> bool:
    return (d / "depths").is_dir()


def _subdirs(d: Path) -> list[Path]:
    try:
        return sorted(
            (Path(e.path) for e in os.scandir(d) if e.is_dir() and not e.name.startswith(".")),
            key=lambda p: p.name,
        )
    except OSError:
        return []


@register
class MVSSynthSource(Source):
    name = "mvs_synth"
    version = "2"  # 2: int-centre default, intrinsics check
    description = (
        "MVS-Synth (GTA V): float32 EXR planar depth with +inf sky, per-frame JSON pinhole intrinsics"
    )
    layout = """<src>/GTAV_{540,720,1080}/num_images.json
<src>/GTAV_<res>/<seq>/images/NNNN.png
<src>/GTAV_<res>/<seq>/depths/NNNN.exr      float32, channel Y, +inf = sky
<src>/GTAV_<res>/<seq>/poses/NNNN.json      {"f_x", "f_y", "c_x", "c_y", "extrinsic"}
also: <src> = one GTAV_<res> folder, or a flat folder of <seq>/ (map-anything)"""
    sky_rule = "depth == +inf is sky; 0, NaN, -inf are invalid"
    Options = MVSSynthOptions

    def sequences(self) -> list[tuple[str, Path]]:
        """(scene id, folder) of every sequence: a folder with depths/, at the root level or one archive below."""
        wanted = set(self.options.archives)
        found: list[tuple[str, Path]] = []
        # A root that is itself an archive keeps the archive name in the scene id, as when its parent is given.
        prefix = f"{self.root.name}/" if self.root.name in ARCHIVE_HW else ""
        for d in _subdirs(self.root):
            if _is_sequence(d):
                if not wanted or self.root.name in wanted:
                    found.append((prefix + d.name, d))
                continue
            if wanted and d.name not in wanted:
                continue
            found.extend((f"{d.name}/{s.name}", s) for s in _subdirs(d) if _is_sequence(s))
        return found

    def discover(self) -> Discovery:
        self.check_root()
        refs: list[SampleRef] = []
        for scene, folder in self.sequences():
            names = sorted(e.name for e in os.scandir(folder / "depths") if e.name.endswith(".exr"))
            rel = folder.relative_to(self.root).as_posix()
            hw = ARCHIVE_HW.get(scene.split("/")[0]) if "/" in scene else None
            for name in names:
                stem = name[: -len(".exr")]
                refs.append(
                    SampleRef(
                        scene=scene,
                        frame=stem,
                        camera="cam0",
                        files=(
                            ("depth", f"{rel}/depths/{name}"),
                            ("rgb", f"{rel}/images/{stem}.png"),
                            ("pose", f"{rel}/poses/{stem}.json"),
                        ),
                        hw=hw,
                    )
                )
        refs.sort(key=lambda r: (r.scene, r.frame))
        return Discovery(refs=refs)

    def read_depth(self, path: Path) -> np.ndarray:
        channel = self.options.depth_channel
        names = exr_channels(path)
        if channel not in names and len(names) == 1:
            channel = names[0]
        return DEPTH_SPEC.check(path, read_exr_channel(path, channel))

    def k_problem(self, values: tuple[float, float, float, float], hw: tuple[int, int]) -> str | None:
        """Why (fx, fy, cx, cy) cannot belong to an image of ``hw`` (None when it can)."""
        fx, fy, cx, cy = values
        h, w = hw
        to_corner = 0.5 if self.options.pixel_convention == "int-centre" else 0.0
        tol, problems = self.options.k_centre_tol, []
        for name, c, side in (("c_x", cx, w), ("c_y", cy, h)):
            off = c + to_corner - side / 2  # the centre of the image is side/2 in corner coordinates
            if abs(off) > tol * side:
                problems.append(f"{name}={c:g} is {off:+.1f} px from the centre {side / 2 - to_corner:g}")
        if abs(fx / fy - 1.0) > self.options.k_aspect_tol:
            problems.append(f"f_x/f_y={fx / fy:.4f} (f_x={fx:g}, f_y={fy:g}) but game pixels are square")
        return "; ".join(problems) or None

    def checked_intrinsics(
        self, path: Path, values: tuple[float, float, float, float], hw: tuple[int, int]
    ) -> tuple[tuple[float, float, float, float], bool]:
        """(fx, fy, cx, cy) that fit the image, and whether the GTAV_540 correction was applied."""
        mode = self.options.k_check
        problem = None if mode == "off" else self.k_problem(values, hw)
        if problem is None:
            return values, False
        h, w = hw
        where = f"{path}: intrinsics do not fit the {w}x{h} image: {problem}"
        if mode == "correct_gtav540" and h == 540:
            fx, fy, cx, cy = values
            fixed = (fx * w / GTAV540_F_WIDTH, fy, cx * w / GTAV540_C_WIDTH, cy)
            still = self.k_problem(fixed, hw)
            if still is None:
                return fixed, True
            raise ValueError(f"{where}; with the GTAV_540 correction still: {still}")
        hint = (
            "older GTAV_540 downloads carry such numbers (DeepMVS issue 13): download the archive again, or "
            "convert with --option k_check=correct_gtav540"
            if h == 540
            else "check the pose file belongs to this image"
        )
        raise ValueError(f"{where} ({hint})")

    @staticmethod
    def read_intrinsics(path: Path) -> tuple[float, float, float, float]:
        pose = read_json(path)
        try:
            values = tuple(float(pose[k]) for k in ("f_x", "f_y", "c_x", "c_y"))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: needs numeric f_x, f_y, c_x, c_y ({e!r})") from None
        if not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0:
            raise ValueError(f"{path}: bad intrinsics {values}")
        return values  # type: ignore[return-value]

    def load(self, ref: SampleRef) -> Sample:
        opts = self.options
        depth_path, rgb_path, pose_path = (self.path(ref.file(r)) for r in ("depth", "rgb", "pose"))
        raw = self.read_depth(depth_path).astype(np.float64)
        image = read_png_rgb(rgb_path)
        if image.shape[:2] != raw.shape:
            raise ValueError(
                f"sample {ref.id}: RGB {rgb_path} is {list(image.shape[:2])} but depth {depth_path} is {list(raw.shape)}"
            )
        stored = self.read_intrinsics(pose_path)
        (fx, fy, cx, cy), corrected = self.checked_intrinsics(pose_path, stored, raw.shape)
        k = to_corner_intrinsics(intrinsics_matrix(fx, fy, cx, cy), opts.pixel_convention)
        sky = np.isposinf(raw)
        depth = np.where(np.isfinite(raw), raw, 0.0) * opts.depth_scale
        valid = np.isfinite(raw) & (depth > 0)
        if opts.max_depth is not None:
            valid &= depth <= opts.max_depth
        points = points_from_depth(depth, valid, k, "z")
        return Sample(
            image=image,
            points=points,
            valid=valid,
            sky=sky,
            intrinsics=k.astype(np.float32),
            meta=self.meta(
                ref,
                depth_scale=float(opts.depth_scale),
                intrinsics_corrected=corrected,
                **({"counters": {"k_corrected_gtav540": 1}} if corrected else {}),
            ),
        ).validate()
