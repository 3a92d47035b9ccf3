"""KITTI, Eigen test split with the KITTI depth benchmark's annotated ground truth (652 of 697 frames).

Official layout: the KITTI raw sequences ``<date>/<drive>_sync/image_02/data/<frame>.png`` (rectified colour,
~1242x375) with ``<date>/calib_cam_to_cam.txt``, and the depth benchmark's "annotated depth maps"
``<drive>_sync/proj_depth/groundtruth/image_02/<frame>.png``, which the download splits into ``train/`` and
``val/`` (and ``data_depth_annotated/`` when extracted as is); every one of those folders is searched (FIRM,
KITTI depth devkit; metrics.md sec. 4). Marigold's test tar keeps both trees at one root; also accepted.

Test list: the packaged copy of Marigold's ``eigen_test_files_with_gt.txt``: 697 rows ``rgb depth focal``; the 45
rows whose depth is ``None`` have no annotated GT and are listed as excluded (the 652-frame protocol). The focal
column is checked against the calibration file (a wrong ``<date>`` folder shows up as a clear error).

Encoding: uint16 PNG, depth = value / 256 m, 0 = no LiDAR return (semi-dense, nothing in the sky / top rows)
(FIRM, devkit). Planar z in the rectified camera (FIRM).

Intrinsics: ``P_rect_02`` (``P_rect_03`` for ``image_03``) of ``calib_cam_to_cam.txt``; K = its left 3x3 (the
4th column is the rectified baseline offset, not part of the camera's own projection). The devkit and the GT
generation index pixels MATLAB-style (monodepth2 subtracts 1 "to match the KITTI matlab code"), so K is read as
**one-based** (INFERRED; an option).

Evaluation protocol (Marigold ``kitti_dataset.py``, config ``data_kitti_eigen_test.yaml``):
* KB crop (``kb_crop``): the bottom 352 rows and the centred 1216 columns, applied **as an image crop** to image,
  depth and K (top = H - 352, left = (W - 1216) // 2), as Marigold does, so every sample is 352x1216;
* valid = 1e-5 < d < 80 m AND the **Eigen crop** (rows 0.3324324..0.91351351 H, cols 0.0359477..0.96405229 W of
  the KB-cropped frame), applied **as an invalid mask** (the image keeps those pixels); ``eval_crop=garg`` for
  the Garg crop (rows 0.40810811..0.99189189 H), ``none`` for neither.
MoGe's released KITTI (750x375) was not inspected; these are Marigold's choices.

Sky: no signal (LiDAR has no returns there); those pixels are invalid, never sky.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import corner_k, crop_intrinsics, points_from_depth
from datakit.raw.codecs import read_png_rgb, read_png_u16
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._benchmarks import (
    BenchPixelConvention,
    bench_meta,
    check_k,
    check_same_hw,
    range_mask,
    read_split,
    resolve_split,
)
from datakit.sources.base import POSITIVE, POSITIVE_OR_INF, Check, Discovery, Excluded, SampleRef, Source

# Marigold's crop fractions: (top, bottom, left, right) of the evaluation mask, as fractions of H and W.
EVAL_CROPS = {
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
}


@dataclass
class KittiOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    split: str = ""  # test list: "" = packaged Marigold eigen_test_files_with_gt.txt (697 rows, 652 with GT), or a file in that format
    rgb_dirs: tuple[str, ...] = (".",)  # folders (relative to the root) holding the raw <date>/<drive>_sync tree, tried in order
    depth_dirs: tuple[str, ...] = (".", "train", "val", "data_depth_annotated/train", "data_depth_annotated/val")  # folders holding <drive>_sync/proj_depth, tried in order
    depth_scale: float = 1.0 / 256.0  # metres per uint16 unit (KITTI depth devkit; FIRM)
    min_depth: float = 1e-5  # valid iff min_depth < d < max_depth, metres (Marigold kitti config; FIRM)
    max_depth: float = 80.0  # upper bound, metres (Marigold kitti config; FIRM)
    kb_crop: bool = True  # KB crop as an image crop (bottom rows, centred columns), as Marigold's kitti_bm_crop
    kb_crop_hw: tuple[int, ...] = (352, 1216)  # (height, width) of the KB crop (FIRM)
    eval_crop: Literal["eigen", "garg", "none"] = "eigen"  # evaluation crop applied as an invalid mask on the (KB-cropped) frame (Marigold valid_mask_crop)
    pixel_convention: BenchPixelConvention = "one-based"  # of P_rect: the devkit indexes pixels MATLAB-style (INFERRED from monodepth2's -1)
    check_split_focal: bool = True  # the split's focal column must equal P_rect[0, 0] (catches a wrong calibration folder)
    depth_kind: Literal["z", "ray"] = "z"  # the annotated depth is planar z (FIRM)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "depth_scale": POSITIVE,
        "min_depth": Check(ge=0, below="max_depth"),
        "max_depth": POSITIVE_OR_INF,
        "kb_crop_hw": Check(ge=1, lengths=(2,)),
    }


@functools.lru_cache(maxsize=32)
def read_calib(path: str) -> dict[str, np.ndarray]:
    """``KEY: numbers`` lines of a KITTI calibration file (non-numeric lines such as calib_time are skipped)."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: calibration file not found") from None
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        key, sep, values = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            continue
    if not out:
        raise ValueError(f"{path}: no calibration entries")
    return out


def projection_k(calib_path: Path, camera: str) -> np.ndarray:
    """Left 3x3 of ``P_rect_0X`` for ``image_0X``."""
    key = f"P_rect_{camera[-2:]}"
    calib = read_calib(str(calib_path))
    if key not in calib:
        raise ValueError(f"{calib_path}: no {key} (has {sorted(calib)})")
    p = calib[key]
    if p.size != 12:
        raise ValueError(f"{calib_path}: {key} has {p.size} numbers, expected 12")
    return check_k(calib_path, p.reshape(3, 4)[:, :3].copy())


