"""Booster (Ramirez et al., CVPR 2022): high-resolution stereo of indoor scenes full of specular and transparent
surfaces, with dense GT disparity; its training scenes as a sharp-boundary monocular depth benchmark.

Official layout (``booster_gt.zip``): ``train/balanced/<scene>/camera_00/im*.png`` (the left camera, several
illuminations of one viewpoint, ~4112x3008), ``disp_00.npy`` (float32 GT disparity of camera_00 in pixels,
0 = none), ``mask_00.png`` (valid GT), ``mask_cat.png`` (material class; unused), ``calib_00-02.xml`` (OpenCV
FileStorage: ``proj_matL`` / ``mtxL`` and ``baselineLR`` in millimetres) (CORROBORATED: the Booster / Depth4ToM
loaders read ``proj_matL[:3, :3]`` and ``baselineLR * 0.001``; metrics.md sec. 4). ``train/unbalanced`` (different
left/right resolutions) is not used by default. The root may be the folder holding ``train/``, ``train/`` itself or
``train/balanced``.

Samples: one per scene by default (``images=first``: the first ``camera_00`` image in name order; metrics.md's
38-image count matches one view per training scene, UNVERIFIED), ``images=all`` for every illumination.

Depth: z = fx * baseline / disparity (rectified stereo: planar z, FIRM), fx from the same matrix as K. Valid =
disparity > 0 AND mask_00 != 0 AND 1e-3 < z < 10 m (the range third-party loaders add). K = ``proj_matL[:3, :3]``
(the rectified camera; ``mtxL`` if absent), OpenCV calibration, read as **int-centre** (OpenCV's corner
detections put pixel centres at integers; UNVERIFIED; an option). Sky: none (indoor).
Booster is one of the three boundary-F1 benchmarks: ``meta["bf1"] = True``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from datakit.geometry import corner_k, points_from_depth
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_npy, read_png_rgb, read_png_u8
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._benchmarks import (
    BenchPixelConvention,
    bench_meta,
    check_k,
    check_same_hw,
    range_mask,
    rel,
)
from datakit.sources.base import POSITIVE, POSITIVE_OR_INF, Check, Discovery, SampleRef, Source

CALIB = "calib_00-02.xml"


DISP_SPEC = ArraySpec(  # the dataset's encoding, checked after every decode (datakit.raw.arrayspec)
    "Booster disparity",
    kinds="f",
    ndim=(2, 3),
    channels=(1,),
    finite_range=(0.0, 1e5),
    nan_ok=True,
    doc="float32 disparity in pixels of the ~4112-px-wide image, 0 = no ground truth",
)


@dataclass
class BoosterOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    subset: str = "balanced"  # train/<subset> to read: balanced = same-resolution stereo with GT (FIRM)
    scenes: tuple[str, ...] = ()  # restrict to these scene folders; empty = all
    images: Literal["first", "all"] = "first"  # camera_00 images per scene: the first by name (one sample per scene, UNVERIFIED protocol) or all illuminations
    k_key: str = "proj_matL"  # calib_00-02.xml node giving camera_00's K (its left 3x3); mtxL is the fallback (CORROBORATED)
    baseline_scale: float = 0.001  # metres per baselineLR unit: millimetres (Depth4ToM factor_baseline; CORROBORATED)
    min_depth: float = 1e-3  # valid iff min_depth < z < max_depth, metres (third-party loaders; CORROBORATED)
    max_depth: float = 10.0  # upper bound, metres (third-party loaders; CORROBORATED)
    use_mask: bool = True  # fold mask_00.png (0 = no GT) into valid (FIRM)
    pixel_convention: BenchPixelConvention = "int-centre"  # of the OpenCV calibration (UNVERIFIED)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "baseline_scale": POSITIVE,
        "min_depth": Check(ge=0, below="max_depth"),
        "max_depth": POSITIVE_OR_INF,
    }


@functools.lru_cache(maxsize=64)
def read_calib_xml(path: str, k_key: str) -> tuple[np.ndarray, float, str]:
    """(3x3 K, baselineLR as stored, node used) from an OpenCV FileStorage calibration."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except Exception as e:  # noqa: BLE001 - OpenCV raises cv2.error or SystemError on malformed XML
        detail = getattr(e, "msg", None) or str(e)
        raise ValueError(f"{path}: not a readable OpenCV FileStorage XML ({detail.strip()[:200]})") from None
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: cannot open as OpenCV FileStorage")
        mat, used = None, None
        for key in dict.fromkeys((k_key, "mtxL")):
            node = fs.getNode(key)
            if not node.empty() and node.isMap():
                mat, used = node.mat(), key
                break
        if mat is None:
            raise ValueError(f"{path}: neither {k_key} nor mtxL present")
        mat = np.asarray(mat, dtype=np.float64)
        if mat.shape not in ((3, 3), (3, 4)):
            raise ValueError(f"{path}: {used} has shape {mat.shape}, expected 3x3 or 3x4")
        base = fs.getNode("baselineLR")
        if base.empty():
            raise ValueError(f"{path}: no baselineLR")
        baseline = float(base.real())
    finally:
        fs.release()
    if not baseline > 0:
        raise ValueError(f"{path}: baselineLR {baseline} is not positive")
    return check_k(p, mat[:, :3].copy()), baseline, str(used)


