"""Dynamic Replica (facebookresearch/dynamic_stereo): rendered stereo videos of people and animals in Replica rooms.

Official layout (FIRM): splits ``train``, ``valid``, ``test``, ``real``; each holds a gzip JSON list of frame records
``<split>/frame_annotations_<split>.jgz`` (PyTorch3D implicitron ``FrameAnnotation`` plus ``camera_name``) and one
folder per sequence and camera, ``<sequence>_source_{left,right}/{images,depths,masks,...}``. The record paths
(``image.path``, ``depth.path``) are relative to the folder that holds the sequence folders. Also accepted: the
annotation files next to the split folders (``<root>/frame_annotations_<split>.jgz`` + ``<root>/<split>/...``, an
older official loader) and a flattened tree (``<root>/frame_annotations_*.jgz`` + ``<root>/<sequence>_source_*``,
as map-anything expects). Which base a file's paths use is decided once per annotation file, by where its first
depth file exists.

Encoding: ``depths/<seq>_source_<cam>_NNNN.geometric.png`` is a 16-bit PNG whose uint16 values are the **bit
patterns of float16 depths** in metres (FIRM, official ``_load_16big_png_depth``). Depth is **planar z** (CORROBORATED:
the official loader turns it into disparity as f*B/z). depth < 1e-5 is invalid (FIRM, official ``depth_eps``);
non-finite float16 values are invalid too. PyTorch3D defines depth = png * ``depth.scale_adjustment``, but the
official loader ignores it (value assumed 1: UNVERIFIED, ``apply_scale_adjustment``; the value is kept in meta).

Intrinsics (FIRM, official ``_get_pytorch3d_camera`` and map-anything): ``viewpoint.focal_length`` and
``principal_point`` are in PyTorch3D NDC with ``image.size = [H, W]`` and ``s`` = ``min(W, H) / 2`` for
``intrinsics_format == "ndc_isotropic"`` or ``(W/2, H/2)`` per axis for ``"ndc_norm_image_bounds"``:
``fx = f0 * sx, fy = f1 * sy, cx = W/2 - p0 * sx, cy = H/2 - p1 * sy``. The sign flip of the principal point is
the PyTorch3D camera's +X left / +Y up turned into image x right / y down, so the resulting pixel K (and the
points) are already in OpenCV axes. Pixel convention of these W/2 terms, the evidence both ways (0.5 px):
- corner: PyTorch3D documents its screen space with (0, 0) at the top-left corner of the top-left pixel and
  (W, H) at the bottom-right corner of the bottom-right one, and all its renderers work align_corners=False
  (pytorch3d.org/docs/cameras; commit bf3bc6f made the camera classes agree); the dataset's own code builds
  PyTorch3D ``PerspectiveCameras`` from these annotations (``_get_pytorch3d_camera``) and renders with PyTorch3D;
- int-centre: some CO3D users convert the same annotation format with (W - 1) / 2 (a published conversion in
  facebookresearch/co3d issue 4), and PyTorch3D's camera classes used align_corners=True before that commit.
Default **corner** (unchanged): the documented convention of the library the dataset's code uses.
Depth contract (``DEPTH_SPEC``): float16 patterns, finite values 0 .. 65504 (float16's range; negative depth is
never stored), NaN and +-inf allowed (invalid); a PNG whose bits decode to negative depths (not this encoding)
fails the frame naming the file.

Stereo: the left and right cameras are separate samples (``camera`` = ``camera_name``). Sky: indoor, none.
The ``real`` split has no ground-truth depth; its frames are listed as excluded (``no_depth_splits``), as are
records without a depth path.

Sources: facebookresearch/dynamic_stereo ``datasets/dynamic_stereo_datasets.py``, ``notebooks/Dynamic_Replica_demo.ipynb``,
README; facebookresearch/map-anything ``data_processing/wai_processing/scripts/conversion/dynamicreplica.py``;
CUT3R/CUT3R ``datasets_preprocess/preprocess_dynamic_replica.py``; PyTorch3D implicitron annotation types.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datakit.geometry import PixelConvention, intrinsics_matrix, points_from_depth, to_corner_intrinsics
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_json_gz, read_png_float16, read_png_rgb
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources.base import NON_NEGATIVE, Discovery, Excluded, SampleRef, Source

_ANNOT_RE = re.compile(r"^frame_annotations_(.+)\.jgz$")
_CAMERA_RE = re.compile(r"_source_(left|right)$")
DEPTH_SPEC = ArraySpec(
    "Dynamic Replica depth",
    kinds="f",
    finite_range=(0.0, 65504.0),
    nan_ok=True,
    posinf_ok=True,
    neginf_ok=True,
    doc="float16 bit patterns of planar depth in metres in a uint16 PNG",
)


@dataclass
class DynamicReplicaOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    splits: tuple[str, ...] = ()  # splits to convert (train, valid, test); empty = every frame_annotations_*.jgz found
    cameras: tuple[str, ...] = ("left", "right")  # stereo cameras (record camera_name) to convert, each its own sample (FIRM)
    no_depth_splits: tuple[str, ...] = ("real",)  # splits without ground-truth depth: listed as excluded (FIRM: README)
    apply_scale_adjustment: bool = False  # multiply depth by depth.scale_adjustment (PyTorch3D); official loader ignores it (UNVERIFIED, assumed 1)
    pixel_convention: PixelConvention = "corner"  # of the W/2 - p*s principal point (UNVERIFIED 0.5 px; PyTorch3D screen space is corner-based)
    depth_eps: float = 1e-5  # depth below this is invalid (FIRM: official loader depth_eps)
    # fmt: on
    checks = {"depth_eps": NON_NEGATIVE}  # allowed values (datakit.sources.base.Check)


def ndc_to_pixels(
    focal_length: float | Sequence[float],
    principal_point: Sequence[float],
    intrinsics_format: str,
    width: int,
    height: int,
) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels from PyTorch3D NDC intrinsics (cx, cy relative to the W/2, H/2 image centre)."""
    half = np.array([width / 2.0, height / 2.0])
    fmt = str(intrinsics_format).lower()
    if fmt == "ndc_norm_image_bounds":
        scale = half
    elif fmt == "ndc_isotropic":
        scale = np.array([half.min(), half.min()])
    else:
        raise ValueError(
            f"unknown intrinsics_format {intrinsics_format!r}; expected 'ndc_isotropic' or 'ndc_norm_image_bounds'"
        )
    f = np.broadcast_to(np.asarray(focal_length, dtype=np.float64).reshape(-1), (2,))
    p = np.asarray(principal_point, dtype=np.float64).reshape(-1)
    if p.shape != (2,):
        raise ValueError(f"principal_point must have 2 values, got {list(p)}")
    fx, fy = f * scale
    cx, cy = half - p * scale
    return float(fx), float(fy), float(cx), float(cy)


