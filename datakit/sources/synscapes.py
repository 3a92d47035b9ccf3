"""Synscapes (7D Labs / Linkoping University): 25 000 physically rendered street scenes, Cityscapes-style.

Official layout (FIRM, synscapes.on.liu.se features page): ``Synscapes/img/{rgb,rgb-2k,depth,class,instance}/<n>.*``
and ``Synscapes/meta/<n>.json``, n = 1 ... 25000 (padding UNVERIFIED: ids are taken from the file names). The native
1440x720 ``img/rgb`` is used (``rgb-2k`` is an up-scaled copy whose depth would not match).

Encoding: float32 OpenEXR, channel **``Z``**, **planar depth in metres** (FIRM). Sky/background has huge values.

Intrinsics: per image ``meta/<n>.json`` -> ``camera.intrinsic.{fx, fy, u0, v0, resx, resy}`` (FIRM). Pixel
convention UNVERIFIED: default **int-centre** (OpenCV-style calibration numbers, which is how the one public
consumer, CUT3R, back-projects them on an integer pixel grid); 0.5 px either way. If ``resx``/``resy`` differ from the
image, K is rescaled to the image.

Sky: ``img/class`` PNG in the Cityscapes **labelId** convention (FIRM), **sky = 23** (CUT3R). The huge background
depth is a second signal: depth above ``far_depth_m`` (1000 m, the threshold of a public loader that "ignores" it)
or +inf. The class map wins; pixels where the two disagree are counted (``sky_sentinel_disagree_px``); far pixels
that are not class-sky are invalid, class-sky pixels are sky whatever their depth. NaN / non-positive -> invalid.
CUT3R's "> 200 m invalid" is available as ``max_depth_m`` (off by default).

Without the class maps (``img/class`` not downloaded): ``sky_source=depth`` takes sky from the far-depth rule alone
(depth > ``far_depth_m`` or +inf), and the class files are neither needed nor read. The rule is safe on Synscapes
because its depth has a wide empty gap: the sky dome lies at ~7,900-8,900 m while scene geometry ends near 250 m,
so any threshold in between (default 1000 m) separates them; frames converted this way are counted
(``frames_sky_from_depth``) and their meta says ``sky_source``.

Depth contract (``DEPTH_SPEC``): float, finite values 0 or 1 mm .. 10^5 m (the dome at ~9 km is well inside),
+inf and NaN allowed; anything else fails the frame naming the file.
Sources: datasets.md sec. 5 (synscapes.on.liu.se ``features.html``; CUT3R/CUT3R ``preprocess_synscapes.py``,
``src/dust3r/datasets/synscapes.py``; a public ``synscape.py`` loader).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import (
    PixelConvention,
    intrinsics_matrix,
    points_from_depth,
    resize_intrinsics,
    to_corner_intrinsics,
)
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_exr_channel, read_json, read_png_rgb, read_png_u8
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._common_ii import check_hw, list_files, natural_key, rel
from datakit.sources.base import NON_NEGATIVE, POSITIVE_OR_INF, Discovery, SampleRef, Source

DEPTH_SPEC = ArraySpec(
    "Synscapes depth",
    kinds="f",
    finite_range=(1e-3, 1e5),
    nan_ok=True,
    posinf_ok=True,
    doc="float32 EXR channel Z, planar metres, sky dome ~7,900-8,900 m",
)


@dataclass
class SynscapesOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    depth_channel: str = "Z"  # EXR channel of the planar depth in metres (FIRM)
    pixel_convention: PixelConvention = "int-centre"  # of meta camera.intrinsic u0, v0 (UNVERIFIED; CUT3R uses an integer pixel grid)
    sky_label_id: int = 23  # Cityscapes labelId of sky in img/class (FIRM convention; CUT3R default)
    far_depth_m: float | None = 1000.0  # background depth sentinel for the cross-check: above it (or inf) = "far"; non-sky far -> invalid. None = no sentinel
    max_depth_m: float | None = None  # optional cap: depth beyond it -> invalid (CUT3R uses 200); None = no cap
    sky_source: Literal["class", "depth"] = "class"  # class: labelId map (cross-checked with far depth); depth: far_depth_m rule alone, no class maps needed
    # fmt: on

    def validate(self) -> None:
        """Called by the option validation: the depth-only sky rule needs its threshold."""
        if self.sky_source == "depth" and self.far_depth_m is None:
            raise ValueError("option sky_source=depth needs far_depth_m (the far-depth rule), got None")

    checks = {  # allowed values (datakit.sources.base.Check)
        "sky_label_id": NON_NEGATIVE,
        "far_depth_m": POSITIVE_OR_INF,
        "max_depth_m": POSITIVE_OR_INF,
    }


@register
class SynscapesSource(Source):
    name = "synscapes"
    version = "1"
    description = (
        "Synscapes: 25k rendered street scenes, float32 EXR planar depth (channel Z), per-image JSON camera"
    )
    layout = """\
