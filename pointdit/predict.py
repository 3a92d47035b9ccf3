"""`pointdit predict`: images of any size -> point clouds (PLY), depth pictures and arrays (.npz).

Resize policy (any size, any aspect). The network only ever saw S x S inputs (S = its working resolution), so
every image is *letterboxed*: resized with its aspect kept so that its longer side is S (INTER_AREA when
shrinking, bilinear when enlarging, the training loader's choices), placed in the centre of an S x S square and
the rest of the square filled by reflecting the image (BORDER_REFLECT_101: plausible content, no flat grey
band for the network to explain). Nothing of the image is cropped away. The prediction is cut back to the
image's region and mapped onto the input's pixels with centre-aligned nearest neighbour: input pixel (r, c),
whose centre lies at ((r + 0.5) nh / H, (c + 0.5) nw / W) in the resized image, takes the prediction of the
resized pixel that contains that centre. Every input pixel thus gets a prediction at its own position, and
no point is invented between two surfaces (a 4000 x 3000 photo predicted at 512 repeats each predicted point
over the ~8 x 8 input pixels it covers). Images are read with their EXIF orientation applied (as a viewer
shows them); 16-bit and grey images are converted to 8-bit RGB and alpha is dropped.

Sky and outliers: pixels whose normalised point has norm > 2.9 or is not finite are dropped (sky is trained
onto the radius-3 sphere, paper Sec. 3.4; ``pointdit.model.normalize.filter_prediction``).

Camera frame. The model predicts points up to an unknown scale and 3-D shift (the normalised frame: centroid
0, mean distance 1). For the depth picture and the PLY we recover the shift and the focal length by asking
the points to project onto their pixels through a pinhole with its principal point at the image centre (the
linear least-squares problem of ``recover_camera``, fitted on the unique predicted pixels of the image region);
the scale stays unknown, so depth is in units of the normalised frame's mean distance.

Outputs per image, named after the file (``<parent>_<stem>`` where two inputs share a stem):
``<name>.ply`` (binary, float xyz + uchar rgb, OpenCV camera axes: x right, y down, z forward; one vertex per
kept input pixel, in raster order), ``<name>_depth.png`` (turbo colours, near red, with a labelled colour
bar under a caption naming its unit, relative depth), ``<name>.npz`` (``points`` H x W x 3 normalised,
``mask`` H x W kept pixels = the PLY's vertices, ``camera_points``, ``depth``, ``intrinsics`` 3 x 3 in input
pixels, ``shift``, ``focal``), and one ``predictions.json`` listing them all.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from datakit import check_dataclass, checked
from pointdit.loading import flow_config_from_state, load_model_from_checkpoint, resolve_device
from pointdit.model.flow import FlowConfig, sample
from pointdit.train.batch import image_to_float

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
MAX_NORM = 2.9
CAMERA_FIT_MAX_POINTS = 20000
# plausible focal / half the longer side: fields of view of ~168 down to ~1 degrees
FOCAL_RANGE = (0.1, 100.0)
# Device types on which the sampler runs under bf16 autocast, as `pointdit eval` does (tests add "cpu").
BF16_AUTOCAST_DEVICES: tuple[str, ...] = ("cuda",)


@dataclass
class PredictConfig:
    inputs: list[str]
    checkpoint: str
    out: str  # a directory (created); an existing file there is refused before any work
    steps: int = checked(1, ge=1)
    resolution: int | None = checked(None, ge=1)  # working resolution S; None = the checkpoint's
    init: str = checked("zeros", choices=("zeros", "noise"))
    seed: int = checked(0, ge=0)
    device: str = "auto"
    use_ema: bool = True
    encoder_weights: str | None = None

    def validate(self) -> None:
        """Every field's type and range, and an output directory that can exist: before anything runs."""
        check_dataclass(self)
        out = Path(self.out)
        blocker = next((q for q in (out, *out.parents) if q.exists() and not q.is_dir()), None)
        if blocker is not None:
            what = "is" if blocker == out else f"lies under {blocker}, which is"
            raise ValueError(
                f"--out {out} {what} an existing file, not a directory: name a folder for the outputs"
            )


