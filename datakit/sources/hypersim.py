"""Hypersim (apple/ml-hypersim): photorealistic synthetic indoor scenes rendered by V-Ray, 1024x768.

Official layout (FIRM, README): one folder per scene ``ai_VVV_NNN/`` with ``images/scene_cam_XX_final_hdf5/
frame.IIII.color.hdf5`` (linear HDR RGB) and ``images/scene_cam_XX_geometry_hdf5/frame.IIII.depth_meters.hdf5``
(plus ``render_entity_id``, ``semantic``, ``position``, normals, ...). Every HDF5 file keeps its array under the
key ``dataset`` (FIRM). The per-scene camera lives outside the image zips, in the code repository's
``contrib/mikeroberts3000/metadata_camera_parameters.csv`` (482 rows; FIRM); the per-image split and release flag
in ``evermotion_dataset/analysis/metadata_images_split_scene_v1.csv`` (FIRM). Both are expected at the top of
``--src`` (the options name other paths).

Depth: ``depth_meters`` is the **Euclidean distance in metres to the optical centre**, not planar z (FIRM:
README, generator ``generate_hdf5_from_vrimg.py`` computes ``|position - camera_position| * meters_per_asset_unit``,
maintainer in ml-hypersim#9). Stored as float16 (seen in a real file; cast to float32). NaN where there is no
geometry (the generator sets NaN where ``render_entity_id`` is -1 or 0 and rewrites those ids to -1; FIRM).

Camera, exactly (FIRM maths, checked on all 482 rows against ``M_proj`` by the tests): pixel (row r, col c) has
normalised coordinates ``u = -1 + (2c+1)/W``, ``v = 1 - (2r+1)/H``; ``M_cam_from_uv`` (row-major 3x3) maps
``(u, v, 1)`` to a ray in Hypersim's OpenGL-style camera frame (x right, y up, z backward); ``diag(1, -1, -1)``
turns it into OpenCV axes. With corner-convention pixel coords ``p = (c+0.5, r+0.5, 1)`` the whole map is one
matrix ``B = diag(1,-1,-1) M A``, ``A = [[2/W, 0, -1], [0, -2/H, 1], [0, 0, 1]]``, and the point is
``depth_meters * Bp / |Bp|``. 194 rows are a centred pinhole, 10 are lens-shifted, 278 are tilted
(``M20`` or ``M21`` != 0: architectural tilt-shift views, up to 41.5 deg); loaders that assume one centred
886.81 px focal (Marigold, Depth-Anything-V2, Lotus) or build K from ``M_proj`` alone (CUT3R) bend those scenes.

Output frame (option ``axes``): ``"camera"`` (default) keeps Hypersim's own camera frame in OpenCV axes: the frame
of ``camera_keyframe_orientations`` (so the dataset's poses stay valid) in which the centre pixel looks along +z.
Intrinsics are given when the row is an exact pinhole (not tilted); for tilted rows ``B^-1`` is not upper
triangular, so ``intrinsics`` is None and the exact 3x3 pixel->ray matrix is in ``meta["pixel_to_ray"]``.
``"rectified"`` rotates points into the frame of the image plane (``B^-1 = K' R``, RQ decomposition): an exact
pinhole K' (corner convention; principal point may lie outside the image, small skew in the 38 rows with
``M20`` != 0) for every row, at the price of camera axes that differ from the dataset's poses by R.

Colour: ``color.hdf5`` is tone-mapped with the dataset's own operator (``scene_generate_images_tonemap.py``,
used verbatim by Marigold and CUT3R): brightness ``0.3R + 0.59G + 0.11B`` over pixels with
``render_entity_id != -1``; ``scale = 0.8**2.2 / p90`` (0 if p90 < 1e-4, 1 if no pixel qualifies);
``rgb = clip(max(scale*rgb, 0) ** (1/2.2), 0, 1)``, then rounded to uint8. ``render_entity_id`` is optional:
without it the percentile mask is the finite-depth mask, which is the same set by construction of the
generator (NaN exactly where the id is -1); ``meta["tonemap_mask"]`` says which was used.

Sky rule: indoor dataset, no sky class. NaN / non-positive depth (and ``render_entity_id == -1`` when present)
is invalid; option ``no_geometry="sky"`` calls those pixels sky instead (windows into the void, "Courtyard"
scenes). Pixel convention: corner (FIRM, the uv formula). Units: metres already.

Selection: frames whose split row says ``included_in_public_release == False`` are excluded (reasons from the
table; this also covers every "OUTSIDE VIEWING AREA" trajectory of ``metadata_camera_trajectories.csv``,
checked). Frames are paired by the frame id parsed from the file names (ml-hypersim#7: some frames have a
preview but no geometry; a colour file without depth is excluded, depth without colour fails loudly).
Per frame only depth and colour are required; ``render_entity_id`` is optional.

Sources: apple/ml-hypersim README, contrib/mikeroberts3000 (csv, ray-casting notebook),
code/python/tools/generate_hdf5_from_vrimg.py, scene_generate_images_tonemap.py, issues #7, #9, #22, #45, #63;
docs/datasets.md section 2.
"""

