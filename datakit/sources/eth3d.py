"""ETH3D high-resolution multi-view *training* set as a depth benchmark: 454 DSLR images of 13 scenes.

Official layout (one 7z per download, extracted into one tree): ``multi_view_training_dslr_jpg.7z`` gives
``<scene>/images/dslr_images/DSC_*.JPG`` (6048x4032, the *original*, distorted JPEGs) and
``<scene>/dslr_calibration_jpg/{cameras,images}.txt`` (COLMAP text format, THIN_PRISM_FISHEYE camera);
``<scene>_dslr_depth.7z`` gives ``<scene>/ground_truth_depth/dslr_images/DSC_*.JPG`` which, despite the name, is
raw row-major little-endian float32, H x W, +inf = no ground truth (laser-scan projection, occlusion-aware)
(FIRM, eth3d.net documentation / metrics.md sec. 4). The depth folder is named like the JPEG folder and every
loader seen (Marigold, Pi3) pairs it with those JPEGs, so the depth is read as registered to the distorted
images (CORROBORATED). Marigold's tar keeps the two archives under ``rgb/`` and ``depth/<scene>_dslr_depth/``;
both layouts are accepted (the calibration then lives in ``rgb/<scene>/dslr_calibration_jpg/``).

Test list: the packaged copy of Marigold's ``eth3d_filename_list.txt`` (454 rows ``rgb depth``, Marigold paths).

Geometry: depth is **planar z** (INFERRED; Marigold uses it without a camera; an option). Rays come from the
camera of each image (``images.txt`` names its CAMERA_ID): PINHOLE / SIMPLE_PINHOLE are back-projected through K;
THIN_PRISM_FISHEYE (fx fy cx cy k1 k2 p1 p2 k3 k4 sx1 sy1, COLMAP's model) is inverted per pixel (Newton on the
distortion, then the equidistant fisheye), so every pixel gets its exact ray without resampling the image; such
samples have ``intrinsics = None`` (no pinhole K describes them) and the camera in ``meta``. COLMAP pixel centres
are at +0.5: the **corner** convention (FIRM, COLMAP docs).

Valid = finite AND d > 1e-5 (Marigold: inf -> 0, valid = d > 1e-5). Sky: none marked (inf also means occlusion
or scan holes, so it is only invalid).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import camera_rays, corner_k, intrinsics_matrix, pixel_grid, points_from_rays
from datakit.raw.codec_base import read_bytes
from datakit.raw.codecs import read_image_rgb
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._benchmarks import (
    BenchPixelConvention,
    bench_meta,
    check_k,
    range_mask,
    read_split,
    resolve_split,
)
from datakit.sources.base import COUNT, POSITIVE_OR_INF, Check, Discovery, SampleRef, Source

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
N_PARAMS = {"PINHOLE": 4, "SIMPLE_PINHOLE": 3, "THIN_PRISM_FISHEYE": 12}


@dataclass
class Eth3dOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    split: str = ""  # test list: "" = packaged Marigold eth3d_filename_list.txt (454 rows), or a file in that format
    calibration_dir: str = "dslr_calibration_jpg"  # folder in <scene>/ with cameras.txt + images.txt for the listed (distorted) JPEGs (FIRM)
    min_depth: float = 1e-5  # valid iff min_depth < d < max_depth, metres (Marigold ETH3D config; FIRM)
    max_depth: float = math.inf  # upper bound, metres (none in Marigold's protocol)
    pixel_convention: BenchPixelConvention = "corner"  # COLMAP pixel centres at +0.5 (FIRM)
    depth_kind: Literal["z", "ray"] = "z"  # ground-truth depth is planar z (INFERRED)
    undistort_iters: int = 20  # Newton steps inverting THIN_PRISM_FISHEYE (converges to 1e-12 in < 10 for ETH3D)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "min_depth": Check(ge=0, below="max_depth"),
        "max_depth": POSITIVE_OR_INF,
        "undistort_iters": COUNT,
    }


@dataclass(frozen=True)
class Camera:
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@functools.lru_cache(maxsize=64)
def read_cameras(path: str) -> dict[int, Camera]:
    """COLMAP ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: COLMAP cameras.txt not found") from None
    out: dict[int, Camera] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        t = line.split()
        try:
            cid, model, w, h = int(t[0]), t[1], int(t[2]), int(t[3])
            params = tuple(float(v) for v in t[4:])
        except (ValueError, IndexError):
            raise ValueError(f"{path}:{n}: not 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...': {line!r}") from None
        if model in N_PARAMS and len(params) != N_PARAMS[model]:
            raise ValueError(f"{path}:{n}: {model} needs {N_PARAMS[model]} parameters, got {len(params)}")
        out[cid] = Camera(model, w, h, params)
    if not out:
        raise ValueError(f"{path}: no cameras")
    return out


