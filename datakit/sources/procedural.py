"""procedural: the built-in default dataset, rendered by ``datakit synth`` (the ``datakit.synth`` package).

Why a converter for our own renders: the demo then goes raw files -> convert -> shards -> stream exactly like a
downloaded dataset, and the layout is simple enough to write by hand for other synthetic data.

Layout and encoding (FIRM: we write them): ``datakit.synth.layout.RAW_LAYOUT`` is the one description (also
each tree's README.txt and ``datakit sources procedural``); the file names and ``DEPTH_SCALE`` come from that
module too. What this reader adds: ``<src>`` may also be the ``scenes/`` folder itself; every scene is one
frame of one camera (frame ``"0"``, camera ``"cam0"``); ``intrinsics.json`` may also say ``"int-centre"``
(converted to corner).

Sky rule: the mask (``sky.png`` > 0) is sky; ``valid = depth > 0 & ~sky``. Depth 0 is the sentinel the writer
puts on sky: a sky pixel with depth > 0 or a non-sky pixel with depth 0 is counted in
``meta["counters"]["sky_sentinel_disagree_px"]`` (0 for files the renderer wrote).

Options (all FIRM, they exist for hand-made trees and for tests): ``depth_scale`` (metres per depth unit) and
``depth_kind`` (``"z"``; ``"ray"`` would read the values as distances to the optical centre).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datakit.geometry import DepthKind, backproject, intrinsics_matrix, to_corner_intrinsics
from datakit.raw.codecs import CodecError, read_json, read_png_rgb, read_png_u8, read_png_u16
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources.base import POSITIVE, Discovery, SampleRef, Source
from datakit.synth.layout import DEPTH_SCALE, META_FILE, RAW_LAYOUT, SCENE_FILES, SCENES_DIR

FILES = SCENE_FILES  # (role, file name) of each scene file, as the writer names them


@dataclass
class ProceduralOptions:
    # fmt: off
    depth_scale: float = DEPTH_SCALE  # metres per unit of depth.png: millimetres (FIRM: the writer's)
    depth_kind: DepthKind = "z"  # depth.png holds planar z (FIRM: RAW_LAYOUT); "ray" = distance to the optical centre
    # fmt: on
    checks = {"depth_scale": POSITIVE}  # allowed values (datakit.sources.base.Check)


def read_intrinsics(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """Corner-convention K (float64) and (height, width) from an ``intrinsics.json``; errors name the file."""
    data = read_json(path)
    try:
        fx, fy, cx, cy = (float(data[k]) for k in ("fx", "fy", "cx", "cy"))
        hw = (int(data["height"]), int(data["width"]))
        convention = str(data.get("convention", "corner"))
    except (KeyError, TypeError, ValueError) as e:
        raise CodecError(path, f"needs numeric fx, fy, cx, cy, width, height ({e!r})") from None
    if convention not in ("corner", "int-centre"):
        raise CodecError(path, f"unknown pixel convention {convention!r}; expected 'corner' or 'int-centre'")
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0 or min(hw) <= 0:
        raise CodecError(path, f"bad intrinsics fx={fx} fy={fy} cx={cx} cy={cy} size={hw}")
    return to_corner_intrinsics(intrinsics_matrix(fx, fy, cx, cy), convention), hw  # type: ignore[arg-type]


@register
class ProceduralSource(Source):
    name = "procedural"
    version = "1"
    description = "Built-in procedural indoor/outdoor renders (datakit synth): exact planar z in mm, sky mask, pinhole K"
    layout = (
        RAW_LAYOUT
        + "\nAlso accepted as <src>: the scenes/ folder itself. Written by `datakit synth --out <src>`."
    )
    sky_rule = "sky.png > 0 is sky (depth is 0 there); valid = depth > 0 and not sky"
    Options = ProceduralOptions

    def scenes_root(self) -> Path:
        return self.root / SCENES_DIR if (self.root / SCENES_DIR).is_dir() else self.root

    def discover(self) -> Discovery:
        self.check_root()
        base = self.scenes_root()
        prefix = "" if base == self.root else f"{SCENES_DIR}/"
        names = sorted(
            e.name
            for e in os.scandir(base)
            if e.is_dir() and not e.name.startswith(".") and _is_scene(Path(e.path))
        )
        refs = []
        for name in names:
            hw: tuple[int, int] | None
            try:  # the size is cheap to know here; a broken file is load()'s to report
                hw = read_intrinsics(base / name / "intrinsics.json")[1]
            except (CodecError, OSError):
                hw = None
            refs.append(
                SampleRef(
                    scene=name,
                    frame="0",
                    camera="cam0",
                    files=tuple((role, f"{prefix}{name}/{fname}") for role, fname in FILES),
                    hw=hw,
                )
            )
        return Discovery(refs=refs)

    def load(self, ref: SampleRef) -> Sample:
        opts = self.options
        paths = {role: self.path(ref.file(role)) for role, _ in FILES}
        k, hw = read_intrinsics(paths["intrinsics"])
        image = read_png_rgb(paths["rgb"])
        depth = read_png_u16(paths["depth"])
        sky_raw = read_png_u8(paths["sky"])
        if sky_raw.ndim != 2:
            raise CodecError(paths["sky"], f"expected a single-channel mask, got shape {sky_raw.shape}")
        for role, arr in (("rgb", image), ("depth", depth), ("sky", sky_raw)):
            if arr.shape[:2] != hw:
                raise CodecError(
                    paths[role], f"size {arr.shape[:2]} differs from intrinsics.json {hw} (H, W)"
                )
        sky = sky_raw > 0
        valid = (depth > 0) & ~sky
        disagree = int(np.sum(sky & (depth > 0)) + np.sum(~sky & (depth == 0)))
        z = depth.astype(np.float64) * opts.depth_scale
        points = backproject(z, k, opts.depth_kind, "corner")
        extra: dict[str, Any] = {
            "depth_scale": opts.depth_scale,
            "counters": {"sky_sentinel_disagree_px": disagree},
        }
        meta_path = self.path(ref.file("rgb")).parent / META_FILE
        if meta_path.is_file():
            info = read_json(meta_path)
            for key in ("kind", "fov_x_deg", "pitch_deg", "roll_deg", "split", "index"):
                if isinstance(info, dict) and key in info:
                    extra[key] = info[key]
        return Sample(
            image=image,
            points=points,
            valid=valid,
            sky=sky,
            intrinsics=k.astype(np.float32),
            meta=self.meta(ref, **extra),
        ).validate()


def _is_scene(d: Path) -> bool:
    """A scene folder has at least one of the layout's files (a folder missing some is load()'s to report)."""
    return any((d / fname).exists() for _, fname in FILES)
