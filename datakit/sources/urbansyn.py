"""UrbanSyn (Hugging Face ``UrbanSyn/UrbanSyn``): photorealistic synthetic urban driving images, 2048x1024.

Official layout: top-level folders ``rgb/``, ``depth/``, ``ss/`` (``ss_colour/``, ``panoptic/``, ``bbox2d/`` unused);
``rgb/rgb_<id>.png`` <-> ``depth/depth_<id>.exr`` <-> ``ss/ss_<id>.png`` (CORROBORATED: names derived by replacing
the prefix; the zero padding of ``<id>`` is UNVERIFIED, so ids are taken from the file names as they are). Some depth
files carry an extra ``.exr.1`` suffix (CUT3R renames them): ``depth_<id>.exr.1`` is accepted when
``depth_<id>.exr`` is absent.

Encoding: single-channel float EXR (channel ``Y`` per one loader; a file whose only channel has another name is read
through that channel); **metres = value x 1e5** (CORROBORATED: CUT3R and LiDAR-Perfect-Depth both multiply by 1e5).
Planar z versus ray distance is **UNVERIFIED** (the card only says "depth map in EXR format"): option
``depth_kind``, default planar z as CUT3R back-projects it.

Intrinsics (SINGLE, CUT3R): ``camera_metadata.json`` at the root, ``parameters[0].Camera.{focalLength_mm,
sensorWidth_mm, sensorHeight_mm}``: fx = focal / sensor_w * W, fy = focal / sensor_h * H, cx = W / 2, cy = H / 2,
one camera for all images. That the file ships is UNVERIFIED, so the three numbers can also be given as options.
cx = W / 2 is the centre of a symmetric camera in the **corner** convention (default; UNVERIFIED, 0.5 px).

Sky: ``ss`` PNG holds Cityscapes trainIds (FIRM, dataset card), **sky = 10** (channel 0 when stored as 3 identical
channels). There is no depth sentinel, so the class map is the only sky signal. Invalid: non-finite or non-positive
depth; CUT3R's extra "> 200 m is invalid" rule is available as ``max_depth_m`` (off by default).
Sources: datasets.md sec. 4 (HF dataset card; CUT3R/CUT3R ``datasets_preprocess/preprocess_urbansyn.py``,
``src/dust3r/datasets/urbansyn.py``; chenming-wu/LiDAR-Perfect-Depth ``code/ppd/data/urbansyn.py``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datakit.geometry import DepthKind, PixelConvention, corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import exr_channels, read_exr_channel, read_json, read_png_rgb, read_png_u8
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._common_ii import check_hw, list_files, natural_key, rel
from datakit.sources.base import NON_NEGATIVE, POSITIVE, POSITIVE_OR_INF, Discovery, SampleRef, Source

CAMERA_FILE = "camera_metadata.json"
DEPTH_SPEC = ArraySpec(  # checked on the metric depth of the non-sky pixels (sky comes from ss/, not depth)
    "UrbanSyn depth (metres, after depth_scale, sky pixels excluded)",
    kinds="f",
    finite_range=(1e-3, 1e5),
    nan_ok=True,
    posinf_ok=True,
    doc="float EXR channel Y x 1e5 = metres (CUT3R); a city street's geometry lies within 100 km",
)


@dataclass
class UrbanSynOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    depth_scale: float = 1e5  # metres = EXR value x depth_scale (CORROBORATED: CUT3R, LiDAR-Perfect-Depth)
    depth_channel: str = "Y"  # EXR channel of the depth (one loader); a single-channel file of another name is read anyway
    depth_kind: DepthKind = "z"  # planar "z" or Euclidean "ray" distance: UNVERIFIED (card silent); CUT3R treats it as z
    pixel_convention: PixelConvention = "corner"  # of cx = W/2, cy = H/2 (UNVERIFIED; W/2 centres a symmetric camera in corner pixels)
    sky_train_id: int = 10  # Cityscapes trainId of sky in ss/ (FIRM, dataset card)
    max_depth_m: float | None = None  # optional cap: depth beyond it -> invalid (CUT3R uses 200); None = no cap
    focal_length_mm: float | None = None  # camera used when camera_metadata.json is absent (its presence is UNVERIFIED)
    sensor_width_mm: float | None = None  # idem: fx = focal_length_mm / sensor_width_mm * W
    sensor_height_mm: float | None = None  # idem: fy = focal_length_mm / sensor_height_mm * H
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "depth_scale": POSITIVE,
        "sky_train_id": NON_NEGATIVE,
        "max_depth_m": POSITIVE_OR_INF,
        "focal_length_mm": POSITIVE,
        "sensor_width_mm": POSITIVE,
        "sensor_height_mm": POSITIVE,
    }


@functools.lru_cache(maxsize=8)
def _camera_mm(path: str) -> tuple[float, float, float]:
    """(focal, sensor width, sensor height) in mm from ``camera_metadata.json`` (SINGLE, CUT3R)."""
    meta = read_json(path)
    try:
        cam = meta["parameters"][0]["Camera"]
        return float(cam["focalLength_mm"]), float(cam["sensorWidth_mm"]), float(cam["sensorHeight_mm"])
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise ValueError(
            f"{path}: expected parameters[0].Camera.{{focalLength_mm, sensorWidth_mm, sensorHeight_mm}} ({e!r})"
        ) from None


@register
class UrbanSynSource(Source):
    name = "urbansyn"
    version = "1"
    description = (
        "UrbanSyn: synthetic urban driving, EXR depth (value x 1e5 = m), Cityscapes trainId semantics"
    )
    layout = """\