# --------------------------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------------------------


def collect_images(inputs: list[str]) -> list[Path]:
    """Files as given (any suffix: decoding decides) and, for a folder, its image files (not recursive)."""
    found: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found += sorted(
                q
                for q in p.iterdir()
                if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES and not q.name.startswith(".")
            )
        elif p.exists():
            found.append(p)
        else:
            raise FileNotFoundError(f"no such image or folder: {p}")
    if not found:
        raise FileNotFoundError(f"no images found in {inputs} (looked for {', '.join(IMAGE_SUFFIXES)})")
    return found


def read_image(path: str | Path) -> np.ndarray:
    """uint8 (H, W, 3) RGB with the EXIF orientation applied; ValueError naming the file when it cannot be read."""
    import cv2

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read image {p}: {exc.strerror or exc}") from exc
    if not data:
        raise ValueError(f"cannot read image {p}: the file is empty")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # applies EXIF orientation, 8-bit BGR
    if img is None or img.size == 0:
        raise ValueError(
            f"cannot read image {p}: not a decodable image (truncated, corrupt or unsupported format)"
        )
    return np.ascontiguousarray(img[..., ::-1])


def output_stems(paths: list[Path]) -> list[str]:
    """One output name per input: the file stem, ``<parent>_<stem>`` where stems collide, then a counter."""
    stems = [p.stem for p in paths]
    names = [f"{p.parent.name}_{p.stem}" if stems.count(p.stem) > 1 else p.stem for p in paths]
    out: list[str] = []
    for n in names:
        candidate, k = n, 1
        while candidate in out:
            candidate, k = f"{n}_{k}", k + 1
        out.append(candidate)
    return out


# --------------------------------------------------------------------------------------------------------------
# Letterbox and its inverse
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Letterbox:
    """Where an H x W input sits in the S x S square: rows [top, top + rh), columns [left, left + rw)."""

    top: int
    left: int
    rh: int  # resized height
    rw: int  # resized width
    size: int  # S
    height: int  # input H
    width: int  # input W

    def source_rows(self) -> np.ndarray:
        """Square row of each input row: the resized pixel containing the input pixel's centre."""
        return self.top + _nearest_index(self.height, self.rh)

    def source_cols(self) -> np.ndarray:
        return self.left + _nearest_index(self.width, self.rw)