from __future__ import annotations

import csv
import functools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import points_from_rays, rays_from_matrix
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_hdf5
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources.base import Discovery, Excluded, SampleRef, Source

GL_TO_CV = np.diag(
    [1.0, -1.0, -1.0]
)  # Hypersim camera (x right, y up, z back) -> OpenCV (x right, y down, z fwd)
SCENE_RE = re.compile(r"^ai_\d{3}_\d{3}$")
GEOMETRY_DIR_RE = re.compile(r"^scene_(cam_\d+)_geometry_hdf5$")
FINAL_DIR_RE = re.compile(r"^scene_(cam_\d+)_final_hdf5$")
DEPTH_RE = re.compile(r"^frame\.(\d+)\.depth_meters\.hdf5$")
COLOR_RE = re.compile(r"^frame\.(\d+)\.color\.hdf5$")
CAMERA_COLUMNS = (
    "scene_name",
    "settings_output_img_width",
    "settings_output_img_height",
    *(f"M_cam_from_uv_{i}{j}" for i in range(3) for j in range(3)),
)
SPLIT_COLUMNS = ("scene_name", "camera_name", "frame_id", "included_in_public_release")

# The official tone-mapping constants (scene_generate_images_tonemap.py; FIRM).
TONEMAP_PERCENTILE = 90.0
TONEMAP_TARGET = 0.8
TONEMAP_GAMMA = 1.0 / 2.2
TONEMAP_EPS = 1e-4
DEPTH_SPEC = ArraySpec(  # checked after every decode (datakit.raw.arrayspec); HDF5 data has no checksum
    "Hypersim depth_meters",
    finite_range=(1e-4, 1e4),  # indoor scenes: even geometry seen through a window lies within 10 km
    nan_ok=True,
    doc="float16 ray distance in metres of an indoor scene, NaN = no geometry",
)
COLOR_SPEC = ArraySpec(  # empty pixels hold a background colour (issue #45), never NaN / inf
    "Hypersim color",
    ndim=(3,),
    channels=(3,),
    finite_range=(-1.0, 1e6),
    doc="linear HDR radiance (H, W, 3), non-negative up to rounding; empty pixels hold a background colour",
)


# fmt: off
@dataclass
class HypersimOptions:
    camera_csv: str = "metadata_camera_parameters.csv"  # camera table (M_cam_from_uv), relative to --src or absolute; required (FIRM: ml-hypersim contrib/mikeroberts3000)
    split_csv: str = "metadata_images_split_scene_v1.csv"  # per-image split / release table, relative to --src or absolute; optional: when absent every frame is kept (FIRM file)
    public_only: bool = True  # exclude frames with included_in_public_release == False (FIRM column; covers the bad trajectories)
    include_unlisted: bool = False  # keep frames that the split table (when present) does not list
    partitions: tuple[str, ...] = ()  # keep only these split partitions (train, val, test); empty = all
    axes: Literal["camera", "rectified"] = "camera"  # output axes: Hypersim's camera frame (exact; K only for untilted rows) or the image-plane frame with pinhole K' for every row
    no_geometry: Literal["invalid", "sky"] = "invalid"  # NaN depth / render_entity_id -1 pixels: invalid (default; indoor, nothing there) or sky
    use_entity_mask: bool = True  # also treat render_entity_id == -1 as no geometry when that optional file exists
