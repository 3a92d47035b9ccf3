"""OmniWorld-Game (InternRobotics/OmniWorld): game-engine video clips with depth and per-clip cameras, 1280x720.

Official layout (FIRM, yangzhou24/OmniWorld README; HF ``InternRobotics/OmniWorld``): the tars of a scene extract into
``<scene_id>/`` (12 hex digits) with ``color/%06d.png``, ``depth/%06d.png``, ``camera/split_<k>.json`` and
``split_info.json`` = ``{"split": [[global frame ids of split 0], [ids of split 1], ...]}``. Scenes are found as any
folder holding ``split_info.json`` (the root itself, ``<root>/<scene_id>`` or one level deeper, e.g.
``<root>/OmniWorld-Game/<scene_id>``).

Encoding (FIRM, official ``scripts/utils.py`` ``load_depth``): uint16 PNG, non-linear. With n = raw / 65535:
z = n / (far - n (far - near)) / 0.004, near = 1, far = 1000, i.e. z = n / (1000 - 999 n) / 0.004 (inverse
n = 4 z / (1 + 3.996 z)). **Planar z** (official unprojection multiplies K^-1 (u + 0.5, v + 0.5, 1) by the depth).
Valid iff n >= 0.0015 (closer is "too near") and raw <= 65500; raw > 65500 is **sky / too far** (the only sky
signal: no sky class). Precision collapses at range (raw 65437 -> 100.1 m, 65498 -> 159.8 m).
Units: intended metres, but the metric scale is disputed (NVIDIA ViPE multiplies by a separate ``metric_scale``,
MotionCrafter divides by 0.04 instead of 0.004): option ``metric_scale`` (default 1.0; 0.1 reproduces 0.04), UNVERIFIED.

Intrinsics (FIRM): ``camera/split_<k>.json`` keys ``focals`` (fx = fy), ``cx``, ``cy`` (scalar or per-frame list of
length S), ``quats`` (S x 4, w x y z) and ``trans`` (world->camera, OpenCV axes; not needed for camera-space points),
indexed by the frame's position inside ``split_info["split"][k]``; principal point in the **corner** convention.
Frames of no split have no camera: listed as excluded. A frame listed in two splits is converted from the first.
Sources: datasets.md sec. 7 (yangzhou24/OmniWorld ``scripts/utils.py``, ``scripts/visualize_pcd.py``; ViPE and
MotionCrafter loaders via text index).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datakit.geometry import PixelConvention, corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.codecs import read_json, read_png_rgb, read_png_u16
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._common_ii import (
    check_hw,
    list_files,
    natural_key,
    rel,
    walk_dirs,
)
from datakit.sources.base import NON_NEGATIVE, POSITIVE, Check, Discovery, Excluded, SampleRef, Source

SPLIT_INFO = "split_info.json"
NEAR, FAR, DIVISOR = 1.0, 1000.0, 0.004  # FIRM, official load_depth


@dataclass
class OmniWorldGameOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    metric_scale: float = 1.0  # multiplies the decoded depth: metric scale is UNVERIFIED (ViPE metric_scale; MotionCrafter's 0.04 = 0.1 here)
    min_norm: float = 0.0015  # n = raw/65535 below this is too near -> invalid (FIRM, official load_depth)
    sky_raw_above: int = 65500  # raw depth above this is sky / too far (FIRM, official load_depth)
    pixel_convention: PixelConvention = "corner"  # of cx, cy in camera/split_k.json (FIRM: official code uses u + 0.5)
    max_search_depth: int = 3  # how deep under the root folders holding split_info.json are searched
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "metric_scale": POSITIVE,
        "min_norm": Check(ge=0, lt=1),
        "sky_raw_above": Check(ge=0, le=65535),
        "max_search_depth": NON_NEGATIVE,
    }


def decode_depth(raw: np.ndarray, metric_scale: float = 1.0) -> np.ndarray:
    """Official non-linear decode of the 16-bit depth to planar z (metres x ``metric_scale``), float64."""
    n = np.asarray(raw, dtype=np.float64) / 65535.0
    return n / (FAR - n * (FAR - NEAR)) / DIVISOR * metric_scale


@functools.lru_cache(maxsize=32)
def _split_camera(path: str) -> dict[str, Any]:
    cam = read_json(path)
    if not isinstance(cam, dict) or any(key not in cam for key in ("focals", "cx", "cy")):
        raise ValueError(f"{path}: expected keys focals, cx, cy")
    return cam


def _pick(path: Path, cam: dict[str, Any], key: str, index: int) -> float:
    """Scalar, or element ``index`` of a per-frame list (a length-1 list is a scalar)."""
    arr = np.asarray(cam[key], dtype=np.float64).ravel()
    if arr.size == 1:
        return float(arr[0])
    if index >= arr.size:
        raise ValueError(f"{path}: {key} has {arr.size} entries, frame index {index} requested")
    return float(arr[index])


@register
class OmniWorldGameSource(Source):
    name = "omniworld_game"
    version = "1"
    description = "OmniWorld-Game: game-engine clips, non-linear 16-bit planar depth, per-split cameras"
    layout = """\