def _nearest_index(n_out: int, n_src: int) -> np.ndarray:
    """floor((i + 0.5) n_src / n_out) for i < n_out, exactly (integer arithmetic), i.e. centre-aligned nearest."""
    i = np.arange(n_out, dtype=np.int64)
    return np.minimum(((2 * i + 1) * n_src) // (2 * n_out), n_src - 1)


def letterbox(image: np.ndarray, size: int) -> tuple[np.ndarray, Letterbox]:
    """Longer side to ``size`` (aspect kept), centred in a reflect-padded ``size`` x ``size`` square."""
    import cv2

    h, w = image.shape[:2]
    s = size / max(h, w)
    rh, rw = min(size, max(1, round(h * s))), min(size, max(1, round(w * s)))
    if (rh, rw) == (h, w):
        small = np.ascontiguousarray(image)
    else:
        interp = cv2.INTER_AREA if rh < h or rw < w else cv2.INTER_LINEAR
        small = cv2.resize(image, (rw, rh), interpolation=interp)
    top, left = (size - rh) // 2, (size - rw) // 2
    padded = cv2.copyMakeBorder(small, top, size - rh - top, left, size - rw - left, cv2.BORDER_REFLECT_101)
    return padded, Letterbox(top, left, rh, rw, size, h, w)


def unletterbox(pred: np.ndarray, box: Letterbox) -> np.ndarray:
    """A map on the S x S square (S x S or S x S x C) -> the same map on the input's H x W pixels."""
    if pred.shape[:2] != (box.size, box.size):
        raise ValueError(f"unletterbox: expected a {box.size}x{box.size} map, got {pred.shape[:2]}")
    return np.ascontiguousarray(pred[box.source_rows()[:, None], box.source_cols()[None, :]])


# --------------------------------------------------------------------------------------------------------------
# Camera recovery
# --------------------------------------------------------------------------------------------------------------


def recover_camera(
    points: np.ndarray, mask: np.ndarray, principal: tuple[float, float] | None = None
) -> tuple[np.ndarray, float]:
    """Shift c (3,) and focal f (pixels) such that (P + c) projects onto each pixel through a pinhole.

    Pixel (u, v) of column u, row v has its centre at (u + 0.5, v + 0.5); the principal point (cx, cy) defaults
    to the centre of the map. For P = (X, Y, Z) the projection equations
        (u + 0.5 - cx)(Z + c_z) = f X + f c_x,    (v + 0.5 - cy)(Z + c_z) = f Y + f c_y
    are linear in (f, f c_x, f c_y, c_z): solved by least squares on up to 20k masked pixels (exact for points
    of a true pinhole camera). A degenerate or implausible fit (under 8 points, a field of view outside about
    1-168 degrees, most points behind the camera) falls back to no x/y shift and the nearest point at depth 1,
    and returns f = nan.
    """
    h, w = mask.shape
    cx, cy = principal if principal is not None else (w / 2.0, h / 2.0)
    v, u = np.nonzero(mask)
    z_min = float(points[v, u, 2].min()) if u.size else 0.0
    if u.size > CAMERA_FIT_MAX_POINTS:
        pick = np.random.default_rng(0).choice(u.size, CAMERA_FIT_MAX_POINTS, replace=False)
        u, v = u[pick], v[pick]
    p = points[v, u].astype(np.float64)
    if u.size >= 8:
        du, dv = u + 0.5 - cx, v + 0.5 - cy
        n = du.size
        a = np.zeros((2 * n, 4))
        b = np.zeros(2 * n)
        a[:n, 0], a[:n, 1], a[:n, 3], b[:n] = p[:, 0], 1.0, -du, du * p[:, 2]
        a[n:, 0], a[n:, 2], a[n:, 3], b[n:] = p[:, 1], 1.0, -dv, dv * p[:, 2]
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        f, fcx, fcy, cz = (float(x) for x in sol)
        half = max(h, w) / 2.0
        plausible = np.isfinite(sol).all() and FOCAL_RANGE[0] * half <= f <= FOCAL_RANGE[1] * half
        if plausible and np.mean(p[:, 2] + cz > 0) >= 0.5:
            return np.array([fcx / f, fcy / f, cz]), f
    return np.array([0.0, 0.0, 1.0 - z_min]), float("nan")


# --------------------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------------------

_PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY with float xyz and uchar rgb (Open3D, MeshLab and CloudCompare read it)."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    if points.shape[0] != colors.shape[0]:
        raise ValueError(f"write_ply {path}: {points.shape[0]} points but {colors.shape[0]} colours")
    n = points.shape[0]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment PointDiT prediction, OpenCV camera axes (x right, y down, z forward), unknown scale\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.empty(n, dtype=_PLY_DTYPE)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["r"], rec["g"], rec["b"] = colors[:, 0], colors[:, 1], colors[:, 2]
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read back what ``write_ply`` writes (tests, the demo's renders): (N, 3) float32 xyz, (N, 3) uint8 rgb."""
    data = Path(path).read_bytes()
    marker = b"end_header\n"
    if not data.startswith(b"ply\n") or marker not in data:
        raise ValueError(f"{path}: not a PLY file written by pointdit")
    end = data.index(marker) + len(marker)
    header = data[:end].decode("ascii")
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    n = int(next(line.split()[-1] for line in header.splitlines() if line.startswith("element vertex")))
    if len(data) - end < n * _PLY_DTYPE.itemsize:
        raise ValueError(f"{path}: truncated PLY ({len(data) - end} bytes for {n} vertices)")
    rec = np.frombuffer(data[end:], dtype=_PLY_DTYPE, count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], -1), np.stack([rec["r"], rec["g"], rec["b"]], -1)


# The unit of predict's depth: the model's points are up to an unknown scale (the normalised frame), so depth
# is relative, in multiples of the scene's mean distance from the centroid (see the module docstring).
RELATIVE_DEPTH = "relative depth (1 = the scene's mean distance; metric scale unknown)"


def colorbar_caption(unit: str) -> str:
    """The depth picture's caption: the colour bar's unit (``RELATIVE_DEPTH``, or ``m`` for metric depth)."""
    return f"{unit}: near red, far blue" if " " in unit else f"depth in {unit}: near red, far blue"


def depth_with_colorbar(depth: np.ndarray, mask: np.ndarray, unit: str = RELATIVE_DEPTH) -> np.ndarray:
    """Turbo-coloured depth (near red, far blue, dropped pixels black) with a colour bar on the right, its
    values labelled, under a caption naming the unit (``colorbar_caption``, wrapped to the picture's width)."""
    from datakit import colorize, put_text, text_size
    from pointdit.visualize import text_bands

    h, w = depth.shape
    mask = mask & np.isfinite(depth)
    depth = np.where(mask, depth, 0.0)
    lo, hi = (float(v) for v in np.percentile(depth[mask], [1, 99])) if mask.any() else (0.0, 1.0)
    hi = hi if hi > lo else lo + 1e-6
    pic = colorize(-depth, -hi, -lo, mask)  # near = high = red
    bar_w = max(8, w // 30)
    scale = max(0.3, h / 900)
    label_w = text_size("0.000e+00", scale, 1)[0] + 6
    canvas = np.full((h, w + 4 + bar_w + label_w, 3), 255, np.uint8)
    canvas[:, :w] = pic
    bar = np.linspace(-lo, -hi, h)[:, None].repeat(bar_w, 1)  # top: near
    canvas[:, w + 4 : w + 4 + bar_w] = colorize(bar, -hi, -lo)
    text_h = text_size("0", scale, 1)[1]
    for frac in (0.0, 0.5, 1.0):
        y = int(np.clip(frac * (h - 1) + text_h / 2, text_h, h - 2))
        put_text(canvas, f"{lo + frac * (hi - lo):.3g}", (w + 6 + bar_w, y), scale, thickness=1)
    return np.concatenate([text_bands(colorbar_caption(unit), canvas.shape[1]), canvas], 0)


# --------------------------------------------------------------------------------------------------------------
# Prediction
# --------------------------------------------------------------------------------------------------------------


@torch.no_grad()
def predict_image(
    model,
    image: np.ndarray,
    steps: int = 1,
    init: str = "zeros",
    seed: int = 0,
    device: torch.device | str = "cpu",
    flow_cfg: FlowConfig | None = None,
) -> dict:
    """Everything ``run_predict`` writes for one uint8 RGB image, on the input's own pixels.

    Returns ``points`` (H, W, 3) normalised, ``keep`` (norm filter), ``mask`` (kept and in front of the
    recovered camera), ``camera_points``, ``depth``, ``shift``, ``focal`` (input pixels, nan if the fit failed),
    ``intrinsics`` (3, 3) and the ``letterbox``.
    """
    from pointdit.model.normalize import filter_prediction

    device = torch.device(device)
    size = model.grid[0] * model.patch_size
    if model.grid[0] != model.grid[1]:
        raise ValueError(f"predict needs a square working resolution, the model has grid {model.grid}")
    square, box = letterbox(image, size)
    x = image_to_float(torch.from_numpy(square).to(device).permute(2, 0, 1)[None])
    gen = torch.Generator(device=device).manual_seed(int(seed)) if init == "noise" else None
    # bf16 autocast on CUDA as in evaluation (float32 matmuls run at a fraction of the bf16 rate there)
    with torch.autocast(device.type, torch.bfloat16, enabled=device.type in BF16_AUTOCAST_DEVICES):
        out = sample(model, x, steps=steps, init=init, generator=gen, cfg=flow_cfg)
    keep_sq = filter_prediction(out, MAX_NORM)[0].cpu().numpy()
    pred_sq = out[0].permute(1, 2, 0).float().cpu().numpy()

    # the camera is fitted on the image's region of the square, where each predicted point appears once
    region = (slice(box.top, box.top + box.rh), slice(box.left, box.left + box.rw))
    shift, f_resized = recover_camera(pred_sq[region], keep_sq[region])
    points = unletterbox(pred_sq, box).astype(np.float32)
    keep = unletterbox(keep_sq, box)
    camera = (points + shift.astype(np.float32)).astype(np.float32)
    mask = keep & (camera[..., 2] > 0)
    h, w = image.shape[:2]
    fx, fy = f_resized * w / box.rw, f_resized * h / box.rh
    intrinsics = np.array([[fx, 0.0, w / 2.0], [0.0, fy, h / 2.0], [0.0, 0.0, 1.0]], np.float64)
    return {
        "points": points,
        "keep": keep,
        "mask": mask,
        "camera_points": camera,
        "depth": camera[..., 2].copy(),
        "shift": shift,
        "focal": float(np.sqrt(fx * fy)) if np.isfinite(f_resized) else float("nan"),
        "intrinsics": intrinsics,
        "letterbox": box,
    }


def write_outputs(out: Path, name: str, image: np.ndarray, res: dict) -> dict[str, str]:
    """The PLY, depth PNG and .npz of one prediction; returns their paths."""
    from pointdit.visualize import save_png

    m = res["mask"]
    ply, png, npz = out / f"{name}.ply", out / f"{name}_depth.png", out / f"{name}.npz"
    write_ply(ply, res["camera_points"][m], image[m])
    save_png(png, depth_with_colorbar(res["depth"], m))
    np.savez_compressed(
        npz,
        points=res["points"],
        mask=m,
        keep=res["keep"],
        camera_points=res["camera_points"],
        depth=res["depth"],
        shift=res["shift"].astype(np.float64),
        focal=np.float64(res["focal"]),
        intrinsics=res["intrinsics"],
    )
    return {"ply": str(ply), "depth_png": str(png), "npz": str(npz)}


def run_predict(cfg: PredictConfig) -> list[Path]:
    """Predict every image of ``cfg.inputs``; returns the PLY paths. Every input is decoded before the model
    is loaded, so a bad file fails at once (naming all bad files) instead of after minutes of work."""
    cfg.validate()
    images = collect_images(cfg.inputs)
    bad = []
    for p in images:
        try:
            read_image(p)
        except ValueError as exc:
            bad.append(str(exc))
    if bad:
        raise ValueError(f"{len(bad)} of {len(images)} inputs cannot be read:\n  " + "\n  ".join(bad))
    device = resolve_device(cfg.device)
    model, state = load_model_from_checkpoint(
        cfg.checkpoint, cfg.resolution, device, use_ema=cfg.use_ema, encoder_weights=cfg.encoder_weights
    )
    flow_cfg = flow_config_from_state(state)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    written, index = [], []
    for path, name in zip(images, output_stems(images)):
        image = read_image(path)
        res = predict_image(model, image, cfg.steps, cfg.init, cfg.seed, device, flow_cfg)
        files = write_outputs(out, name, image, res)
        written.append(Path(files["ply"]))
        index.append(
            {
                "input": str(path),
                "height": int(image.shape[0]),
                "width": int(image.shape[1]),
                "kept_pixels": int(res["mask"].sum()),
                "focal_px": None if not np.isfinite(res["focal"]) else res["focal"],
                "shift": [float(v) for v in res["shift"]],
                **files,
            }
        )
    meta = {
        "checkpoint": str(cfg.checkpoint),
        "resolution": int(model.grid[0] * model.patch_size),
        "steps": cfg.steps,
        "init": cfg.init,
        "seed": cfg.seed,
        "max_norm": MAX_NORM,
        "images": index,
    }
    (out / "predictions.json").write_text(json.dumps(meta, indent=1))
    return written