# fmt: on


@dataclass(frozen=True)
class HypersimCamera:
    """One row of the camera table: image size and ``M_cam_from_uv`` (row-major), with the exact pixel model."""

    scene: str
    width: int
    height: int
    m_cam_from_uv: tuple[float, ...]  # 9 values, row-major

    @property
    def m(self) -> np.ndarray:
        return np.asarray(self.m_cam_from_uv, dtype=np.float64).reshape(3, 3)

    @property
    def tilted(self) -> bool:
        """True when the perspective row of M is not (0, 0, m22): the image plane is not normal to the look axis."""
        m = self.m
        return bool(m[2, 0] != 0.0 or m[2, 1] != 0.0)

    def pixel_to_ray(self) -> np.ndarray:
        """B (3x3): corner-convention pixel (c+0.5, r+0.5, 1) -> ray in the OpenCV-axes camera frame."""
        w, h = self.width, self.height
        a = np.array([[2.0 / w, 0.0, -1.0], [0.0, -2.0 / h, 1.0], [0.0, 0.0, 1.0]])
        return GL_TO_CV @ self.m @ a

    def rays(self) -> np.ndarray:
        """(H, W, 3) float64 rays in the OpenCV-axes camera frame (not normalised)."""
        return rays_from_matrix(self.pixel_to_ray(), self.height, self.width, "corner")

    def intrinsics(self) -> np.ndarray | None:
        """Corner-convention K in the camera frame when the row is an exact pinhole (untilted), else None."""
        if self.tilted:
            return None
        k = np.linalg.inv(self.pixel_to_ray())
        return k / k[2, 2]

    def rectification(self) -> tuple[np.ndarray, np.ndarray]:
        """(K', R) with ``B^-1 = K' R`` (K' upper triangular, positive diagonal, K'[2,2] = 1; R a rotation).

        Points ``X' = R X_cv`` project through the plain pinhole K'.
        """
        import scipy.linalg

        k, r = scipy.linalg.rq(np.linalg.inv(self.pixel_to_ray()))
        signs = np.diag(np.sign(np.diag(k)))  # RQ is unique up to the signs of K's diagonal
        k, r = k @ signs, signs @ r
        if np.linalg.det(r) < 0:  # cannot happen for det(B^-1) > 0 with a positive diagonal; guard anyway
            raise ValueError(f"camera of {self.scene}: pixel->ray matrix has negative determinant")
        return k / k[2, 2], r

    def tilt_deg(self) -> float:
        """Rotation angle between the camera frame and the image-plane frame (0 for an exact pinhole)."""
        _, r = self.rectification()
        return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def _resolve(root: Path, name: str) -> Path:
    p = Path(name)
    return p if p.is_absolute() else root / p


def _file_key(path: str | Path) -> tuple[str, int, int]:
    """Cache key that changes when the file does (tests and re-downloads rewrite tables in place)."""
    st = Path(path).stat()
    return str(path), st.st_mtime_ns, st.st_size


def read_camera_table(path: str | Path) -> dict[str, HypersimCamera]:
    """``metadata_camera_parameters.csv`` -> {scene_name: HypersimCamera}; errors name the file and row."""
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"{path}: Hypersim camera table not found (get contrib/mikeroberts3000/metadata_camera_parameters.csv "
            "from apple/ml-hypersim, or point the camera_csv option at it)"
        )
    return _read_camera_table(*_file_key(path))


