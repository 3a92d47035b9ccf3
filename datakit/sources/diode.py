"""DIODE validation set (771 images: 325 indoors + 446 outdoor), evaluation benchmark.

Official layout (``val.tar.gz``): ``val/{indoors,outdoor}/scene_XXXXX/scan_XXXXX/<stem>.png`` (RGB 1024x768),
``<stem>_depth.npy`` (float32 (H, W, 1), metres) and ``<stem>_depth_mask.npy`` (1 = valid sensor return)
(FIRM, diode-devkit README). The root may be the folder holding ``val/`` or ``val/`` itself.

Test list: the packaged copy of Marigold's ``diode_val_all_filename_list.txt`` (771 rows ``rgb depth mask``,
relative to ``val/``); ``subset=indoors|outdoor`` keeps one domain.

Depth: laser (FARO) depth in metres, read as **planar z** (INFERRED: every loader seen, Marigold and ZoeDepth,
treats it as z; an option). 0 where there is no return (sky, glass, out of range). Valid = depth_mask AND
0.6 < d < 350 m (Marigold ``config/dataset_depth/data_diode_all.yaml``; FIRM for Marigold's protocol).

Intrinsics: one camera for the whole release, fx 886.81, fy 927.06, cx 512, cy 384 px (CORROBORATED: the
diode-devkit ``intrinsics.txt`` as quoted by two independent third-party loaders; metrics.md remembered fx = fy,
which the devkit numbers contradict). cx, cy = W/2, H/2 exactly, i.e. a centred camera in the **corner**
convention (INFERRED; an option).

Sky: no separate signal (no-return pixels mix sky, glass and range limits), so sky is never set; those pixels
are invalid.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_npy, read_png_rgb
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._benchmarks import (
    BenchPixelConvention,
    bench_meta,
    check_same_hw,
    range_mask,
    read_split,
    resolve_split,
)
from datakit.sources.base import FINITE, POSITIVE, POSITIVE_OR_INF, Check, Discovery, SampleRef, Source

DOMAINS = ("indoors", "outdoor")


DEPTH_SPEC = ArraySpec(  # the devkit's encoding, checked after every decode (datakit.raw.arrayspec)
    "DIODE depth",
    kinds="f",
    ndim=(2, 3),
    channels=(1,),
    finite_range=(1e-3, 1e4),
    nan_ok=True,
    doc="float32 metres (H, W, 1), 0 = no laser return, at most ~350 m",
)


@dataclass
class DiodeOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    split: str = ""  # test list: "" = packaged Marigold diode_val_all_filename_list.txt (771 rows), or a file in that format
    subset: Literal["all", "indoors", "outdoor"] = "all"  # keep one domain (Marigold also evaluates indoor/outdoor alone)
    min_depth: float = 0.6  # valid iff min_depth < d < max_depth, metres (Marigold DIODE config; FIRM)
    max_depth: float = 350.0  # upper bound, metres (Marigold DIODE config; FIRM)
    fx: float = 886.81  # focal x, px (diode-devkit intrinsics.txt via third-party loaders; CORROBORATED)
    fy: float = 927.06  # focal y, px (same source; fx != fy; CORROBORATED)
    cx: float = 512.0  # principal point x, px (= W/2; CORROBORATED)
    cy: float = 384.0  # principal point y, px (= H/2; CORROBORATED)
    pixel_convention: BenchPixelConvention = "corner"  # cx = W/2 exactly: a centred corner-convention camera (INFERRED)
    depth_kind: Literal["z", "ray"] = "z"  # loaders treat the laser depth as planar z (INFERRED)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "min_depth": Check(ge=0, below="max_depth"),
        "max_depth": POSITIVE_OR_INF,
        "fx": POSITIVE,
        "fy": POSITIVE,
        "cx": FINITE,
        "cy": FINITE,
    }


@register
class DiodeSource(Source):
    name = "diode"
    points_dtype = "float32"  # benchmark ground truth: float16 would lose more than the source's precision
    version = "1"
    description = (
        "DIODE val (325 indoor + 446 outdoor, 1024x768): laser depth .npy + validity mask, 0.6..350 m"
    )
    layout = """\
[val/]{indoors,outdoor}/scene_XXXXX/scan_XXXXX/<stem>.png              RGB
[val/]{indoors,outdoor}/scene_XXXXX/scan_XXXXX/<stem>_depth.npy        float32 (H, W, 1) metres
[val/]{indoors,outdoor}/scene_XXXXX/scan_XXXXX/<stem>_depth_mask.npy   1 = valid return"""
    sky_rule = "none: no-return pixels (sky, glass, far) are only invalid"
    Options = DiodeOptions

    def _prefix(self) -> str:
        if any((self.root / d).is_dir() for d in DOMAINS):
            return ""
        return "val/" if (self.root / "val").is_dir() else ""

    def discover(self) -> Discovery:
        self.check_root()
        split = resolve_split(self.options.split, self.name, self.root)
        prefix = self._prefix()
        refs: list[SampleRef] = []
        for n, cols in read_split(split, 3, 3):
            parts = Path(cols[0]).parts
            if len(parts) != 4 or parts[0] not in DOMAINS:
                raise ValueError(f"{split}:{n}: {cols[0]!r} is not <domain>/scene_X/scan_X/<stem>.png")
            domain, scene, scan = parts[0], parts[1], parts[2]
            if self.options.subset != "all" and domain != self.options.subset:
                continue
            files = tuple((role, prefix + p) for role, p in zip(("rgb", "depth", "mask"), cols, strict=True))
            refs.append(
                SampleRef(
                    scene=scene,
                    frame=Path(parts[3]).stem,
                    camera="rgb",
                    files=files,
                    extra=(("domain", domain), ("scan", scan)),
                )
            )
        refs.sort(key=lambda r: (r.get("domain"), r.scene, r.frame))
        return Discovery(refs)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        depth_path, mask_path = self.path(ref.file("depth")), self.path(ref.file("mask"))
        depth = np.asarray(DEPTH_SPEC.check(depth_path, read_npy(depth_path)), dtype=np.float64)
        if depth.ndim == 3 and depth.shape[2] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2:
            raise ValueError(f"{depth_path}: depth has shape {depth.shape}, expected (H, W, 1) or (H, W)")
        mask = np.asarray(read_npy(mask_path))
        if mask.ndim == 3 and mask.shape[2] == 1:
            mask = mask[..., 0]
        hw = check_same_hw(ref.id, rgb=image, depth=depth, mask=mask)
        valid = (mask != 0) & range_mask(depth, o.min_depth, o.max_depth)
        k = corner_k(intrinsics_matrix(o.fx, o.fy, o.cx, o.cy), o.pixel_convention)
        points = points_from_depth(depth, valid, k, o.depth_kind)
        meta = self.meta(
            ref,
            **bench_meta(self.name, o.min_depth, o.max_depth, domain=ref.get("domain"), scan=ref.get("scan")),
        )
        sky = np.zeros(hw, dtype=bool)
        return Sample(image, points, valid, sky, k.astype(np.float32), meta).validate()