<root>[/OmniWorld-Game]/<scene_id>/      (12 hex digits; the root may itself be a scene)
  split_info.json            {"split": [[global frame ids], ...]}
  color/%06d.png   depth/%06d.png (uint16, non-linear)
  camera/split_<k>.json      focals, cx, cy (scalar or per frame of split k), quats, trans"""
    sky_rule = "raw depth > 65500 -> sky; n = raw/65535 < 0.0015 -> invalid (too near)"
    Options = OmniWorldGameOptions

    def _scenes(self) -> list[Path]:
        def is_scene(d: Path) -> bool:
            return (d / SPLIT_INFO).is_file()

        return [
            d for d, _ in walk_dirs(self.root, self.options.max_search_depth, stop=is_scene) if is_scene(d)
        ]

    def discover(self) -> Discovery:
        self.check_root()
        refs: list[SampleRef] = []
        excluded: list[Excluded] = []
        for scene_dir in self._scenes():
            scene = scene_dir.name
            info_path = scene_dir / SPLIT_INFO
            info = read_json(info_path)
            splits = info.get("split") if isinstance(info, dict) else None
            if not isinstance(splits, list) or not all(isinstance(s, list) for s in splits):
                raise ValueError(f"{info_path}: expected {{'split': [[frame ids], ...]}}")
            placed: dict[int, int] = {}
            for k, ids in enumerate(splits):
                for i, g in enumerate(ids):
                    try:
                        gid = int(g)
                    except (TypeError, ValueError):
                        raise ValueError(f"{info_path}: split {k} has a non-integer frame id {g!r}") from None
                    frame = f"{gid:06d}"
                    if gid in placed:
                        excluded.append(
                            Excluded(
                                rel(self.root, scene_dir / "color" / f"{frame}.png"),
                                f"frame listed again in split {k}; converted from split {placed[gid]}",
                            )
                        )
                        continue
                    placed[gid] = k
                    files = (
                        ("rgb", rel(self.root, scene_dir / "color" / f"{frame}.png")),
                        ("depth", rel(self.root, scene_dir / "depth" / f"{frame}.png")),
                        ("camera", rel(self.root, scene_dir / "camera" / f"split_{k}.json")),
                    )
                    refs.append(
                        SampleRef(
                            scene=scene,
                            frame=frame,
                            camera="cam0",
                            files=files,
                            extra=(("split", k), ("index", i)),
                        )
                    )
            for name in list_files(scene_dir / "color"):
                stem = Path(name).stem
                if name.endswith(".png") and stem.isdigit() and int(stem) not in placed:
                    excluded.append(
                        Excluded(rel(self.root, scene_dir / "color" / name), "frame in no split: no camera")
                    )
        refs.sort(key=lambda r: (natural_key(r.scene), natural_key(r.frame)))
        return Discovery(refs, excluded)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        raw = read_png_u16(self.path(ref.file("depth")))
        check_hw(ref, self.root, rgb=image, depth=raw)
        cam_path = self.path(ref.file("camera"))
        cam = _split_camera(str(cam_path))
        i = int(ref.get("index"))
        f = _pick(cam_path, cam, "focals", i)
        cx, cy = _pick(cam_path, cam, "cx", i), _pick(cam_path, cam, "cy", i)
        # the stored (float32) K; the points are back-projected through it
        k = corner_k(intrinsics_matrix(f, f, cx, cy), o.pixel_convention).astype(np.float32)

        sky = raw > o.sky_raw_above
        valid = (raw.astype(np.float64) / 65535.0 >= o.min_norm) & ~sky
        z = decode_depth(raw, o.metric_scale)
        points = points_from_depth(z, valid, k, "z")
        meta = self.meta(ref, split=int(ref.get("split")), split_index=i, metric_scale=o.metric_scale)
        return Sample(image, points, valid, sky, k, meta).validate()
