"""HAMMER (TUM CAMP, "Highly Accurate Multi-Modal dataset"): table-top scenes with diffuse, reflective and
transparent objects; the test split as a sharp-boundary depth benchmark.

Official layout (``_dataset_processed.zip``): one folder per sequence ``sceneX_trajY[_naked]_Z`` (optionally under
``train/`` / ``test/`` / ``_dataset_processed/``), each with one folder per sensor; the RGB camera is the
polarization camera: ``<seq>/polarization/rgb/XXXXXX.png`` (uint8 RGB), ``<seq>/polarization/_gt/XXXXXX.png``
(rendered ground-truth depth from object CAD models and the scanned background, aligned to that camera, uint16
**millimetres**, 0 = no geometry) and ``<seq>/polarization/intrinsics.txt`` (3x3 K, one camera per sequence)
(CORROBORATED: Junggy/HAMMER-dataset README and two third-party loaders; metrics.md sec. 4).

Test split: scenes 12-14 (README: scenes 2-11 train, 12-14 test), all frames of their sequences, including the
object-free ``_naked`` ones (``include_naked``). metrics.md's 775 test images are not confirmed by a primary
source; ``frame_stride`` and ``include_naked`` are the knobs if a protocol subsamples (UNVERIFIED).

Depth: planar z (rendered depth; INFERRED), mm -> m; valid = 1e-3 < d (third-party loaders), no upper bound.
Pixel convention of ``intrinsics.txt``: unknown, read as **corner** (UNVERIFIED; an option). Sky: none (indoor).
HAMMER is one of the three benchmarks with boundary F1 (dense rendered GT): ``meta["bf1"] = True``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.codecs import read_png_rgb, read_png_u16
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._benchmarks import (
    BenchPixelConvention,
    bench_meta,
    check_same_hw,
    range_mask,
    read_k_text,
    rel,
)
from datakit.sources.base import (
    COUNT,
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_OR_INF,
    Check,
    Discovery,
    SampleRef,
    Source,
)

SEQUENCE = re.compile(r"^scene(\d+)_traj\d+(_naked)?_\d+$")


@dataclass
class HammerOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    test_scenes: tuple[int, ...] = (12, 13, 14)  # scene numbers of the official test split (README: 2-11 train, 12-14 test; CORROBORATED)
    include_naked: bool = True  # also the object-free *_naked_* sequences of those scenes (UNVERIFIED which the 775-image protocol uses)
    frame_stride: int = 1  # keep every n-th frame of each sequence (1 = all; UNVERIFIED protocol)
    modality: str = "polarization"  # sensor folder giving rgb/ + _gt/ + intrinsics.txt: the RGB (polarization) camera (CORROBORATED)
    depth_scale: float = 0.001  # metres per _gt PNG unit: millimetres (third-party loaders divide by 1000; CORROBORATED)
    min_depth: float = 1e-3  # valid iff min_depth < d < max_depth, metres (third-party loader: < 1e-3 m invalid)
    max_depth: float = math.inf  # upper bound, metres (none)
    intrinsics: tuple[float, ...] = ()  # fx, fy, cx, cy overriding intrinsics.txt (e.g. 706.76, 707.51, 545.63, 389.93 hard-coded by a third-party loader); empty = read the file
    pixel_convention: BenchPixelConvention = "corner"  # of intrinsics.txt (UNVERIFIED)
    depth_kind: Literal["z", "ray"] = "z"  # rendered depth is planar z (INFERRED)
    search_depth: int = 3  # how many folder levels under the root to look for sequence folders
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "test_scenes": NON_NEGATIVE,
        "frame_stride": COUNT,
        "depth_scale": POSITIVE,
        "min_depth": Check(ge=0, below="max_depth"),
        "max_depth": POSITIVE_OR_INF,
        "intrinsics": Check(gt=0, lengths=(0, 4)),
        "search_depth": NON_NEGATIVE,
    }


@register
class HammerSource(Source):
    name = "hammer"
    points_dtype = "float32"  # benchmark ground truth: float16 would lose more than the source's precision
    version = "1"
    description = (
        "HAMMER test scenes 12-14: polarization-camera RGB + rendered GT depth (uint16 mm), sharp boundaries"
    )
    layout = """\
[test/ | _dataset_processed/test/ | ...]sceneX_trajY[_naked]_Z/   (sequence folders, up to search_depth levels down)
  polarization/rgb/XXXXXX.png        uint8 RGB
  polarization/_gt/XXXXXX.png        rendered GT depth, uint16 mm, 0 = none
  polarization/intrinsics.txt        3x3 K"""
    sky_rule = "none (indoor table-top); pixels without rendered geometry (0) are invalid"
    Options = HammerOptions

    def _sequences(self) -> list[Path]:
        found: dict[str, Path] = {}
        frontier = [self.root]
        for _ in range(max(1, self.options.search_depth)):
            nxt: list[Path] = []
            for d in frontier:
                for child in sorted(p for p in d.iterdir() if p.is_dir()):
                    if SEQUENCE.match(child.name):
                        found.setdefault(child.name, child)  # the shallowest copy wins
                    else:
                        nxt.append(child)
            frontier = nxt
        return [found[k] for k in sorted(found)]

    def discover(self) -> Discovery:
        self.check_root()
        o = self.options
        if o.frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1, got {o.frame_stride}")
        refs: list[SampleRef] = []
        for seq in self._sequences():
            m = SEQUENCE.match(seq.name)
            assert m is not None
            scene_no, naked = int(m.group(1)), m.group(2) is not None
            if scene_no not in o.test_scenes or (naked and not o.include_naked):
                continue
            cam = seq / o.modality
            rgb_dir = cam / "rgb"
            if not rgb_dir.is_dir():
                continue
            names = sorted(p.name for p in rgb_dir.iterdir() if p.suffix.lower() == ".png")
            for name in names[:: o.frame_stride]:
                refs.append(
                    SampleRef(
                        scene=seq.name,
                        frame=Path(name).stem,
                        camera=o.modality,
                        files=(
                            ("rgb", rel(self.root, rgb_dir / name)),
                            ("depth", rel(self.root, cam / "_gt" / name)),
                            ("intrinsics", rel(self.root, cam / "intrinsics.txt")),
                        ),
                        extra=(("hammer_scene", scene_no), ("naked", naked)),
                    )
                )
        refs.sort(key=lambda r: (r.scene, r.frame))
        return Discovery(refs)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        raw = read_png_u16(self.path(ref.file("depth")))
        if o.intrinsics:
            if len(o.intrinsics) != 4:
                raise ValueError(f"option intrinsics must be fx, fy, cx, cy; got {o.intrinsics}")
            k_file = intrinsics_matrix(*o.intrinsics)
        else:
            k_file = read_k_text(str(self.path(ref.file("intrinsics"))))
        hw = check_same_hw(ref.id, rgb=image, depth=raw)
        k = corner_k(k_file, o.pixel_convention)
        depth = raw.astype(np.float64) * o.depth_scale
        valid = (raw > 0) & range_mask(depth, o.min_depth, o.max_depth)
        points = points_from_depth(depth, valid, k, o.depth_kind)
        meta = self.meta(
            ref,
            **bench_meta(
                self.name,
                o.min_depth,
                o.max_depth,
                hammer_scene=int(ref.get("hammer_scene")),
                naked=bool(ref.get("naked")),
            ),
        )
        sky = np.zeros(hw, dtype=bool)
        return Sample(image, points, valid, sky, k.astype(np.float32), meta).validate()