<root>[/UrbanSyn]/camera_metadata.json      (or the focal_length_mm/sensor_*_mm options)
  rgb/rgb_<id>.png
  depth/depth_<id>.exr   (or depth_<id>.exr.1)   float EXR, channel Y
  ss/ss_<id>.png         uint8 trainIds"""
    sky_rule = "ss trainId 10 (the only sky signal); non-finite or non-positive depth -> invalid"
    Options = UrbanSynOptions

    def _base(self) -> Path:
        if not (self.root / "rgb").is_dir() and (self.root / "UrbanSyn" / "rgb").is_dir():
            return self.root / "UrbanSyn"
        return self.root

    def discover(self) -> Discovery:
        self.check_root()
        base = self._base()
        depth_names = set(list_files(base / "depth"))
        refs: list[SampleRef] = []
        for name in list_files(base / "rgb"):
            if not (name.startswith("rgb_") and name.lower().endswith(".png")):
                continue
            ident = name[len("rgb_") : -len(".png")]
            depth = f"depth_{ident}.exr"
            if depth not in depth_names and f"{depth}.1" in depth_names:
                depth = f"{depth}.1"
            files = (
                ("rgb", rel(self.root, base / "rgb" / name)),
                ("depth", rel(self.root, base / "depth" / depth)),
                ("ss", rel(self.root, base / "ss" / f"ss_{ident}.png")),
                ("camera", rel(self.root, base / CAMERA_FILE)),
            )
            refs.append(SampleRef(scene="urbansyn", frame=ident, camera="cam0", files=files))
        refs.sort(key=lambda r: natural_key(r.frame))
        return Discovery(refs)

    def _camera(self, ref: SampleRef) -> tuple[float, float, float]:
        o = self.options
        path = self.path(ref.file("camera"))
        if path.is_file():
            return _camera_mm(str(path))
        given = (o.focal_length_mm, o.sensor_width_mm, o.sensor_height_mm)
        if any(v is None for v in given):
            raise FileNotFoundError(
                f"{path}: camera file not found and the focal_length_mm / sensor_width_mm / sensor_height_mm "
                "options are not all set"
            )
        return given  # type: ignore[return-value]

    def _read_depth(self, path: Path) -> np.ndarray:
        channel = self.options.depth_channel
        names = exr_channels(path)
        if channel not in names:
            if len(names) != 1:
                raise ValueError(f"{path}: no EXR channel {channel!r} and not single-channel (has {names})")
            channel = names[0]
        return read_exr_channel(path, channel)

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        image = read_png_rgb(self.path(ref.file("rgb")))
        value = self._read_depth(self.path(ref.file("depth")))
        ss = read_png_u8(self.path(ref.file("ss")))
        if ss.ndim == 3:
            ss = ss[..., 0]
        h, w = check_hw(ref, self.root, rgb=image, depth=value, ss=ss)
        focal, sw, sh = self._camera(ref)
        # the stored (float32) K; the points are back-projected through it
        k = corner_k(
            intrinsics_matrix(focal / sw * w, focal / sh * h, w / 2.0, h / 2.0), o.pixel_convention
        ).astype(np.float32)

        depth = value.astype(np.float64) * o.depth_scale
        sky = ss == o.sky_train_id
        DEPTH_SPEC.check(self.path(ref.file("depth")), np.where(sky, 0.0, depth))
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(depth) & (depth > 0) & ~sky
            if o.max_depth_m is not None:
                valid &= depth <= o.max_depth_m
        points = points_from_depth(depth, valid, k, o.depth_kind)
        return Sample(image, points, valid, sky, k, self.meta(ref, depth_kind=o.depth_kind)).validate()
