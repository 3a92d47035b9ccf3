"""IRS (HKBU-HPML): indoor robotics stereo rendered with Unreal Engine 4 (IRS paper, arXiv 1912.09678);
960x540 pairs with the ground-truth disparity of the LEFT image.

Official layout (FIRM, ``lists/*.list`` of HKBU-HPML/IRS): ``IRSDataset/{Home,Office,Restaurant,Store}/<Scene>[_Dark|
_Night|_NightFall|_NightFall_BL2|_T1|_T2|_BL2|_LensFlares|_Day]/`` holding ``l_XXXXX.png`` / ``r_XXXXX.png`` (left /
right RGB, possibly RGBA), ``d_XXXXX.exr`` (disparity of the left image) and ``n_XXXXX.exr`` (normals). Newer lists
pad ids to 5 digits (``l_00001.png``), the v1 lists do not (``l_837.png``); both are accepted. Lighting variants are
separate folders and become separate scenes (the scene id is the folder path, e.g. ``Home/ArchVizInterior03Data_Dark``).

Encoding: ``d_*.exr`` is **disparity in pixels**, a single-channel float EXR (the official reader reads channel
``G`` when there is one channel; the name is taken from the file unless ``disparity_channel`` is set).
Depth is **planar z** = ``baseline * focal / disparity`` with focal 480 px (fx = fy) and baseline 0.1 m "for most of
the data" (FIRM: dataset README and the author's answer in blackjack2015/IRS#2), i.e. z = 48 / disp metres.
disp <= 0 or non-finite -> invalid; z > ``max_depth_m`` (200 m, CUT3R's cut, SINGLE) -> invalid.

Baseline per folder: folders whose name carries ``_BL2`` very probably use a different baseline; nothing states
its value (UNVERIFIED, datasets.md sec. 9). ``baseline_by_suffix`` maps a folder-name token to a baseline
(default ``_BL2=0.2``, i.e. "baseline 2x"), ``exclude_suffixes`` drops such folders instead. A check on real data:
if a scene and its ``_BL2`` twin share camera paths, ``disparity_ratio(root, "Home/X", "Home/X_BL2")`` returns
the median per-pixel disparity ratio of their common frames, which equals the baseline ratio (2.0 for 0.2 m).

Intrinsics: fx = fy = 480 (FIRM); cx, cy are undocumented (issue #7 unanswered; UNVERIFIED). Default: a centred
camera, cx = W/2, cy = H/2 in the corner convention (what a symmetric Unreal frustum gives). CUT3R uses
cx = W//2 = 480 with integer pixel centres, which is 0.5 px off that; ``pixel_convention=int-centre`` reproduces it
(``cx``/``cy`` default to W/2, H/2 in whichever convention is chosen).

Stereo: only the left view has geometry (there is no right disparity in the official lists), so every sample is
the left camera; the right RGB is not a sample.

Sky: indoor scenes, no sky (``sky`` is all False; far pixels seen through windows stay valid up to the cap).

Sources: HKBU-HPML/IRS (README.md, dataloader/IRSLoader.py, dataloader/EXRloader.py, lists/*.list); issues
blackjack2015/IRS#2, #7; CUT3R/CUT3R datasets_preprocess/preprocess_irs.py, src/dust3r/datasets/irs.py.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datakit.geometry import PixelConvention, intrinsics_matrix, points_from_depth, to_corner_intrinsics
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import exr_channels, read_exr_channel, read_png_rgb
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources.base import FINITE, POSITIVE, POSITIVE_OR_INF, Discovery, Excluded, SampleRef, Source

_DISP_RE = re.compile(r"^d_(\d+)\.exr$")
DISP_SPEC = ArraySpec(  # checked after every decode (datakit.raw.arrayspec)
    "IRS disparity",
    kinds="f",
    finite_range=(-1e4, 1e4),  # |disparity| beyond 10^4 px (z < 5 mm at f*B = 48) is no rendered scene
    nan_ok=True,
    posinf_ok=True,
    neginf_ok=True,
    doc="float EXR disparity in pixels of the 960-px left image, <= 0 or non-finite = no depth",
)


@dataclass
class IRSOptions:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    focal_px: float = 480.0  # fx = fy in pixels at 960x540 (FIRM: README, IRSLoader.py fx = fy = 480)
    baseline_m: float = 0.1  # stereo baseline in metres "for most of the data" (FIRM: README, author in issue #2)
    baseline_by_suffix: tuple[str, ...] = ("_BL2=0.2",)  # TOKEN=metres for folders whose name has that _-token (UNVERIFIED: _BL2 baseline undocumented, 0.2 assumed)
    exclude_suffixes: tuple[str, ...] = ()  # folder-name tokens to skip entirely (e.g. _BL2 while its baseline is unverified); listed as excluded
    cx: float | None = None  # principal point x in pixels (in pixel_convention); None = W/2 (UNVERIFIED: undocumented, issue #7)
    cy: float | None = None  # principal point y in pixels (in pixel_convention); None = H/2 (UNVERIFIED)
    pixel_convention: PixelConvention = "corner"  # convention of cx, cy (UNVERIFIED; corner + W/2 = centred camera; int-centre = CUT3R's reading)
    disparity_channel: str | None = None  # EXR channel of d_*.exr; None = the only channel, else G (SINGLE: official reader reads G)
    max_depth_m: float | None = 200.0  # depth beyond this -> invalid (CUT3R's cut, SINGLE); None = no cap
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "focal_px": POSITIVE,
        "baseline_m": POSITIVE,
        "cx": FINITE,
        "cy": FINITE,
        "max_depth_m": POSITIVE_OR_INF,
    }


def _tokens_match(folder: str, token: str) -> bool:
    """``token`` (e.g. "_BL2") is one of the ``_``-separated parts of the folder name (at the end or before another)."""
    return folder.endswith(token) or (token + "_") in folder


def parse_baselines(entries: tuple[str, ...]) -> list[tuple[str, float]]:
    """``("_BL2=0.2", ...)`` -> ``[("_BL2", 0.2), ...]``, longest token first (so the most specific wins)."""
    out: list[tuple[str, float]] = []
    for entry in entries:
        token, sep, value = str(entry).partition("=")
        token = token.strip()
        try:
            baseline = float(value)
        except ValueError:
            baseline = float("nan")
        if not sep or not token or not np.isfinite(baseline) or baseline <= 0:
            raise ValueError(
                f"irs: baseline_by_suffix entry {entry!r} must look like TOKEN=METRES with a positive value, "
                "e.g. _BL2=0.2"
            )
        out.append((token, baseline))
    return sorted(out, key=lambda tv: -len(tv[0]))


@register
class IRSSource(Source):
    name = "irs"
    version = "1"
    description = (
        "IRS indoor stereo: left-view float EXR disparity -> planar z = f*B/disp, f = 480 px, B = 0.1 m"
    )
    layout = """<src>/[IRSDataset/]{Home,Office,Restaurant,Store}/<Scene>[_Dark|_Night|_BL2|...]/
    l_<id>.png        left RGB (may be RGBA), id 5-digit padded (l_00001) or unpadded (l_837)
    r_<id>.png        right RGB (not a sample: no right disparity)
    d_<id>.exr        disparity of the left image in pixels, single-channel float EXR
    n_<id>.exr        normals (unused)