<root>[/Synscapes]/img/rgb/<n>.png
  img/depth/<n>.exr    float32 EXR, channel Z, metres, planar
  img/class/<n>.png    uint8 Cityscapes labelIds
  meta/<n>.json        camera.intrinsic.{fx, fy, u0, v0, resx, resy}"""
    sky_rule = "class labelId 23; depth > 1000 m cross-checked (non-sky far -> invalid); sky_source=depth: far depth alone"
    Options = SynscapesOptions

    def _base(self) -> Path:
        if not (self.root / "img").is_dir() and (self.root / "Synscapes" / "img").is_dir():
            return self.root / "Synscapes"
        return self.root

    def discover(self) -> Discovery:
        self.check_root()
        base = self._base()
        refs: list[SampleRef] = []
        for name in list_files(base / "img" / "rgb"):
            if not name.lower().endswith(".png"):
                continue
            n = name[: -len(".png")]
            files = (
                ("rgb", rel(self.root, base / "img" / "rgb" / name)),
                ("depth", rel(self.root, base / "img" / "depth" / f"{n}.exr")),
                ("class", rel(self.root, base / "img" / "class" / f"{n}.png")),
                ("meta", rel(self.root, base / "meta" / f"{n}.json")),
            )
            refs.append(SampleRef(scene="synscapes", frame=n, camera="cam0", files=files))
        refs.sort(key=lambda r: natural_key(r.frame))
        return Discovery(refs)

    def _intrinsics(self, ref: SampleRef, hw: tuple[int, int]) -> np.ndarray:
        path = self.path(ref.file("meta"))
        meta = read_json(path)
        try:
            intr = meta["camera"]["intrinsic"]
            k = intrinsics_matrix(float(intr["fx"]), float(intr["fy"]), float(intr["u0"]), float(intr["v0"]))
            res = (int(intr["resy"]), int(intr["resx"])) if "resx" in intr and "resy" in intr else hw
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: expected camera.intrinsic.{{fx, fy, u0, v0}} ({e!r})") from None
        k = to_corner_intrinsics(k, self.options.pixel_convention)
        if res != hw:
            k = resize_intrinsics(k, res, hw)
        return k.astype(np.float32)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        depth_path = self.path(ref.file("depth"))
        depth = DEPTH_SPEC.check(depth_path, read_exr_channel(depth_path, o.depth_channel)).astype(np.float64)
        with np.errstate(invalid="ignore"):
            far = np.isposinf(depth) | (depth > o.far_depth_m if o.far_depth_m is not None else False)
        counters = {}
        if o.sky_source == "depth":
            hw = check_hw(ref, self.root, rgb=image, depth=depth)
            sky = far
            counters["frames_sky_from_depth"] = 1
        else:
            labels = read_png_u8(self.path(ref.file("class")))
            if labels.ndim == 3:
                labels = labels[..., 0]
            hw = check_hw(ref, self.root, rgb=image, depth=depth, **{"class": labels})
            sky = labels == o.sky_label_id
            if o.far_depth_m is not None:
                counters["sky_sentinel_disagree_px"] = int(np.count_nonzero(sky ^ far))
        k = self._intrinsics(ref, hw)
        with np.errstate(invalid="ignore"):
            valid = (depth > 0) & np.isfinite(depth) & ~far & ~sky  # depth > 0 is False for NaN
            if o.max_depth_m is not None:
                valid &= depth <= o.max_depth_m
        points = points_from_depth(depth, valid, k, "z")
        meta = self.meta(ref, counters=counters, sky_source=o.sky_source)
        return Sample(image, points, valid, sky, k, meta).validate()
