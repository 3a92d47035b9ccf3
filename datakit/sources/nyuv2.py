"""NYU Depth V2, labeled subset: the 654 official test images (Eigen split), evaluation benchmark.

Official layout: one MATLAB v7.3 (HDF5) file ``nyu_depth_v2_labeled.mat`` with ``images`` (480x640x3xN uint8 RGB),
``depths`` (colourisation-filled depth, metres), ``rawDepths`` (raw Kinect depth projected into the RGB camera,
metres, 0 = missing) and ``scenes`` (cell of scene names), plus ``splits.mat`` (``testNdxs``: 654 one-based
indices) (FIRM, NYU toolbox / metrics.md sec. 4). Marigold's extraction of the same file is accepted too:
``test/<scene>/rgb_XXXX.png`` (RGB), ``depth_XXXX.png`` (raw depth, uint16 millimetres) and ``filled_XXXX.png``
(filled depth, uint16 mm), where XXXX is the one-based index into the .mat (CORROBORATED, Marigold
``nyu_dataset.py`` divides by 1000; index = the .mat column, checked against ``scenes`` when the .mat is read).

The BTS layout (cleinc/bts ``extract_official_train_test_set_from_mat.py``, reused by many later works, Metric3D
among them per issue reports) is accepted too: ``<base>/<sceneType>/rgb_XXXXX.jpg`` + ``sync_depth_XXXXX.png``
where ``<base>`` is ``--src``, ``--src/official_splits/test`` or ``--src/test``. Facts from that script (FIRM): XXXXX
is the **zero-based** image index (0-based ``enumerate`` of the .mat, so BTS ``rgb_00000`` = Marigold ``rgb_0001``;
checked: the 654 BTS test names are exactly Marigold's indices minus one), the folder is the ``sceneTypes`` entry
(``kitchen``, not ``kitchen_0004``), the PNG is ``rawDepths * 1000`` cast to uint16 (millimetres, truncated, 0 =
missing: raw depth only, there is no filled map) and the JPEG has a black 7-px border (outside the Eigen crop);
BTS's loader divides by 1000 (``png_depth_scale`` 0.001 applies unchanged). With the packaged (Marigold) list an
image is found by its index in any scene-type folder, and the folder must be the scene's type (``check_scene``);
a split in BTS's own format (``nyudepthv2_test_files_with_gt.txt``: ``rgb depth focal`` rows) is read as well.

Test list: the packaged copy of Marigold's ``filename_list_test.txt`` (654 rows ``rgb depth filled``), or any file
in that format (``split=``), or a ``splits.mat`` (its ``testNdxs``). With the .mat layout the index and scene come
from each row's ``rgb_XXXX`` name and folder; a listed index beyond the file, or whose scene disagrees with the
.mat's ``scenes`` (``check_scene``; a trailing part letter such as ``a`` is ignored), fails that sample (wrong
index base or wrong file).

Depth: planar z (Kinect depth, FIRM). Evaluated on the **raw** depth by default (Marigold), ``depth=filled`` for
the filled maps many works use instead (say which). Valid = 1e-3 < d < 10 m (Marigold ``config/dataset_depth``)
AND the Eigen crop rows 45:471, cols 41:601 (0-based, end-exclusive; the white border of the RGB frames lies
outside it). The crop is applied **as an invalid mask** (Marigold's ``eigen_valid_mask``), the image is not cut.

Intrinsics: not in the data; the NYU toolbox ``camera_params.m`` RGB camera fx 518.8579, fy 519.4696,
cx 325.5824, cy 253.7362 (CORROBORATED, toolbox / metrics.md). Pixel convention: the toolbox unprojects with
``meshgrid(1:640, 1:480)`` and projected the raw depth into the RGB frame with the same one-based indexing, so
the numbers are read as **one-based** (pixel centre of 0-based column c at c + 1) (INFERRED; an option).

Sky: indoor, none. Options: every inferred fact above (``pixel_convention``, ``depth``, range, crop, K).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import h5py
import numpy as np

from datakit.geometry import corner_k, intrinsics_matrix, points_from_depth
from datakit.raw.arrayspec import ArraySpec
from datakit.raw.codecs import read_mat, read_png_rgb, read_png_u16, require_file
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources._benchmarks import (
    BenchPixelConvention,
    bench_meta,
    box_mask,
    check_same_hw,
    range_mask,
    read_split,
    rel,
    resolve_split,
)
from datakit.sources.base import FINITE, POSITIVE, POSITIVE_OR_INF, Check, Discovery, SampleRef, Source

LABELED_MAT = "nyu_depth_v2_labeled.mat"
_INDEX = re.compile(r"rgb_(\d+)\.png$")
_BTS_INDEX = re.compile(r"rgb_(\d{5})\.jpg$")  # BTS names: zero-based, five digits
_BTS_BASES = (".", "official_splits/test", "test")
_SCENE_NUMBER = re.compile(r"_\d+[a-z]?$")  # kitchen_0004a -> kitchen (the scene type)
DEPTH_SPEC = ArraySpec(
    "NYUv2 depth (metres)",
    kinds="f",
    finite_range=(1e-3, 20.0),
    doc="Kinect depth in metres (.mat) or uint16 millimetres (PNG), 0 = missing, at most ~10 m",
)
_PART = re.compile(r"(?<=\d)[a-z]$")


@dataclass
class NYUv2Options:
    # one field per line with its source comment (the formatter would split them)
    # fmt: off
    split: str = ""  # test list: "" = packaged Marigold list (654 rows), a .txt in that format, or a splits.mat (testNdxs)
    layout: Literal["auto", "mat", "png", "bts"] = "auto"  # auto: the .mat at the root, else BTS's rgb_XXXXX.jpg if found, else Marigold's PNGs
    depth: Literal["raw", "filled"] = "raw"  # raw Kinect depth (Marigold's protocol) or the colourisation-filled maps
    min_depth: float = 1e-3  # valid iff min_depth < d < max_depth, metres (Marigold nyu config; FIRM)
    max_depth: float = 10.0  # upper bound of valid depth, metres (Marigold nyu config; FIRM)
    eigen_crop: tuple[int, ...] = (45, 471, 41, 601)  # Eigen crop (top, bottom, left, right), 0-based end-exclusive, for 480x640, applied as an invalid mask (Marigold); empty = off
    fx: float = 518.8579  # RGB focal x, px (NYU toolbox camera_params.m; CORROBORATED)
    fy: float = 519.4696  # RGB focal y, px (NYU toolbox; CORROBORATED)
    cx: float = 325.5824  # RGB principal point x, px (NYU toolbox; CORROBORATED)
    cy: float = 253.7362  # RGB principal point y, px (NYU toolbox; CORROBORATED)
    pixel_convention: BenchPixelConvention = "one-based"  # of fx..cy: the toolbox indexes pixels from 1 (INFERRED)
    png_depth_scale: float = 0.001  # metres per unit of Marigold's depth/filled and BTS's sync_depth PNGs: millimetres (CORROBORATED; BTS writes raw * 1000)
    depth_kind: Literal["z", "ray"] = "z"  # Kinect depth is planar z (FIRM)
    check_scene: bool = True  # .mat layout: the split row's scene must match the .mat's scenes entry (a trailing a/b/c part letter ignored)
    # fmt: on
    checks = {  # allowed values (datakit.sources.base.Check)
        "min_depth": Check(ge=0, below="max_depth"),
        "max_depth": POSITIVE_OR_INF,
        "eigen_crop": Check(ge=0, lengths=(0, 4)),  # empty = off
        "fx": POSITIVE,
        "fy": POSITIVE,
        "cx": FINITE,
        "cy": FINITE,
        "png_depth_scale": POSITIVE,
    }


def _mat_scene(f: h5py.File, index0: int) -> str | None:
    """Scene name of 0-based image ``index0`` from the ``scenes`` cell array (None if the file has none)."""
    if "scenes" not in f:
        return None
    refs = f["scenes"][()]
    ref = refs.flat[index0]
    chars = np.asarray(f[ref][()]).ravel()
    return "".join(chr(int(c)) for c in chars)


def _same_scene(a: str, b: str) -> bool:
    """Scene names equal up to a trailing part letter (raw NYU scenes come as kitchen_0004a, _0004b, ...)."""
    return _PART.sub("", a) == _PART.sub("", b)


def _open_mat(path: Path) -> h5py.File:
    require_file(path)  # names the real cause: missing, a directory, a dangling link
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise ValueError(
            f"{path}: cannot open as MATLAB v7.3 / HDF5 (truncated or not the labeled .mat): {e}"
        ) from e


@register
class NYUv2Source(Source):
    name = "nyuv2"
    points_dtype = "float32"  # benchmark ground truth: float16 would lose more than the source's precision
    version = "1"
    description = (
        "NYU Depth V2 labeled test set (654, Eigen split): Kinect raw or filled depth, Eigen-crop mask; "
        "layouts: the official .mat, Marigold's PNGs, BTS/Metric3D's rgb_XXXXX.jpg + sync_depth_XXXXX.png"
    )
    layout = """\
