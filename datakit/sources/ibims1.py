"""iBims-1 (TUM, "independent Benchmark images and matched scans"): 100 indoor images with dense laser-scanner
ground truth, designed for depth-boundary evaluation.

Official layout (``ibims1_core_raw.zip``, ``imagelist.txt`` beside it): ``ibims1_core_raw/rgb/<name>.png``
(640x480), ``depth/<name>.png`` (uint16, depth = value * 50 / 65535 m), ``mask_invalid/<name>.png``
(1 = valid GT), ``mask_transp/<name>.png`` (1 = not a transparent object; 0 on windows, glass), ``calib/<name>.txt``
(intrinsics, read as fx, fy, cx, cy or a 3x3 K, whatever the file holds) plus ``mask_{floor,table,wall}``, plane
parameters and ``edges`` for the planarity / DBE metrics, unused here (CORROBORATED: ZoeDepth ``ibims.py`` and
a third-party loader; metrics.md sec. 4). The root may be ``ibims1_core_raw`` or the folder holding it.

Test list: ``imagelist.txt`` (official, one name per line, in the root, in ``ibims1_core_raw/`` or beside it);
``split=`` names another list; without any list, every ``rgb/*.png`` is taken.

Depth: planar z (laser depth rendered into the camera; INFERRED), value * 50 / 65535 m (FIRM). Valid =
mask_invalid AND mask_transp (transparent surfaces carry the depth of what is behind them, so they are not
ground truth for the glass; FIRM, iBims docs) AND 0 < d < 10 m (ZoeDepth ``config.py`` ibims: min_depth_eval 0,
max_depth_eval 10; an option). Pixel convention of ``calib``: unknown, read as **corner** (UNVERIFIED).
Sky: none (indoor). iBims-1 is one of the three boundary-F1 benchmarks: ``meta["bf1"] = True``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import corner_k, points_from_depth
from datakit.raw.codecs import read_png_rgb, read_png_u8, read_png_u16
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._benchmarks import (
    BenchPixelConvention,
    bench_meta,
    check_same_hw,
    range_mask,
    read_k_text,
    resolve_split,
)
from datakit.sources.base import POSITIVE, POSITIVE_OR_INF, Check, Discovery, SampleRef, Source

CORE = "ibims1_core_raw"


@dataclass
class Ibims1Options:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    split: str = ""  # image list: "" = the official imagelist.txt (root, ibims1_core_raw/ or beside it; else every rgb/*.png), or a file of names
    depth_scale: float = 50.0 / 65535.0  # metres per uint16 unit (iBims-1 docs, ZoeDepth; FIRM)
    min_depth: float = 0.0  # valid iff min_depth < d < max_depth, metres (ZoeDepth ibims min_depth_eval; CORROBORATED)
    max_depth: float = 10.0  # upper bound, metres (ZoeDepth ibims max_depth_eval; CORROBORATED)
    use_transparent_mask: bool = True  # fold mask_transp (0 = transparent object) into valid (iBims-1 protocol; FIRM)
    pixel_convention: BenchPixelConvention = "corner"  # of calib/<name>.txt (UNVERIFIED)
    depth_kind: Literal["z", "ray"] = "z"  # laser depth rendered as planar z (INFERRED)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "depth_scale": POSITIVE,
        "min_depth": Check(ge=0, below="max_depth"),
        "max_depth": POSITIVE_OR_INF,
    }


def _binary_mask(path: Path) -> np.ndarray:
    m = read_png_u8(path)
    if m.ndim == 3:
        m = m[..., 0]
    return m > 0


@register
class Ibims1Source(Source):
    name = "ibims1"
    points_dtype = "float32"  # benchmark ground truth: float16 would lose more than the source's precision
    version = "1"
    description = (
        "iBims-1 (100 indoor images, dense laser GT, uint16*50/65535 m) with invalid + transparent masks"
    )
    layout = """\
[ibims1_core_raw/]rgb/<name>.png            RGB 640x480
[ibims1_core_raw/]depth/<name>.png          uint16, value * 50 / 65535 m
[ibims1_core_raw/]mask_invalid/<name>.png   1 = valid
[ibims1_core_raw/]mask_transp/<name>.png    1 = not transparent
[ibims1_core_raw/]calib/<name>.txt          fx, fy, cx, cy (or 3x3 K)
imagelist.txt                               official list of names (root, ibims1_core_raw/ or beside it)"""
    sky_rule = "none (indoor); mask_invalid = 0, transparent objects (mask_transp = 0) and d outside 0..10 m are invalid"
    Options = Ibims1Options

    def _base(self) -> Path:
        return Path(CORE) if (self.root / CORE / "rgb").is_dir() else Path(".")

    def _names(self, base: Path) -> list[str]:
        if self.options.split:
            path: Path | None = resolve_split(self.options.split, self.name, self.root)
        else:
            candidates = [
                self.root / "imagelist.txt",
                self.root / base / "imagelist.txt",
                self.root.parent / "imagelist.txt",
            ]
            path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            rgb = self.root / base / "rgb"
            return sorted(p.stem for p in rgb.glob("*.png")) if rgb.is_dir() else []
        try:
            lines = Path(path).read_text().splitlines()
        except FileNotFoundError:
            raise FileNotFoundError(f"image list {path} not found") from None
        names = []
        for line in lines:
            s = line.strip()
            if s and not s.startswith("#"):
                names.append(Path(s.split()[0]).stem)
        if not names:
            raise ValueError(f"image list {path} has no names")
        return names

    def discover(self) -> Discovery:
        self.check_root()
        base = self._base()
        refs = []
        for name in dict.fromkeys(self._names(base)):
            files = (
                ("rgb", f"rgb/{name}.png"),
                ("depth", f"depth/{name}.png"),
                ("mask_invalid", f"mask_invalid/{name}.png"),
                ("mask_transp", f"mask_transp/{name}.png"),
                ("calib", f"calib/{name}.txt"),
            )
            files = tuple((role, (base / p).as_posix()) for role, p in files)
            refs.append(SampleRef(scene=name.rsplit("_", 1)[0], frame=name, camera="rgb", files=files))
        refs.sort(key=lambda r: r.frame)
        return Discovery(refs)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        raw = read_png_u16(self.path(ref.file("depth")))
        valid_gt = _binary_mask(self.path(ref.file("mask_invalid")))
        opaque = _binary_mask(self.path(ref.file("mask_transp")))
        hw = check_same_hw(ref.id, rgb=image, depth=raw, mask_invalid=valid_gt, mask_transp=opaque)
        k = corner_k(read_k_text(str(self.path(ref.file("calib")))), o.pixel_convention)
        depth = raw.astype(np.float64) * o.depth_scale
        valid = valid_gt & (raw > 0) & range_mask(depth, o.min_depth, o.max_depth)
        counters = {"ibims1_transparent_px": int(np.count_nonzero(valid & ~opaque))}
        if o.use_transparent_mask:
            valid &= opaque
        points = points_from_depth(depth, valid, k, o.depth_kind)
        meta = self.meta(
            ref,
            **bench_meta(
                self.name,
                o.min_depth,
                o.max_depth,
                transparent_masked=bool(o.use_transparent_mask),
                counters=counters,
            ),
        )
        sky = np.zeros(hw, dtype=bool)
        return Sample(image, points, valid, sky, k.astype(np.float32), meta).validate()
