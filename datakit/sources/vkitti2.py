"""Virtual KITTI 2 (Naver Labs): synthetic clones of five KITTI driving sequences, stereo, ten variations.

Official layout: one tar per modality (``vkitti_2.0.3_rgb``, ``_depth``, ``_classSegmentation``, ``_textgt``, ...),
each holding ``SceneXX/<variation>/frames/<modality>/Camera_{0,1}/<prefix>_%05d.<ext>`` plus the text ground
truth ``SceneXX/<variation>/{intrinsic,extrinsic,colors,...}.txt``. Extracted trees keep the ``vkitti_2.0.3_*`` top
folder or merge every modality into one ``SceneXX/...`` tree; both are accepted, per modality (CORROBORATED).

Encoding: depth is a single-channel uint16 PNG in **centimetres** of **planar z** (distance to the camera plane)
(FIRM, VKITTI2 docs quoted by the google-research loader; VKITTI 1.3.1 readme). 65535 (655.35 m) is the far clip:
sky and anything beyond. RGB is JPEG 1242x375.

Intrinsics: ``intrinsic.txt`` (header ``frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]``), one row per frame and
camera; cx = 620.5 = (1242 - 1) / 2 shows the **int-centre** pixel convention (inference, datasets.md sec. 3), so K
is shifted by +0.5 px to the corner convention stored in samples.

Sky: the class colour map (``classSegmentation``, colour of ``Sky`` from ``colors.txt``, default (90, 200, 255)).
The depth sentinel 65535 is a second sky signal: the class map wins and the pixels where the two disagree are
counted (``sky_sentinel_disagree_px``). Class-sky pixels are sky whatever their depth; sentinel pixels that are not
class-sky are beyond the far clip, hence invalid (not sky). Depth 0 is invalid. When the class map is missing
(its tar not downloaded) the sentinel alone gives sky, and ``frames_sky_from_sentinel`` counts those frames.

Options: every fact above that is only inferred is an option (``pixel_convention``); the 80 m cap some
depth-estimation repos apply is an evaluation choice and is not applied (``max_depth_m`` = None).
Sources: google-research/google-research ``factors_of_influence/fids/vkitti2.py``; DepthAnything/Depth-Anything-V2,
prs-eth/Marigold, CUT3R/CUT3R loaders (see docs/datasets.md section 3).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datakit.geometry import PixelConvention, corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.codecs import read_image_rgb, read_png_labels_rgb, read_png_u16
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._common_ii import check_hw, list_files, natural_key, rel
from datakit.sources.base import POSITIVE, POSITIVE_OR_INF, Check, Discovery, SampleRef, Source

TOP = "vkitti_2.0.3_"
MODALITY_TAR = {"rgb": "rgb", "depth": "depth", "classSegmentation": "classSegmentation", "textgt": "textgt"}
RGB_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass
class VKitti2Options:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    depth_scale: float = 0.01  # metres per depth PNG unit: centimetres (FIRM, VKITTI2 docs quoted by google-research)
    far_value: int = 65535  # raw depth of the far clip (655.35 m): sky and anything beyond (FIRM)
    pixel_convention: PixelConvention = "int-centre"  # of intrinsic.txt: cx = 620.5 = (1242-1)/2 (inference from the typical row)
    sky_rgb: tuple[int, ...] = (90, 200, 255)  # class colour of Sky when colors.txt is absent or lacks it (google-research label table; CORROBORATED)
    use_class_sky: bool = True  # sky from classSegmentation (preferred); False = from depth == far_value only
    max_depth_m: float | None = None  # optional cap: depth beyond it -> invalid (not sky); None = no cap (80 m in some eval code)
    cameras: tuple[str, ...] = ()  # restrict to these camera folders (e.g. Camera_0); empty = all (Camera_0 left, Camera_1 right)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "depth_scale": POSITIVE,
        "far_value": Check(ge=1, le=65535),
        "sky_rgb": Check(ge=0, le=255, lengths=(3,)),
        "max_depth_m": POSITIVE_OR_INF,
    }


@functools.lru_cache(maxsize=64)
def _read_intrinsics(path: str) -> dict[tuple[int, int], tuple[float, float, float, float]]:
    """``intrinsic.txt`` -> {(frame, cameraID): (fx, fy, cx, cy)}; the header line is recognised by its text."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: intrinsics file not found") from None
    out: dict[tuple[int, int], tuple[float, float, float, float]] = {}
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].lower() == "frame":
            continue
        if len(parts) < 6:
            raise ValueError(f"{path}:{n}: expected 'frame cameraID fx fy cx cy', got {line!r}")
        try:
            f, c = int(parts[0]), int(parts[1])
            out[(f, c)] = tuple(float(v) for v in parts[2:6])  # type: ignore[assignment]
        except ValueError:
            raise ValueError(f"{path}:{n}: not numeric: {line!r}") from None
    if not out:
        raise ValueError(f"{path}: no intrinsics rows")
    return out


