"""Shared pieces of the seven evaluation-benchmark converters (NYUv2, KITTI, DIODE, ETH3D, HAMMER, iBims-1, Booster).

What they have in common is the evaluation protocol, not the file formats: an official list of test samples, a
valid-depth range, extra masks (crops, transparent objects) folded into ``valid`` (never cropped away, so the
point map keeps the full image), calibration files in one of three pixel conventions, and the flags the evaluator
needs in ``meta`` (which benchmarks get boundary-F1, which range was applied).
"""

from __future__ import annotations

import functools
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np

from datakit.geometry import intrinsics_matrix

# Where pixel (row r, col c) has its centre, as a calibration file means it:
#   "corner":     (c + 0.5, r + 0.5)  COLMAP (ETH3D), renderers, K with cx = W/2 for a centred camera
#   "int-centre": (c, r)              Bouguet/OpenCV-style zero-based pixel centres
#   "one-based":  (c + 1, r + 1)      MATLAB indexing: K used with meshgrid(1:W, 1:H) (NYU toolbox, KITTI devkit)
BenchPixelConvention = Literal["corner", "int-centre", "one-based"]

#: benchmarks on which the paper reports boundary F1 (dense, sharp laser / rendered / stereo GT)
BF1_BENCHMARKS = frozenset({"hammer", "ibims1", "booster"})

#: benchmark name -> packaged split file (datakit/splits/<name>.txt, copied from prs-eth/Marigold data_split/)
PACKAGED_SPLITS = {"nyuv2": "nyuv2.txt", "kitti": "kitti.txt", "diode": "diode.txt", "eth3d": "eth3d.txt"}


# --- split lists --------------------------------------------------------------------------------------------


def packaged_split(name: str) -> Path:
    """Path of the split list shipped inside the package for benchmark ``name``."""
    if name not in PACKAGED_SPLITS:
        raise KeyError(f"no packaged split list for {name!r}; have {sorted(PACKAGED_SPLITS)}")
    path = Path(os.fspath(resources.files("datakit").joinpath("splits", PACKAGED_SPLITS[name])))
    if not path.is_file():
        raise FileNotFoundError(
            f"packaged split list {path} is missing: the datakit install lacks its package data "
            f"(pyproject [tool.setuptools.package-data] datakit = ['splits/*.txt']); pass split=<file> instead"
        )
    return path


def resolve_split(value: str, name: str, root: Path) -> Path:
    """The split file an option names: "" -> the packaged list; a relative path is tried against the working
    directory first, then the raw root (so ``split=my_list.txt`` works from either)."""
    if not value:
        return packaged_split(name)
    p = Path(value).expanduser()
    if p.is_absolute() or p.exists():
        return p
    return root / p


def read_split(path: Path, min_cols: int, max_cols: int | None = None) -> list[tuple[int, list[str]]]:
    """(line number, whitespace-split columns) of each non-empty, non-comment line; a malformed line raises
    naming the file and line (a wrong split file must not silently shrink the benchmark)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"split list {path} not found") from None
    rows: list[tuple[int, list[str]]] = []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cols = s.split()
        if len(cols) < min_cols or (max_cols is not None and len(cols) > max_cols):
            want = f"{min_cols}" if max_cols == min_cols else f"{min_cols}..{max_cols or 'any'}"
            raise ValueError(f"{path}:{n}: expected {want} columns, got {len(cols)}: {s!r}")
        rows.append((n, cols))
    if not rows:
        raise ValueError(f"split list {path} has no entries")
    return rows


# --- intrinsics ---------------------------------------------------------------------------------------------
def parse_floats(path: Path, text: str) -> list[float]:
    """All numbers of a small calibration text (commas, semicolons, brackets and whitespace separate them)."""
    cleaned = text
    for ch in ",;[]()":
        cleaned = cleaned.replace(ch, " ")
    try:
        return [float(t) for t in cleaned.split()]
    except ValueError:
        raise ValueError(f"{path}: calibration file is not numeric: {text[:80]!r}") from None


@functools.lru_cache(maxsize=256)
def read_k_text(path: str) -> np.ndarray:
    """A pinhole K from a small calibration text: fx fy cx cy (4 numbers) or the 3x3 matrix (9), checked."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: calibration file not found") from None
    v = parse_floats(p, text)
    if len(v) == 4:
        return check_k(p, intrinsics_matrix(*v))
    if len(v) == 9:
        return check_k(p, np.array(v, dtype=np.float64).reshape(3, 3))
    raise ValueError(f"{path}: expected fx fy cx cy or a 3x3 matrix (9 numbers), got {len(v)} numbers")


def check_k(path: Path | str, k: np.ndarray) -> np.ndarray:
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"{path}: not a pinhole intrinsics matrix: {np.asarray(k).tolist()}")
    return k


# --- masks and geometry -------------------------------------------------------------------------------------


def range_mask(depth: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    """Marigold's/ZoeDepth's validity test: min < d < max (both strict), finite."""
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > min_depth) & (d < max_depth)


def box_mask(hw: tuple[int, int], box: tuple[int, ...], what: str, sample: str) -> np.ndarray:
    """True inside ``box`` = (top, bottom, left, right), 0-based, end-exclusive."""
    if len(box) != 4:
        raise ValueError(f"{what} must be 4 integers (top, bottom, left, right), got {box}")
    top, bottom, left, right = (int(v) for v in box)
    h, w = hw
    if not (0 <= top < bottom <= h and 0 <= left < right <= w):
        raise ValueError(
            f"sample {sample}: {what} {box} does not fit the {h}x{w} image (the default is for the official "
            f"resolution; set the option for other sizes, or an empty value to disable it)"
        )
    m = np.zeros(hw, dtype=bool)
    m[top:bottom, left:right] = True
    return m


def check_same_hw(sample: str, **arrays: np.ndarray) -> tuple[int, int]:
    """All arrays share one (H, W); the error names the sample and every shape."""
    shapes = {name: tuple(a.shape[:2]) for name, a in arrays.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"sample {sample}: resolutions differ: {shapes}")
    return next(iter(shapes.values()))  # type: ignore[return-value]


# --- meta ---------------------------------------------------------------------------------------------------


def depth_range_meta(min_depth: float, max_depth: float) -> list[float | None]:
    """JSON-safe [min, max]; an infinite bound becomes null."""
    return [None if math.isinf(v) else float(v) for v in (min_depth, max_depth)]


def bench_meta(benchmark: str, min_depth: float, max_depth: float, **extra: Any) -> dict[str, Any]:
    """The evaluation flags every benchmark sample carries (see metrics.md sec. 4)."""
    bf1 = benchmark in BF1_BENCHMARKS
    out: dict[str, Any] = {
        "benchmark": benchmark,
        "bf1": bf1,
        "has_sharp_boundary": bf1,
        "metric_depth": True,
        "depth_range": depth_range_meta(min_depth, max_depth),
    }
    out.update(extra)
    return out


def rel(root: Path, p: Path) -> str:
    return Path(os.path.relpath(p, root)).as_posix()