def _rel(root: Path, path: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()


@register
class DynamicReplicaSource(Source):
    name = "dynamic_replica"
    version = "1"
    description = "Dynamic Replica stereo videos: float16-in-uint16 PNG planar depth (m), PyTorch3D NDC intrinsics from .jgz annotations"
    layout = """<src>/<split>/frame_annotations_<split>.jgz            split in train, valid, test, real
<src>/<split>/<seq>_source_{left,right}/images/<seq>_source_<cam>-NNNN.png
<src>/<split>/<seq>_source_{left,right}/depths/<seq>_source_<cam>_NNNN.geometric.png
also: <src>/frame_annotations_<split>.jgz with <src>/<split>/<seq>_source_*/... (older official loader),
      <src>/frame_annotations_<split>.jgz with <src>/<seq>_source_*/... (flattened, map-anything);
record paths (image.path, depth.path) are relative to the folder holding the sequence folders"""
    sky_rule = "indoor: no sky; depth < 1e-5 or non-finite is invalid"
    Options = DynamicReplicaOptions

    # -- discovery ------------------------------------------------------------------------------------------
    def annotation_files(self) -> list[tuple[str, Path]]:
        """(split, path) of every frame_annotations_<split>.jgz at the root or one folder below, sorted."""
        found: dict[Path, str] = {}
        for pattern in ("frame_annotations_*.jgz", "*/frame_annotations_*.jgz"):
            for p in sorted(self.root.glob(pattern)):
                m = _ANNOT_RE.match(p.name)
                if m and p.is_file():
                    found.setdefault(p, m.group(1))
        wanted = set(self.options.splits)
        return sorted(
            ((s, p) for p, s in found.items() if not wanted or s in wanted),
            key=lambda sp: (sp[0], str(sp[1])),
        )

    def _base_dir(self, annot: Path, split: str, records: list[dict]) -> Path:
        candidates = [annot.parent, annot.parent / split]
        for rec in records:
            rel = ((rec.get("depth") or {}).get("path")) or ((rec.get("image") or {}).get("path"))
            if rel:
                for base in candidates:
                    if (base / rel).is_file():
                        return base
                break
        return annot.parent

    def discover(self) -> Discovery:
        self.check_root()
        annots = self.annotation_files()
        if not annots:
            raise FileNotFoundError(
                f"{self.name}: no frame_annotations_*.jgz under {self.root} (or one folder below). Expected layout:\n"
                f"{self.layout}"
            )
        refs: list[SampleRef] = []
        excluded: list[Excluded] = []
        for split, annot in annots:
            records = read_json_gz(annot)
            if not isinstance(records, list):
                raise ValueError(
                    f"{annot}: expected a JSON list of frame records, got {type(records).__name__}"
                )
            base = self._base_dir(annot, split, records)
            for i, rec in enumerate(records):
                item = self._ref(rec, i, split, annot, base)
                if isinstance(item, Excluded):
                    excluded.append(item)
                elif item is not None:
                    refs.append(item)
        refs.sort(key=lambda r: (r.get("split"), r.scene, r.camera, r.frame))
        return Discovery(refs=refs, excluded=excluded)

    def _ref(self, rec: Any, index: int, split: str, annot: Path, base: Path) -> SampleRef | Excluded | None:
        """The reference of one frame record; Excluded when it has no depth; None for an unwanted camera."""
        where = f"{annot} record {index}"
        if not isinstance(rec, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(rec).__name__}")
        try:
            seq = str(rec["sequence_name"])
            image = rec["image"]
            image_path = str(image["path"])
            frame_number = int(rec["frame_number"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: missing or malformed field ({e!r})") from None
        camera = rec.get("camera_name")
        if not camera:  # older records: the camera is in the folder name, <seq>_source_<cam>/...
            m = _CAMERA_RE.search(Path(image_path).parts[0]) if image_path else None
            camera = m.group(1) if m else "left"
        if str(camera) not in self.options.cameras:
            return None
        image_rel = _rel(self.root, base / image_path)
        depth = rec.get("depth") or {}
        if split in self.options.no_depth_splits:
            return Excluded(image_rel, f"split {split!r} has no ground-truth depth (option no_depth_splits)")
        if not depth.get("path"):
            return Excluded(image_rel, "frame record has no depth path")
        vp = rec.get("viewpoint") or {}
        size = image.get("size")
        if not vp or size is None or len(size) != 2:
            raise ValueError(
                f"{where} ({image_path}): needs viewpoint and image.size = [H, W], got {vp!r} {size!r}"
            )
        fl = vp.get("focal_length")
        pp = vp.get("principal_point", (0.0, 0.0))
        fmt = vp.get("intrinsics_format", "ndc_norm_image_bounds")  # implicitron's default
        if fl is None:
            raise ValueError(f"{where} ({image_path}): viewpoint has no focal_length")
        scale_adj = depth.get("scale_adjustment")
        return SampleRef(
            scene=f"{split}/{seq}",
            frame=f"{frame_number:04d}",
            camera=str(camera),
            files=(("depth", _rel(self.root, base / str(depth["path"]))), ("rgb", image_rel)),
            hw=(int(size[0]), int(size[1])),
            extra=(
                ("split", split),
                ("focal_length", tuple(float(v) for v in np.asarray(fl, dtype=np.float64).reshape(-1))),
                ("principal_point", tuple(float(v) for v in pp)),
                ("intrinsics_format", str(fmt)),
                ("scale_adjustment", None if scale_adj is None else float(scale_adj)),
            ),
        )

    # -- decoding ---------------------------------------------------------------------------------------------
    def intrinsics(self, ref: SampleRef) -> np.ndarray:
        """Corner-convention float64 K of a reference, from its NDC annotation."""
        h, w = ref.hw  # type: ignore[misc]
        fx, fy, cx, cy = ndc_to_pixels(
            ref.get("focal_length"), ref.get("principal_point"), ref.get("intrinsics_format"), w, h
        )
        return to_corner_intrinsics(intrinsics_matrix(fx, fy, cx, cy), self.options.pixel_convention)

    def load(self, ref: SampleRef) -> Sample:
        opts = self.options
        depth_path, rgb_path = self.path(ref.file("depth")), self.path(ref.file("rgb"))
        depth = DEPTH_SPEC.check(depth_path, read_png_float16(depth_path)).astype(np.float64)
        image = read_png_rgb(rgb_path)
        if depth.shape != tuple(ref.hw) or image.shape[:2] != tuple(ref.hw):  # type: ignore[arg-type]
            raise ValueError(
                f"sample {ref.id}: annotation image.size {list(ref.hw)} but depth {depth_path} is "  # type: ignore[arg-type]
                f"{list(depth.shape)} and RGB {rgb_path} is {list(image.shape[:2])}"
            )
        scale_adj = ref.get("scale_adjustment")
        if opts.apply_scale_adjustment and scale_adj is not None:
            depth = depth * scale_adj
        valid = np.isfinite(depth) & (depth >= opts.depth_eps)
        k = self.intrinsics(ref)
        points = points_from_depth(depth, valid, k, "z")
        return Sample(
            image=image,
            points=points,
            valid=valid,
            sky=np.zeros(depth.shape, dtype=bool),
            intrinsics=k.astype(np.float32),
            meta=self.meta(
                ref,
                split=ref.get("split"),
                intrinsics_format=ref.get("intrinsics_format"),
                scale_adjustment=scale_adj,
            ),
        ).validate()