(any folder below <src> that holds d_*.exr files is a scene; its path relative to <src> is the scene id)"""
    sky_rule = "indoor: no sky; disparity <= 0 or non-finite, or depth > max_depth_m, is invalid"
    Options = IRSOptions

    def __init__(self, root: str | Path, options: Any = None, **overrides: Any) -> None:
        super().__init__(root, options, **overrides)
        self._baselines = parse_baselines(tuple(self.options.baseline_by_suffix))
        if self.options.focal_px <= 0 or self.options.baseline_m <= 0:
            raise ValueError(f"irs: focal_px and baseline_m must be positive, got {self.options}")

    def baseline_for(self, scene: str) -> float:
        """Baseline (m) of a scene folder: the first matching ``baseline_by_suffix`` token, else ``baseline_m``."""
        folder = scene.rstrip("/").rsplit("/", 1)[-1]
        for token, baseline in self._baselines:
            if _tokens_match(folder, token):
                return baseline
        return float(self.options.baseline_m)

    def discover(self) -> Discovery:
        self.check_root()
        refs: list[SampleRef] = []
        excluded: list[Excluded] = []
        for dirpath, dirnames, filenames in os.walk(self.root, followlinks=True):
            # a directory named like a disparity file is a sample (it fails on load), not a folder to enter
            frames = filenames + [d for d in dirnames if _DISP_RE.match(d)]
            dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and not _DISP_RE.match(d))
            ids = sorted((m.group(1) for m in map(_DISP_RE.match, frames) if m), key=lambda s: (int(s), s))
            if not ids:
                continue
            scene = Path(dirpath).relative_to(self.root).as_posix()
            folder = Path(dirpath).name
            skip = [t for t in self.options.exclude_suffixes if _tokens_match(folder, t)]
            for fid in ids:
                files = (("depth", _join(scene, f"d_{fid}.exr")), ("rgb", _join(scene, f"l_{fid}.png")))
                if skip:
                    excluded.append(
                        Excluded(files[0][1], f"folder token {skip[0]} excluded by option exclude_suffixes")
                    )
                    continue
                refs.append(SampleRef(scene=scene, frame=fid, camera="left", files=files))
        refs.sort(key=lambda r: (r.scene, int(r.frame), r.frame))
        return Discovery(refs=refs, excluded=excluded)

    def read_disparity(self, path: Path) -> np.ndarray:
        """Disparity (H, W) float32 from a d_*.exr file, channel per ``disparity_channel``."""
        channel = self.options.disparity_channel
        if channel is None:
            names = exr_channels(path)
            channel = names[0] if len(names) == 1 else "G"
        return DISP_SPEC.check(path, read_exr_channel(path, channel))

    def load(self, ref: SampleRef) -> Sample:
        opts = self.options
        depth_path, rgb_path = self.path(ref.file("depth")), self.path(ref.file("rgb"))
        disp = self.read_disparity(depth_path).astype(np.float64)
        image = read_png_rgb(rgb_path)
        h, w = disp.shape
        if image.shape[:2] != (h, w):
            raise ValueError(
                f"sample {ref.id}: RGB {rgb_path} is {image.shape[1]}x{image.shape[0]} but disparity {depth_path} "
                f"is {w}x{h}"
            )
        baseline = self.baseline_for(ref.scene)
        ok = np.isfinite(disp) & (disp > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(ok, opts.focal_px * baseline / np.where(ok, disp, 1.0), 0.0)
        valid = ok & np.isfinite(z) & (z > 0)
        if opts.max_depth_m is not None:
            valid &= z <= opts.max_depth_m
        cx = w / 2.0 if opts.cx is None else float(opts.cx)
        cy = h / 2.0 if opts.cy is None else float(opts.cy)
        k = to_corner_intrinsics(
            intrinsics_matrix(opts.focal_px, opts.focal_px, cx, cy), opts.pixel_convention
        )
        points = points_from_depth(z, valid, k, "z")
        return Sample(
            image=image,
            points=points,
            valid=valid,
            sky=np.zeros((h, w), dtype=bool),
            intrinsics=k.astype(np.float32),
            meta=self.meta(ref, baseline_m=baseline, focal_px=float(opts.focal_px)),
        ).validate()


def _join(scene: str, name: str) -> str:
    return name if scene in ("", ".") else f"{scene}/{name}"


def disparity_ratio(root: str | Path, folder: str, other: str, max_frames: int = 20) -> float:
    """Median of ``disp(other) / disp(folder)`` over the frame ids both folders share (up to ``max_frames``).

    A diagnostic for the unverified ``_BL2`` baseline: if the two folders render the same camera path with
    different baselines, the ratio is the baseline ratio. NaN when no common frame exists.
    """
    root = Path(root)
    src = IRSSource(root)

    def ids(rel: str) -> set[str]:
        return {m.group(1) for m in map(_DISP_RE.match, os.listdir(root / rel)) if m}

    common = sorted(ids(folder) & ids(other), key=lambda s: (int(s), s))[:max_frames]
    ratios: list[np.ndarray] = []
    for fid in common:
        a = src.read_disparity(root / folder / f"d_{fid}.exr").astype(np.float64)
        b = src.read_disparity(root / other / f"d_{fid}.exr").astype(np.float64)
        if a.shape != b.shape:
            continue
        ok = np.isfinite(a) & np.isfinite(b) & (a > 0) & (b > 0)
        ratios.append(b[ok] / a[ok])
    if not ratios:
        return float("nan")
    return float(np.median(np.concatenate(ratios)))