@functools.lru_cache(maxsize=64)
def _read_sky_colour(path: str) -> tuple[int, int, int] | None:
    """Colour of the ``Sky`` category in ``colors.txt`` (``Category r g b`` lines), or None if absent."""
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) >= 4 and parts[0].lower() == "sky":
            try:
                return int(parts[1]), int(parts[2]), int(parts[3])
            except ValueError:
                raise ValueError(f"{path}: bad Sky colour line {line!r}") from None
    return None


@register
class VKitti2Source(Source):
    name = "vkitti2"
    version = "1"
    description = "Virtual KITTI 2: stereo synthetic driving (5 scenes x 10 variations), cm planar depth PNG"
    layout = """\
either per-modality tar folders or one merged tree (both accepted, per modality):
  [vkitti_2.0.3_rgb/]SceneXX/<variation>/frames/rgb/Camera_{0,1}/rgb_%05d.jpg
  [vkitti_2.0.3_depth/]SceneXX/<variation>/frames/depth/Camera_{0,1}/depth_%05d.png       uint16 cm
  [vkitti_2.0.3_classSegmentation/]SceneXX/<variation>/frames/classSegmentation/Camera_{0,1}/classgt_%05d.png  (optional)
  [vkitti_2.0.3_textgt/]SceneXX/<variation>/intrinsic.txt   (colors.txt optional, in textgt or classSegmentation)"""
    sky_rule = "class colour Sky (colors.txt, default 90,200,255); depth 65535 cross-checked (non-sky 65535 -> invalid)"
    Options = VKitti2Options

    def _bases(self, modality: str) -> list[Path]:
        """Folders that may hold ``SceneXX`` trees of ``modality``: its tar folder first, then the merged root,
        then any other ``vkitti_2.0.3_*`` folder (a tree extracted into the wrong one)."""
        own = self.root / f"{TOP}{MODALITY_TAR[modality]}"
        others = sorted(p for p in self.root.glob(f"{TOP}*") if p.is_dir() and p != own)
        return [own, self.root, *others]

    def _find(self, modality: str, sub: str) -> Path | None:
        for base in self._bases(modality):
            if (base / sub).exists():
                return base / sub
        return None

    def discover(self) -> Discovery:
        self.check_root()
        seen: set[tuple[str, str, str, str]] = set()
        refs: list[SampleRef] = []
        for base in self._bases("rgb"):
            if not base.is_dir():
                continue
            for cam_dir in sorted(
                base.glob("Scene*/*/frames/rgb/Camera_*"), key=lambda p: natural_key(str(p))
            ):
                scene, variation, camera = cam_dir.parts[-5], cam_dir.parts[-4], cam_dir.name
                if self.options.cameras and camera not in self.options.cameras:
                    continue
                sv = f"{scene}/{variation}"
                depth_dir = self._find("depth", f"{sv}/frames/depth/{camera}")
                if depth_dir is None:
                    depth_dir = self._bases("depth")[0] / sv / "frames" / "depth" / camera
                class_dir = self._find("classSegmentation", f"{sv}/frames/classSegmentation/{camera}")
                class_names = set(list_files(class_dir)) if class_dir is not None else set()
                intr = (
                    self._find("textgt", f"{sv}/intrinsic.txt")
                    or self._bases("textgt")[0] / sv / "intrinsic.txt"
                )
                colors = self._find("textgt", f"{sv}/colors.txt") or self._find(
                    "classSegmentation", f"{sv}/colors.txt"
                )
                cam_index = int(camera.split("_")[-1]) if camera.split("_")[-1].isdigit() else 0
                for name in list_files(cam_dir):
                    stem, suffix = Path(name).stem, Path(name).suffix.lower()
                    if not stem.startswith("rgb_") or suffix not in RGB_SUFFIXES:
                        continue
                    frame = stem[len("rgb_") :]
                    key = (scene, variation, camera, frame)
                    if key in seen or not frame.isdigit():
                        continue
                    seen.add(key)
                    files = [
                        ("rgb", rel(self.root, cam_dir / name)),
                        ("depth", rel(self.root, depth_dir / f"depth_{frame}.png")),
                        ("intrinsics", rel(self.root, intr)),
                    ]
                    if f"classgt_{frame}.png" in class_names:
                        files.append(("class", rel(self.root, class_dir / f"classgt_{frame}.png")))  # type: ignore[operator]
                    if colors is not None:
                        files.append(("colors", rel(self.root, colors)))
                    refs.append(
                        SampleRef(
                            scene=f"{scene}_{variation}",
                            frame=frame,
                            camera=camera,
                            files=tuple(files),
                            extra=(("scene", scene), ("variation", variation), ("camera_index", cam_index)),
                        )
                    )
        refs.sort(key=lambda r: (natural_key(r.scene), r.camera, natural_key(r.frame)))
        return Discovery(refs)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_image_rgb(self.path(ref.file("rgb")))
        raw = read_png_u16(self.path(ref.file("depth")))
        intr_path = self.path(ref.file("intrinsics"))
        rows = _read_intrinsics(str(intr_path))
        key = (int(ref.frame), int(ref.get("camera_index", 0)))
        if key not in rows:
            raise ValueError(f"{intr_path}: no row for frame {key[0]} camera {key[1]} (sample {ref.id})")
        # the stored (float32) K; the points are back-projected through it
        k = corner_k(intrinsics_matrix(*rows[key]), o.pixel_convention).astype(np.float32)

        sentinel = raw == o.far_value
        counters: dict[str, int] = {}
        sky_source = "sentinel"
        if o.use_class_sky and ref.has_file("class"):
            labels = read_png_labels_rgb(self.path(ref.file("class")))
            check_hw(ref, self.root, rgb=image, depth=raw, **{"class": labels})
            colour = _read_sky_colour(str(self.path(ref.file("colors")))) if ref.has_file("colors") else None
            sky_rgb = np.asarray(colour if colour is not None else o.sky_rgb, dtype=np.uint8)
            if sky_rgb.shape != (3,):
                raise ValueError(f"vkitti2 option sky_rgb must have 3 values, got {o.sky_rgb}")
            sky = np.all(labels == sky_rgb, axis=-1)
            counters["sky_sentinel_disagree_px"] = int(np.count_nonzero(sky ^ sentinel))
            sky_source = "class"
        else:
            check_hw(ref, self.root, rgb=image, depth=raw)
            sky = sentinel
            counters["frames_sky_from_sentinel"] = 1
        z = raw.astype(np.float64) * o.depth_scale
        valid = (raw > 0) & ~sentinel & ~sky
        if o.max_depth_m is not None:
            valid &= z <= o.max_depth_m
        points = points_from_depth(z, valid, k, "z")
        meta = self.meta(
            ref,
            scene_name=ref.get("scene"),
            variation=ref.get("variation"),
            sky_source=sky_source,
            counters=counters,
        )
        return Sample(image, points, valid, sky, k, meta).validate()