@register
class KittiSource(Source):
    name = "kitti"
    points_dtype = "float32"  # benchmark ground truth: float16 would lose more than the source's precision
    version = "1"
    description = (
        "KITTI Eigen test split, 652 frames with annotated depth (uint16/256 m), KB crop + Eigen mask"
    )
    layout = """\
raw sequences (under one of rgb_dirs, default the root):
  <date>/<date>_drive_<n>_sync/image_02/data/<frame>.png        rectified RGB
  <date>/calib_cam_to_cam.txt                                   P_rect_02 / P_rect_03
annotated depth (under one of depth_dirs: ., train, val, data_depth_annotated/{train,val}):
  <date>_drive_<n>_sync/proj_depth/groundtruth/image_02/<frame>.png   uint16, value/256 m, 0 = none"""
    sky_rule = "none: LiDAR has no returns in the sky, those pixels are invalid (0)"
    Options = KittiOptions

    def _find(self, dirs: tuple[str, ...], rel: str) -> str:
        """``rel`` under the first folder that has it (the first folder if none does: load then names it)."""
        bases = [d for d in dirs if d] or ["."]
        for d in bases:
            if (self.root / d / rel).exists():
                return (Path(d) / rel).as_posix()
        return (Path(bases[0]) / rel).as_posix()

    def discover(self) -> Discovery:
        self.check_root()
        split = resolve_split(self.options.split, self.name, self.root)
        refs: list[SampleRef] = []
        excluded: list[Excluded] = []
        for n, cols in read_split(split, 2, 3):
            rgb_rel, depth_rel = cols[0], cols[1]
            parts = Path(rgb_rel).parts
            if len(parts) < 5 or parts[-2] != "data" or not parts[-3].startswith("image_0"):
                raise ValueError(f"{split}:{n}: {rgb_rel!r} is not <date>/<drive>/image_0X/data/<frame>.png")
            date, drive, camera, frame = parts[0], parts[1], parts[-3], Path(parts[-1]).stem
            if depth_rel == "None":
                excluded.append(
                    Excluded(rgb_rel, "no annotated depth (Eigen test frame outside the 652 with GT)")
                )
                continue
            rgb = self._find(self.options.rgb_dirs, rgb_rel)
            calib = (Path(rgb).parents[len(parts) - 1] / date / "calib_cam_to_cam.txt").as_posix()
            depth = self._find(self.options.depth_dirs, depth_rel)
            extra: tuple = (("date", date),)
            if len(cols) == 3:
                extra += (("focal", float(cols[2])),)
            refs.append(
                SampleRef(
                    scene=drive,
                    frame=frame,
                    camera=camera,
                    files=(("rgb", rgb), ("depth", depth), ("calib", calib)),
                    hw=tuple(self.options.kb_crop_hw) if self.options.kb_crop else None,  # type: ignore[arg-type]
                    extra=extra,
                )
            )
        refs.sort(key=lambda r: (r.scene, r.camera, r.frame))
        return Discovery(refs, excluded)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        raw = read_png_u16(self.path(ref.file("depth")))
        calib_path = self.path(ref.file("calib"))
        k_file = projection_k(calib_path, ref.camera)
        focal = ref.get("focal")
        if o.check_split_focal and focal is not None and abs(k_file[0, 0] - focal) > 1e-3 * focal:
            raise ValueError(
                f"{calib_path}: P_rect fx {k_file[0, 0]:.4f} differs from the split's focal {focal} for sample "
                f"{ref.id} (wrong calibration folder?)"
            )
        h, w = check_same_hw(ref.id, rgb=image, depth=raw)
        k = corner_k(k_file, o.pixel_convention)
        crop_box = None
        if o.kb_crop:
            if len(o.kb_crop_hw) != 2:
                raise ValueError(f"kb_crop_hw must be (height, width), got {o.kb_crop_hw}")
            ch, cw = (int(v) for v in o.kb_crop_hw)
            top, left = h - ch, int((w - cw) / 2)
            if top < 0 or left < 0:
                raise ValueError(f"sample {ref.id}: {h}x{w} frame is smaller than the KB crop {ch}x{cw}")
            image = np.ascontiguousarray(image[top : top + ch, left : left + cw])
            raw = raw[top : top + ch, left : left + cw]
            k = crop_intrinsics(k, top, left)
            crop_box = [top, left, ch, cw]
            h, w = ch, cw
        depth = raw.astype(np.float64) * o.depth_scale
        valid = (raw > 0) & range_mask(depth, o.min_depth, o.max_depth)
        if o.eval_crop != "none":
            top, bottom, left, right = EVAL_CROPS[o.eval_crop]
            mask = np.zeros((h, w), dtype=bool)
            mask[int(top * h) : int(bottom * h), int(left * w) : int(right * w)] = True
            valid &= mask
        points = points_from_depth(depth, valid, k, o.depth_kind)
        meta = self.meta(
            ref,
            **bench_meta(
                self.name,
                o.min_depth,
                o.max_depth,
                date=ref.get("date"),
                kb_crop=crop_box,  # [top, left, height, width] of the raw frame, or None
                eval_crop=None if o.eval_crop == "none" else o.eval_crop,
                crop_applied_as={"kb": "image crop", "eval": "mask"},
            ),
        )
        sky = np.zeros((h, w), dtype=bool)
        return Sample(image, points, valid, sky, k.astype(np.float32), meta).validate()