either the official MATLAB files:
  nyu_depth_v2_labeled.mat        v7.3: images 480x640x3xN, depths / rawDepths (m), scenes
  splits.mat                      (only if split=splits.mat) testNdxs, one-based
or Marigold's extraction (paths as in the split list):
  test/<scene>/rgb_XXXX.png       RGB; XXXX = one-based index into the .mat
  test/<scene>/depth_XXXX.png     raw depth, uint16 mm (0 = missing)
  test/<scene>/filled_XXXX.png    filled depth, uint16 mm
or the BTS / Metric3D extraction (under <src>, <src>/official_splits/test or <src>/test):
  <sceneType>/rgb_XXXXX.jpg       RGB; XXXXX = ZERO-based index into the .mat (rgb_00000 = Marigold rgb_0001)
  <sceneType>/sync_depth_XXXXX.png   raw depth, uint16 mm (rawDepths x 1000; 0 = missing; no filled depth)"""
    sky_rule = (
        "none (indoor); missing Kinect depth (0) and pixels outside the Eigen crop / 1e-3..10 m are invalid"
    )
    Options = NYUv2Options

    def _layout(self) -> str:
        if self.options.layout != "auto":
            return self.options.layout
        if (self.root / LABELED_MAT).exists():
            return "mat"
        return "bts" if self._bts_files() else "png"

    def _bts_files(self) -> dict[int, str]:
        """Zero-based index -> root-relative folder of every BTS ``rgb_XXXXX.jpg`` (scene-type folders)."""
        found: dict[int, str] = {}
        for base in _BTS_BASES:
            for folder in sorted(p for p in (self.root / base).glob("*/") if p.is_dir()):
                for f in sorted(folder.glob("rgb_*.jpg")):
                    m = _BTS_INDEX.search(f.name)
                    if m:
                        found.setdefault(int(m.group(1)), rel(self.root, folder))
            if found:
                return found
        return found

    def _bts_ref_files(self, scene: str, index: int, bts: dict[int, str]) -> tuple[tuple[str, str], ...]:
        if self.options.depth != "raw":
            raise ValueError(
                "nyuv2: the BTS layout holds raw depth only (sync_depth = rawDepths x 1000); use depth=raw"
            )
        i0 = index - 1  # BTS names are zero-based
        folder = bts.get(i0, _SCENE_NUMBER.sub("", scene))  # not on disk: the expected place, fails at load
        return (("rgb", f"{folder}/rgb_{i0:05d}.jpg"), ("depth", f"{folder}/sync_depth_{i0:05d}.png"))

    def _entries(self) -> list[tuple[str, int, tuple[str, str, str] | None]]:
        """(scene, one-based index, (rgb, depth, filled) paths or None) per listed test image."""
        split = resolve_split(self.options.split, self.name, self.root)
        if split.suffix.lower() == ".mat":
            ndx = np.asarray(read_mat(split, "testNdxs")).ravel()
            mat = self.root / LABELED_MAT
            out = []
            with _open_mat(mat) as f:
                for i in ndx:
                    i = int(i)
                    n = f["images"].shape[0]
                    scene = _mat_scene(f, i - 1) if 1 <= i <= n else None
                    out.append((scene or "unknown", i, None))
            return out
        out = []
        for n, cols in read_split(split, 3, 3):
            m = _INDEX.search(cols[0])
            bts = _BTS_INDEX.search(cols[0])
            if m is None and bts is None:
                raise ValueError(
                    f"{split}:{n}: rgb path {cols[0]!r} ends in neither rgb_<index>.png (Marigold) nor "
                    "rgb_<5-digit index>.jpg (BTS)"
                )
            scene = Path(cols[0]).parent.name
            if bts is not None:  # BTS's list: zero-based names, scene-type folders, (rgb, depth, focal) rows
                out.append((scene, int(bts.group(1)) + 1, None))
            else:
                out.append((scene, int(m.group(1)), (cols[0], cols[1], cols[2])))  # type: ignore[union-attr]
        return out

    def discover(self) -> Discovery:
        self.check_root()
        layout = self._layout()
        refs: list[SampleRef] = []
        hw = None
        if layout == "mat" and (self.root / LABELED_MAT).is_file():
            try:
                with h5py.File(self.root / LABELED_MAT, "r") as f:
                    _, _, w, h = f["images"].shape
                    hw = (int(h), int(w))
            except (OSError, KeyError, ValueError):
                hw = None  # a broken file fails each sample at load, with the reason
        bts = self._bts_files() if layout == "bts" else {}
        if layout == "bts" and not bts:
            raise FileNotFoundError(
                f"{self.name}: layout=bts but no <sceneType>/rgb_XXXXX.jpg under {self.root} "
                f"(or {', '.join(b for b in _BTS_BASES if b != '.')} below it). Expected layout:\n{self.layout}"
            )
        for scene, index, paths in self._entries():
            frame = f"{index:04d}"
            if layout == "mat":
                files: tuple[tuple[str, str], ...] = (("mat", LABELED_MAT),)
            elif layout == "bts":
                files = self._bts_ref_files(scene, index, bts)
            else:
                if paths is None:
                    raise ValueError(
                        "a splits.mat split needs the .mat layout (Marigold's PNGs are named by path)"
                    )
                rgb, depth, filled = paths
                files = (("rgb", rgb), ("depth", depth if self.options.depth == "raw" else filled))
            refs.append(
                SampleRef(
                    scene=scene, frame=frame, camera="rgb", files=files, hw=hw, extra=(("index", index),)
                )
            )
        refs.sort(key=lambda r: (int(r.get("index")), r.scene))
        return Discovery(refs)

    def _load_mat(self, ref: SampleRef) -> tuple[np.ndarray, np.ndarray]:
        path = self.path(ref.file("mat"))
        index = int(ref.get("index"))
        key = "rawDepths" if self.options.depth == "raw" else "depths"
        with _open_mat(path) as f:
            for k in ("images", key):
                if k not in f:
                    raise ValueError(f"{path}: no variable {k!r} (not the labeled NYUv2 file?)")
            n = int(f["images"].shape[0])
            if not 1 <= index <= n:
                raise ValueError(
                    f"{path}: listed index {index} (sample {ref.id}) is outside the file's 1..{n} images"
                )
            scene = _mat_scene(f, index - 1)
            if (
                self.options.check_scene
                and scene is not None
                and ref.scene != "unknown"
                and not _same_scene(scene, ref.scene)
            ):
                raise ValueError(
                    f"{path}: image {index} belongs to scene {scene!r} but the split lists {ref.scene!r} "
                    "(wrong index base or a different file)"
                )
            try:
                image = np.ascontiguousarray(np.transpose(np.asarray(f["images"][index - 1]), (2, 1, 0)))
                depth = np.asarray(f[key][index - 1], dtype=np.float64).T
            except OSError as e:
                raise ValueError(f"{path}: cannot read image {index} (truncated file?): {e}") from e
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{path}: images[{index}] is {image.dtype} {image.shape}, expected uint8 HxWx3")
        DEPTH_SPEC.check(f"{path} {key}[{index}]", depth)
        return image, depth

    def _check_bts_folder(self, ref: SampleRef) -> None:
        """BTS: the scene-type folder must be the listed scene's type (a wrong index base picks another image)."""
        rgb = ref.file("rgb")
        if not self.options.check_scene or not _BTS_INDEX.search(rgb) or ref.scene == "unknown":
            return
        folder = Path(rgb).parent.name
        if folder not in (ref.scene, _SCENE_NUMBER.sub("", ref.scene)):
            raise ValueError(
                f"{self.path(rgb)}: image {ref.get('index')} lies in folder {folder!r} but the split lists scene "
                f"{ref.scene!r} (wrong index base: BTS names are zero-based)"
            )

    def load(self, ref: SampleRef) -> Sample:
        o = self.options
        if ref.has_file("mat"):
            image, depth = self._load_mat(ref)
        else:
            image = read_png_rgb(self.path(ref.file("rgb")))
            depth_path = self.path(ref.file("depth"))
            depth = read_png_u16(depth_path).astype(np.float64) * o.png_depth_scale
            DEPTH_SPEC.check(depth_path, depth)
            self._check_bts_folder(ref)
        hw = check_same_hw(ref.id, rgb=image, depth=depth)
        valid = range_mask(depth, o.min_depth, o.max_depth)
        if o.eigen_crop:
            valid &= box_mask(hw, tuple(o.eigen_crop), "eigen_crop", ref.id)
        k = corner_k(intrinsics_matrix(o.fx, o.fy, o.cx, o.cy), o.pixel_convention)
        points = points_from_depth(depth, valid, k, o.depth_kind)
        meta = self.meta(
            ref,
            **bench_meta(
                self.name,
                o.min_depth,
                o.max_depth,
                index=int(ref.get("index")),
                depth_source=o.depth,
                eval_crop="eigen" if o.eigen_crop else None,
                eval_crop_box=list(o.eigen_crop) if o.eigen_crop else None,
                crop_applied_as="mask",
            ),
        )
        sky = np.zeros(hw, dtype=bool)
        return Sample(image, points, valid, sky, k.astype(np.float32), meta).validate()