@functools.lru_cache(maxsize=64)
def read_image_cameras(path: str) -> dict[str, int]:
    """COLMAP ``images.txt`` -> {image file name (basename): CAMERA_ID}. Image lines are recognised by their
    shape (``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``), so empty POINTS2D lines do not shift the pairing."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: COLMAP images.txt not found") from None
    out: dict[str, int] = {}
    for line in text.splitlines():
        t = line.split()
        if len(t) != 10 or line.lstrip().startswith("#"):
            continue
        try:
            int(t[0])
            [float(v) for v in t[1:8]]
            cid = int(t[8])
        except ValueError:
            continue
        out[Path(t[9]).name] = cid
    return out


def thin_prism_fisheye_rays(
    params: tuple[float, ...], height: int, width: int, iters: int = 20
) -> np.ndarray:
    """Rays (H, W, 3), z = 1, of COLMAP's THIN_PRISM_FISHEYE camera at every pixel centre (corner convention);
    NaN where the inversion does not converge or the ray is not in front of the camera."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1 = params
    out = np.empty((height, width, 3), dtype=np.float64)
    rows_per_chunk = max(1, 2_000_000 // max(width, 1))  # bounds memory on 24 MP frames
    for r0 in range(0, height, rows_per_chunk):
        r1 = min(height, r0 + rows_per_chunk)
        u, v = pixel_grid(r1 - r0, width, "corner")
        v = v + r0
        xd, yd = (u - cx) / fx, (v - cy) / fy
        a, b = xd.copy(), yd.copy()  # undistorted fisheye coordinates (theta-scaled)
        for _ in range(iters):
            a2, b2, ab = a * a, b * b, a * b
            r2 = a2 + b2
            radial = r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
            d_radial = k1 + r2 * (2 * k2 + r2 * (3 * k3 + r2 * 4 * k4))  # d radial / d r2
            fu = a + a * radial + 2 * p1 * ab + p2 * (r2 + 2 * a2) + sx1 * r2 - xd
            fv = b + b * radial + 2 * p2 * ab + p1 * (r2 + 2 * b2) + sy1 * r2 - yd
            j11 = 1 + radial + 2 * a2 * d_radial + 2 * p1 * b + 6 * p2 * a + 2 * sx1 * a
            j12 = 2 * ab * d_radial + 2 * p1 * a + 2 * p2 * b + 2 * sx1 * b
            j21 = 2 * ab * d_radial + 2 * p2 * b + 2 * p1 * a + 2 * sy1 * a
            j22 = 1 + radial + 2 * b2 * d_radial + 2 * p2 * a + 6 * p1 * b + 2 * sy1 * b
            det = j11 * j22 - j12 * j21
            with np.errstate(divide="ignore", invalid="ignore"):
                da = (j22 * fu - j12 * fv) / det
                db = (-j21 * fu + j11 * fv) / det
            a, b = a - da, b - db
            if np.nanmax(np.abs(da)) < 1e-15 and np.nanmax(np.abs(db)) < 1e-15:
                break
        a2, b2 = a * a, b * b
        r2 = a2 + b2
        radial = r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
        res_u = a + a * radial + 2 * p1 * a * b + p2 * (r2 + 2 * a2) + sx1 * r2 - xd
        res_v = b + b * radial + 2 * p2 * a * b + p1 * (r2 + 2 * b2) + sy1 * r2 - yd
        theta = np.sqrt(r2)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(theta > 1e-12, np.tan(theta) / theta, 1.0)
        bad = ~(np.abs(res_u) < 1e-9) | ~(np.abs(res_v) < 1e-9) | ~(theta < np.pi / 2 - 1e-6)
        x, y = np.where(bad, np.nan, a * scale), np.where(bad, np.nan, b * scale)
        out[r0:r1] = np.stack([x, y, np.ones_like(x)], axis=-1)
    return out


@functools.lru_cache(maxsize=1)
def _cached_fisheye_rays(params: tuple[float, ...], height: int, width: int, iters: int) -> np.ndarray:
    """The rays of the last camera seen: a scene's images share one camera and a shard holds consecutive images
    of one scene, so a worker inverts the distortion once per scene (about 10 s and 0.6 GB at 24 MP)."""
    rays = thin_prism_fisheye_rays(params, height, width, iters)
    rays.setflags(write=False)
    return rays


def read_depth_raw(path: Path, height: int, width: int) -> np.ndarray:
    """ETH3D ground-truth depth: raw row-major little-endian float32, no header; the size must match exactly."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: depth file not found") from None
    except OSError:  # a directory where the file should be, a device, no permission: named with its cause
        data = read_bytes(path)
    want = height * width * 4
    if len(data) != want:
        raise ValueError(
            f"{path}: {len(data)} bytes, expected {want} = {width}x{height} float32 (truncated or another resolution)"
        )
    return np.frombuffer(data, dtype="<f4").reshape(height, width).astype(np.float64)


@register
class Eth3dSource(Source):
    name = "eth3d"
    points_dtype = "float32"  # benchmark ground truth: float16 would lose more than the source's precision
    version = "1"
    description = (
        "ETH3D high-res multi-view training DSLR images (454, 13 scenes): laser depth, COLMAP cameras"
    )
    layout = """\
official archives extracted into one tree:
  <scene>/images/dslr_images/DSC_*.JPG                 original (distorted) JPEGs, 6048x4032
  <scene>/dslr_calibration_jpg/{cameras,images}.txt    COLMAP text (THIN_PRISM_FISHEYE)
  <scene>/ground_truth_depth/dslr_images/DSC_*.JPG     raw float32 H x W, +inf = none
or Marigold's tar (paths as in the split list):
  rgb/<scene>/images/dslr_images/DSC_*.JPG   (+ rgb/<scene>/dslr_calibration_jpg/)
  depth/<scene>_dslr_depth/<scene>/ground_truth_depth/dslr_images/DSC_*.JPG"""
    sky_rule = "none: +inf (no laser ground truth: sky, occlusion, holes) is only invalid"
    Options = Eth3dOptions

    def discover(self) -> Discovery:
        self.check_root()
        split = resolve_split(self.options.split, self.name, self.root)
        marigold = (self.root / "rgb").is_dir()
        refs: list[SampleRef] = []
        for n, cols in read_split(split, 2, 2):
            rgb, depth = Path(cols[0]), Path(cols[1])
            if (
                rgb.parts[0] != "rgb"
                or depth.parts[0] != "depth"
                or len(rgb.parts) != 5
                or len(depth.parts) != 6
            ):
                raise ValueError(
                    f"{split}:{n}: expected Marigold paths rgb/<scene>/images/dslr_images/<name> "
                    f"depth/<scene>_dslr_depth/<scene>/ground_truth_depth/dslr_images/<name>, got {cols}"
                )
            scene = rgb.parts[1]
            if marigold:
                scene_dir = Path("rgb") / scene
            else:
                rgb, depth, scene_dir = Path(*rgb.parts[1:]), Path(*depth.parts[2:]), Path(scene)
            calib = scene_dir / self.options.calibration_dir
            refs.append(
                SampleRef(
                    scene=scene,
                    frame=rgb.stem,
                    camera="dslr",
                    files=(
                        ("rgb", rgb.as_posix()),
                        ("depth", depth.as_posix()),
                        ("cameras", (calib / "cameras.txt").as_posix()),
                        ("images", (calib / "images.txt").as_posix()),
                    ),
                    extra=(("layout", "marigold" if marigold else "official"),),
                )
            )
        refs.sort(key=lambda r: (r.scene, r.frame))
        return Discovery(refs)

    def _camera(self, ref: SampleRef) -> tuple[int, Camera]:
        cams_path = self.path(ref.file("cameras"))
        cams = read_cameras(str(cams_path))
        images_path = self.path(ref.file("images"))
        name = Path(ref.file("rgb")).name
        if images_path.is_file():
            mapping = read_image_cameras(str(images_path))
            if name not in mapping:
                raise ValueError(f"{images_path}: no entry for image {name} (sample {ref.id})")
            cid = mapping[name]
        elif len(cams) == 1:
            cid = next(iter(cams))
        else:
            raise FileNotFoundError(
                f"{images_path}: not found, and {cams_path} has {len(cams)} cameras to choose from"
            )
        if cid not in cams:
            raise ValueError(f"{cams_path}: no camera {cid} (named by images.txt for {name})")
        return cid, cams[cid]

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        cid, cam = self._camera(ref)
        image = read_image_rgb(self.path(ref.file("rgb")))
        if image.shape[:2] != (cam.height, cam.width):
            raise ValueError(
                f"{self.path(ref.file('rgb'))}: image is {image.shape[1]}x{image.shape[0]} but camera {cid} is "
                f"{cam.width}x{cam.height} (sample {ref.id}; a downscaled or undistorted image with this calibration?)"
            )
        depth = read_depth_raw(self.path(ref.file("depth")), cam.height, cam.width)
        valid = range_mask(depth, o.min_depth, o.max_depth)
        if cam.model in PINHOLE_MODELS:
            p = cam.params
            fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if cam.model == "SIMPLE_PINHOLE" else p
            k = corner_k(check_k(ref.file("cameras"), intrinsics_matrix(fx, fy, cx, cy)), o.pixel_convention)
            rays = camera_rays(k, cam.height, cam.width, "corner")
            intrinsics = k.astype(np.float32)
        elif cam.model == "THIN_PRISM_FISHEYE":
            params = list(cam.params)
            # the principal-point shift that expresses this convention as corner (0, +0.5 or -0.5 px)
            shift = corner_k(intrinsics_matrix(1, 1, 0, 0), o.pixel_convention)[0, 2]
            params[2] += shift
            params[3] += shift
            rays = _cached_fisheye_rays(tuple(params), cam.height, cam.width, o.undistort_iters)
            intrinsics = None
        else:
            raise ValueError(f"{self.path(ref.file('cameras'))}: camera model {cam.model} is not supported")
        ray_ok = np.isfinite(rays).all(axis=-1)
        counters = {"eth3d_ray_failed_px": int(np.count_nonzero(valid & ~ray_ok))}
        valid &= ray_ok
        points = points_from_rays(
            np.where(ray_ok[..., None], rays, 1.0),
            np.where(valid, np.asarray(depth, np.float64), 0.0),
            o.depth_kind,
        )
        meta = self.meta(
            ref,
            **bench_meta(
                self.name,
                o.min_depth,
                o.max_depth,
                layout=ref.get("layout"),
                camera_id=cid,
                camera_model=cam.model,
                camera_params=list(cam.params),
                counters=counters,
            ),
        )
        sky = np.zeros(depth.shape, dtype=bool)
        return Sample(image, points, valid, sky, intrinsics, meta).validate()