@functools.lru_cache(maxsize=8)
def _read_camera_table(name: str, _mtime: int, _size: int) -> dict[str, HypersimCamera]:
    path = Path(name)
    out: dict[str, HypersimCamera] = {}
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in CAMERA_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a Hypersim camera table, missing columns {missing}")
        for n, row in enumerate(reader, 2):
            try:
                cam = HypersimCamera(
                    scene=row["scene_name"],
                    width=int(float(row["settings_output_img_width"])),
                    height=int(float(row["settings_output_img_height"])),
                    m_cam_from_uv=tuple(
                        float(row[f"M_cam_from_uv_{i}{j}"]) for i in range(3) for j in range(3)
                    ),
                )
            except (TypeError, ValueError) as e:
                raise ValueError(f"{path}:{n}: bad camera row for {row.get('scene_name')!r}: {e}") from e
            if cam.width <= 0 or cam.height <= 0 or not np.all(np.isfinite(cam.m)):
                raise ValueError(f"{path}:{n}: bad camera row for {cam.scene!r} (size or matrix)")
            out[cam.scene] = cam
    return out


@dataclass(frozen=True)
class SplitRow:
    included: bool
    exclude_reason: str
    partition: str


def read_split_table(path: str | Path) -> dict[tuple[str, str, int], SplitRow]:
    """``metadata_images_split_scene_v1.csv`` -> {(scene, camera, frame_id): SplitRow}."""
    return _read_split_table(*_file_key(path))


@functools.lru_cache(maxsize=8)
def _read_split_table(name: str, _mtime: int, _size: int) -> dict[tuple[str, str, int], SplitRow]:
    path = Path(name)
    out: dict[tuple[str, str, int], SplitRow] = {}
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in SPLIT_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a Hypersim split table, missing columns {missing}")
        for n, row in enumerate(reader, 2):
            flag = row["included_in_public_release"].strip().lower()
            if flag not in ("true", "false"):
                raise ValueError(f"{path}:{n}: included_in_public_release must be True/False, got {flag!r}")
            try:
                key = (row["scene_name"], row["camera_name"], int(row["frame_id"]))
            except ValueError as e:
                raise ValueError(f"{path}:{n}: bad frame_id {row['frame_id']!r}") from e
            out[key] = SplitRow(
                included=flag == "true",
                exclude_reason=(row.get("exclude_reason") or "").strip(),
                partition=(row.get("split_partition_name") or "").strip(),
            )
    return out


def tonemap(rgb: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, float]:
    """Hypersim's official tone map of linear HDR ``rgb`` (H, W, 3) -> (uint8 RGB, scale).

    ``mask`` selects the pixels whose 90th brightness percentile is mapped to 0.8 after gamma.
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    if not mask.any():
        scale = 1.0
    else:
        brightness = 0.3 * rgb[..., 0] + 0.59 * rgb[..., 1] + 0.11 * rgb[..., 2]
        current = float(np.percentile(brightness[mask], TONEMAP_PERCENTILE))
        scale = (
            0.0 if current < TONEMAP_EPS else float(np.power(TONEMAP_TARGET, 1.0 / TONEMAP_GAMMA) / current)
        )
    out = np.clip(np.power(np.maximum(scale * rgb, 0.0), TONEMAP_GAMMA), 0.0, 1.0)
    return np.rint(out * 255.0).astype(np.uint8), scale


def _frames(folder: Path, pattern: re.Pattern[str]) -> dict[int, str]:
    out: dict[int, str] = {}
    if folder.is_dir():
        for p in folder.iterdir():
            m = pattern.match(p.name)
            if m:
                out[int(m.group(1))] = p.name
    return out


def _camera_names(images: Path) -> list[str]:
    """``cam_XX`` names that have a geometry or a final folder under ``images/``."""
    if not images.is_dir():
        return []
    names = set()
    for p in images.iterdir():
        m = GEOMETRY_DIR_RE.match(p.name) or FINAL_DIR_RE.match(p.name)
        if m and p.is_dir():
            names.add(m.group(1))
    return sorted(names)


@register
class HypersimSource(Source):
    name = "hypersim"
    version = "1"
    description = (
        "Hypersim (apple/ml-hypersim): indoor V-Ray renders; depth_meters (ray distance, HDF5 float16) through each "
        "scene's exact M_cam_from_uv camera (tilt-shift included), HDR colour tone-mapped with the official operator"
    )
    layout = """\