@register
class BoosterSource(Source):
    name = "booster"
    points_dtype = "float32"  # benchmark ground truth: float16 would lose more than the source's precision
    version = "1"
    description = (
        "Booster train/balanced (non-Lambertian indoor stereo, ~4112x3008): GT disparity -> depth, mask_00"
    )
    layout = """\
[train/[balanced/]]<scene>/camera_00/im*.png     left images (several illuminations)
[train/[balanced/]]<scene>/disp_00.npy           float32 GT disparity of camera_00, px (0 = none)
[train/[balanced/]]<scene>/mask_00.png           valid GT (0 = none)
[train/[balanced/]]<scene>/calib_00-02.xml       OpenCV XML: proj_matL (or mtxL), baselineLR (mm)"""
    sky_rule = "none (indoor); disparity 0, mask_00 = 0 and z outside 1e-3..10 m are invalid"
    Options = BoosterOptions

    def _scenes_dir(self) -> Path:
        for cand in (self.root / "train" / self.options.subset, self.root / self.options.subset, self.root):
            if cand.is_dir() and any((d / "camera_00").is_dir() for d in cand.iterdir() if d.is_dir()):
                return cand
        return self.root / "train" / self.options.subset

    def discover(self) -> Discovery:
        self.check_root()
        base = self._scenes_dir()
        refs: list[SampleRef] = []
        if not base.is_dir():
            return Discovery(refs)
        for scene_dir in sorted(d for d in base.iterdir() if (d / "camera_00").is_dir()):
            if self.options.scenes and scene_dir.name not in self.options.scenes:
                continue
            images = sorted(
                p for p in (scene_dir / "camera_00").iterdir() if p.suffix.lower() in (".png", ".jpg")
            )
            if self.options.images == "first":
                images = images[:1]
            for img in images:
                refs.append(
                    SampleRef(
                        scene=scene_dir.name,
                        frame=img.stem,
                        camera="camera_00",
                        files=(
                            ("rgb", rel(self.root, img)),
                            ("disparity", rel(self.root, scene_dir / "disp_00.npy")),
                            ("mask", rel(self.root, scene_dir / "mask_00.png")),
                            ("calib", rel(self.root, scene_dir / CALIB)),
                        ),
                    )
                )
        refs.sort(key=lambda r: (r.scene, r.frame))
        return Discovery(refs)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        disp_path = self.path(ref.file("disparity"))
        disp = np.asarray(DISP_SPEC.check(disp_path, read_npy(disp_path)), dtype=np.float64)
        if disp.ndim == 3 and disp.shape[2] == 1:
            disp = disp[..., 0]
        if disp.ndim != 2:
            raise ValueError(f"{disp_path}: disparity has shape {disp.shape}, expected (H, W)")
        k_file, baseline, k_node = read_calib_xml(str(self.path(ref.file("calib"))), o.k_key)
        arrays = {"rgb": image, "disparity": disp}
        mask = None
        if o.use_mask:
            mask = read_png_u8(self.path(ref.file("mask")))
            mask = (mask[..., 0] if mask.ndim == 3 else mask) != 0
            arrays["mask"] = mask
        hw = check_same_hw(ref.id, **arrays)
        ok = np.isfinite(disp) & (disp > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(ok, k_file[0, 0] * baseline * o.baseline_scale / np.where(ok, disp, 1.0), 0.0)
        valid = ok & range_mask(depth, o.min_depth, o.max_depth)
        if mask is not None:
            valid &= mask
        k = corner_k(k_file, o.pixel_convention)
        points = points_from_depth(depth, valid, k, "z")
        meta = self.meta(
            ref,
            **bench_meta(
                self.name,
                o.min_depth,
                o.max_depth,
                baseline_m=baseline * o.baseline_scale,
                k_source=k_node,
            ),
        )
        sky = np.zeros(hw, dtype=bool)
        return Sample(image, points, valid, sky, k.astype(np.float32), meta).validate()