<src>/metadata_camera_parameters.csv          (required; apple/ml-hypersim contrib/mikeroberts3000/)
<src>/metadata_images_split_scene_v1.csv      (optional; evermotion_dataset/analysis/)
<src>/ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.depth_meters.hdf5      (required)
<src>/ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.render_entity_id.hdf5  (optional)
<src>/ai_VVV_NNN/images/scene_cam_XX_final_hdf5/frame.IIII.color.hdf5                (required)
Scene folders may also sit one level down (<src>/<any>/ai_VVV_NNN/), as unzipped downloads often do."""
    sky_rule = "indoor, no sky: NaN depth (render_entity_id -1) is invalid; option no_geometry=sky makes it sky instead"
    Options = HypersimOptions

    # -- discovery ----------------------------------------------------------------------------------------------
    def _scene_dirs(self) -> list[Path]:
        found: dict[str, Path] = {}
        candidates = [self.root] if SCENE_RE.match(self.root.name) else []
        for child in sorted(self.root.iterdir()):
            if not child.is_dir():
                continue
            if SCENE_RE.match(child.name):
                candidates.append(child)
            else:
                candidates.extend(sorted(g for g in child.iterdir() if g.is_dir() and SCENE_RE.match(g.name)))
        for d in candidates:
            if d.name in found and found[d.name] != d:
                raise ValueError(f"hypersim: scene {d.name} found twice: {found[d.name]} and {d}")
            found[d.name] = d
        return [found[k] for k in sorted(found)]

    def discover(self) -> Discovery:
        self.check_root()
        opts = self.options
        cameras = read_camera_table(str(_resolve(self.root, opts.camera_csv)))
        split_path = _resolve(self.root, opts.split_csv)
        split = read_split_table(str(split_path)) if split_path.is_file() else None
        refs: list[SampleRef] = []
        excluded: list[Excluded] = []
        for scene_dir in self._scene_dirs():
            scene = scene_dir.name
            images = scene_dir / "images"
            cams = _camera_names(images)
            cam_row = cameras.get(scene)
            for cam in cams:
                geo = images / f"scene_{cam}_geometry_hdf5"
                fin = images / f"scene_{cam}_final_hdf5"
                depths, colors = _frames(geo, DEPTH_RE), _frames(fin, COLOR_RE)
                for fid in sorted(set(depths) | set(colors)):
                    ref_or_excl = self._make_ref(scene_dir, scene, cam, fid, depths, colors, cam_row, split)
                    (refs if isinstance(ref_or_excl, SampleRef) else excluded).append(ref_or_excl)
        return Discovery(refs=refs, excluded=excluded)

    def _make_ref(
        self,
        scene_dir: Path,
        scene: str,
        cam: str,
        fid: int,
        depths: dict[int, str],
        colors: dict[int, str],
        cam_row: HypersimCamera | None,
        split: dict[tuple[str, str, int], SplitRow] | None,
    ) -> SampleRef | Excluded:
        opts = self.options
        base = scene_dir.relative_to(self.root).as_posix() if scene_dir != self.root else "."
        images = f"{base}/images" if base != "." else "images"
        geo = f"{images}/scene_{cam}_geometry_hdf5"
        fin = f"{images}/scene_{cam}_final_hdf5"
        stem = f"frame.{fid:04d}"
        depth_rel = f"{geo}/{depths[fid]}" if fid in depths else f"{geo}/{stem}.depth_meters.hdf5"
        color_rel = f"{fin}/{colors[fid]}" if fid in colors else f"{fin}/{stem}.color.hdf5"
        if fid not in depths:
            return Excluded(color_rel, "colour without depth_meters (frame has no geometry; ml-hypersim#7)")
        partition = ""
        if split is not None:
            row = split.get((scene, cam, fid))
            if row is None:
                if not opts.include_unlisted:
                    return Excluded(depth_rel, "frame not listed in the split table")
            else:
                if opts.public_only and not row.included:
                    return Excluded(
                        depth_rel, f"not in public release: {row.exclude_reason or 'no reason given'}"
                    )
                partition = row.partition
        if opts.partitions and partition not in opts.partitions:
            return Excluded(depth_rel, f"split partition {partition or '<none>'!r} not selected")
        entity_name = (depths[fid]).replace(".depth_meters.hdf5", ".render_entity_id.hdf5")
        files = (("depth", depth_rel), ("rgb", color_rel), ("entity", f"{geo}/{entity_name}"))
        extra: tuple = (("frame_id", fid), ("partition", partition))
        hw = None
        if cam_row is not None:
            hw = (cam_row.height, cam_row.width)
            extra += (
                ("width", cam_row.width),
                ("height", cam_row.height),
                ("m_cam_from_uv", cam_row.m_cam_from_uv),
            )
        return SampleRef(scene=scene, frame=f"{fid:04d}", camera=cam, files=files, hw=hw, extra=extra)

    # -- decoding -----------------------------------------------------------------------------------------------
    def _camera(self, ref: SampleRef) -> HypersimCamera:
        m = ref.get("m_cam_from_uv")
        if m is None:
            raise LookupError(
                f"hypersim sample {ref.id}: scene {ref.scene} has no row in the camera table "
                f"{_resolve(self.root, self.options.camera_csv)}"
            )
        return HypersimCamera(ref.scene, int(ref.get("width")), int(ref.get("height")), tuple(m))

    def load(self, ref: SampleRef) -> Sample:
        opts = self.options
        cam = self._camera(ref)
        depth_path = self.path(ref.file("depth"))
        depth = DEPTH_SPEC.check(depth_path, read_hdf5(depth_path)).astype(np.float32)
        if depth.shape != (cam.height, cam.width):
            raise ValueError(
                f"{depth_path}: depth shape {depth.shape}, camera table says {(cam.height, cam.width)} for {ref.scene}"
            )
        color_path = self.path(ref.file("rgb"))
        color = COLOR_SPEC.check(color_path, read_hdf5(color_path))
        if color.shape != (cam.height, cam.width, 3):
            raise ValueError(
                f"{color_path}: colour shape {color.shape}, expected {(cam.height, cam.width, 3)}"
            )
        color = np.asarray(color, dtype=np.float64)  # finite: COLOR_SPEC refuses NaN / inf

        has_geometry = np.isfinite(depth) & (depth > 0)
        entity_path = self.path(ref.file("entity"))
        counters: dict[str, int] = {}
        if entity_path.is_file():
            entity = read_hdf5(entity_path)
            if entity.shape != depth.shape:
                raise ValueError(
                    f"{entity_path}: render_entity_id shape {entity.shape}, expected {depth.shape}"
                )
            entity_ok = entity != -1
            counters["nan_entity_disagree_px"] = int(np.sum(entity_ok != np.isfinite(depth)))
            tonemap_mask, mask_name = entity_ok, "render_entity_id"
            if opts.use_entity_mask:
                has_geometry &= entity_ok
        else:
            tonemap_mask, mask_name = np.isfinite(depth), "finite_depth"
        image, scale = tonemap(color, tonemap_mask)

        if opts.axes == "camera":
            b = cam.pixel_to_ray()
            k = cam.intrinsics()
        elif opts.axes == "rectified":
            k, r = cam.rectification()
            b = r @ cam.pixel_to_ray()
        else:
            raise ValueError(f"hypersim: unknown axes option {opts.axes!r}; expected 'camera' or 'rectified'")
        rays = rays_from_matrix(b, cam.height, cam.width, "corner")
        points = points_from_rays(rays, np.where(has_geometry, depth, 0.0), "ray")
        valid = has_geometry & (points[..., 2] > 0)
        sky = ~has_geometry if opts.no_geometry == "sky" else np.zeros_like(valid)
        counters["tilted_camera_frames"] = int(cam.tilted)
        meta = self.meta(
            ref,
            frame_id=int(ref.get("frame_id")),
            partition=ref.get("partition", ""),
            axes=opts.axes,
            camera_model="tilt-shift" if cam.tilted else "pinhole",
            tilt_deg=cam.tilt_deg() if cam.tilted else 0.0,
            pixel_to_ray=b.tolist(),
            tonemap_scale=float(scale),
            tonemap_mask=mask_name,
            counters=counters,
        )
        return Sample(
            image=image,
            points=points.astype(np.float32),
            valid=valid,
            sky=sky,
            intrinsics=None if k is None else k.astype(np.float32),
            meta=meta,
        )
