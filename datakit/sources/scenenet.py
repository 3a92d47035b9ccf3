"""SceneNet-RGBD (Imperial College, jmccormac/pySceneNetRGBD): 5M path-traced frames of synthetic indoor rooms.

Official layout (FIRM, README): a split root (``train/`` or ``val/``) holds ``<k>/<traj>/`` trajectory folders
(val: one folder ``0`` with 1,000 trajectories; train: parts ``0`` .. ``16``, UNVERIFIED count), each with
``photo/<n>.jpg`` (RGB JPEG 320x240), ``depth/<n>.png`` (uint16) and ``instance/<n>.png`` (uint16 instance ids,
per trajectory), ``n`` a multiple of 25. One protobuf per split (``scenenet_rgbd_val.pb``; train names
UNVERIFIED) lists ``trajectories[]`` with ``render_path`` ("0/223", relative to the split root) and
``instances[]`` (``instance_id``, ``instance_type``). ``--src`` may be the folder holding ``train/`` and/or
``val/``, a split root, one ``<k>`` folder or one trajectory folder: trajectory folders are found by their
``depth/`` or ``photo/`` sub-folder up to three levels down.

Depth: uint16 PNG in **millimetres** of **Euclidean ray length** from the camera centre (FIRM: README,
maintainer in pySceneNetRGBD#17; #29 shows the bending when it is taken as z). 0 = no data (UNVERIFIED, treated
as invalid).

Intrinsics: fixed horizontal FoV 60 deg and vertical FoV 45 deg (FIRM: README note that the paper's 40 deg is a
typo): ``fx = (W/2)/tan 30``, ``fy = (H/2)/tan 22.5``, principal point at the image centre in the **corner**
convention (the official ``pixel_to_ray`` uses ``x + 0.5``; FIRM): 277.128, 289.706, 160, 120 at 320x240. Derived
from the actual image size, so resized copies work. Camera axes of the official world->camera matrix are
OpenCV's (x right, y down, z forward), so points need no axis flip.

Sky rule: indoor; no sky class. Pixels of the trajectory's ``BACKGROUND`` instance (what windows look out at:
"nothingness", scenenet.proto) carry no geometry. Decision: they are **invalid** by default, not sky: the
renderer shows no sky there, their depth value is unverified, and calling them sky would teach the model that
bright openings indoors are infinitely far (option ``background="sky"`` does exactly that, for whoever wants it).
The BACKGROUND ids come from the protobuf's ``instance_type`` when a protobuf lists the trajectory (the
``protobuf`` option names files; by default every ``*.pb`` directly under ``--src`` or a split root is used).
Without a protobuf the option ``background_instance_ids`` (default ``0``: the README example and the proto
comment say instances[0] is always the background) is used; ``meta["background_from"]`` says which.
Counters: ``background_px``, ``background_nonzero_depth_px`` (answers the open question of the depth there when
run on real data) and ``zero_depth_px``.

The protobuf is read with a small wire-format decoder of just the fields used here (no generated code needed);
its field numbers are those of the official ``scenenet.proto``.

Sources: jmccormac/pySceneNetRGBD (README.md, calculate_optical_flow.py, camera_pose_and_intrinsics_example.py,
read_protobuf.py, scenenet.proto), issues #17, #29; docs/datasets.md section 1.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from datakit.geometry import (
    DepthKind,
    PixelConvention,
    camera_rays,
    intrinsics_from_fov,
    points_from_rays,
    to_corner_intrinsics,
)
from datakit.raw.codecs import read_image_rgb, read_png_u16
from datakit.schema import Sample
from datakit.sources import register
from datakit.sources.base import NON_NEGATIVE, POSITIVE, Check, Discovery, SampleRef, Source

SPLITS = ("train", "val")
INSTANCE_TYPE_BACKGROUND = 1  # scenenet.proto: Instance.InstanceType.BACKGROUND
MAX_SEARCH_DEPTH = 3


# fmt: off
@dataclass
class SceneNetOptions:
    depth_scale: float = 0.001  # metres per depth PNG unit: millimetres (FIRM, README)
    depth_kind: DepthKind = "ray"  # depth is Euclidean ray length, not planar z (FIRM, README and issue #17)
    fov_x_deg: float = 60.0  # horizontal field of view (FIRM, README / camera_pose_and_intrinsics_example.py)
    fov_y_deg: float = 45.0  # vertical field of view; the paper's 40 is a typo (FIRM, README note)
    pixel_convention: PixelConvention = "corner"  # convention of the FoV principal point (W/2, H/2): corner, pixel centres at +0.5 (FIRM, official pixel_to_ray)
    invalid_depth: int = 0  # raw depth value meaning "no data" (UNVERIFIED; treated as invalid)
    background: Literal["invalid", "sky"] = "invalid"  # what BACKGROUND-instance pixels (windows into nothing) become (project decision: invalid)
    background_instance_ids: tuple[int, ...] = (0,)  # BACKGROUND ids when no protobuf lists the trajectory (README example: instance 0; proto: instances[0]; UNVERIFIED for train)
    protobuf: tuple[str, ...] = ()  # protobuf files (relative to --src or absolute); empty = every *.pb under --src and its split roots
    split: str = ""  # split name (train / val) when --src is below the split root or the path does not tell; picks the matching protobuf
    require_instance: bool = True  # a missing instance/<n>.png is an error (False: BACKGROUND cannot be found, only depth 0 is invalid)
    checks = {  # allowed values (datakit.sources.base.Check)
        "depth_scale": POSITIVE,
        "fov_x_deg": Check(gt=0, lt=180),
        "fov_y_deg": Check(gt=0, lt=180),
        "invalid_depth": Check(ge=0, le=65535),
        "background_instance_ids": NON_NEGATIVE,
    }
# fmt: on


# -- protobuf (wire format) -------------------------------------------------------------------------------------


def _varint(buf: memoryview, pos: int, path: str) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError(f"{path}: truncated protobuf (varint runs past the end)")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError(f"{path}: corrupt protobuf (varint longer than 10 bytes)")


def _fields(buf: memoryview, path: str) -> Iterator[tuple[int, int | memoryview]]:
    """(field number, value) of one message: ints for varints, memoryviews for length-delimited fields."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos, path)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos, path)
            yield number, value
        elif wire == 2:
            length, pos = _varint(buf, pos, path)
            if pos + length > len(buf):
                raise ValueError(f"{path}: truncated protobuf (field {number} runs past the end)")
            yield number, buf[pos : pos + length]
            pos += length
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        else:
            raise ValueError(f"{path}: corrupt protobuf (wire type {wire} of field {number})")
    if pos != len(buf):
        raise ValueError(f"{path}: truncated protobuf (fixed-width field runs past the end)")


def _int32(value: int) -> int:
    value &= 0xFFFFFFFFFFFFFFFF
    return value - (1 << 64) if value >= 1 << 63 else value


def read_background_ids(path: str | Path) -> dict[str, tuple[int, ...]]:
    """{render_path: sorted ids of the BACKGROUND instances} of every trajectory in a SceneNet protobuf.

    Field numbers (scenenet.proto): Trajectories.trajectories = 1; Trajectory.instances = 2, .render_path = 4;
    Instance.instance_id = 1, .instance_type = 4. Views (field 3, the bulk of the file) are skipped unread.
    """
    try:
        st = Path(path).stat()
    except OSError as e:
        raise FileNotFoundError(f"{path}: cannot read SceneNet protobuf ({e})") from e
    return _read_background_ids(str(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=32)
def _read_background_ids(path: str, _mtime: int, _size: int) -> dict[str, tuple[int, ...]]:
    try:
        data = memoryview(Path(path).read_bytes())
    except OSError as e:
        raise FileNotFoundError(f"{path}: cannot read SceneNet protobuf ({e})") from e
    out: dict[str, tuple[int, ...]] = {}
    for number, traj in _fields(data, path):
        if number != 1 or isinstance(traj, int):
            continue
        render_path = ""
        ids: list[int] = []
        for tn, tv in _fields(traj, path):
            if tn == 4 and not isinstance(tv, int):
                render_path = bytes(tv).decode("utf-8", errors="replace")
            elif tn == 2 and not isinstance(tv, int):
                inst_id, inst_type = None, None
                for inum, ival in _fields(tv, path):
                    if inum == 1 and isinstance(ival, int):
                        inst_id = _int32(ival)
                    elif inum == 4 and isinstance(ival, int):
                        inst_type = ival
                if inst_type == INSTANCE_TYPE_BACKGROUND and inst_id is not None:
                    ids.append(inst_id)
        if not render_path:
            raise ValueError(f"{path}: trajectory without render_path; not a SceneNet protobuf?")
        out[render_path.strip("/")] = tuple(sorted(ids))
    return out


def _png_hw(path: Path) -> tuple[int, int] | None:
    """(H, W) from a PNG's IHDR chunk (24 bytes read), None when it is not a readable PNG."""
    try:
        with path.open("rb") as fh:
            head = fh.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def _frame_numbers(folder: Path, suffix: str) -> dict[int, str]:
    out: dict[int, str] = {}
    if folder.is_dir():
        for p in folder.iterdir():
            if p.suffix.lower() == suffix and p.stem.isdigit():
                out[int(p.stem)] = p.name
    return out


@register
class SceneNetSource(Source):
    name = "scenenet"
    version = "1"
    description = (
        "SceneNet-RGBD: synthetic indoor trajectories, 320x240 JPEG photos with uint16 mm ray-length depth, "
        "fixed 60x45 deg FoV camera"
    )
    layout = """\
<src>/{train,val}/<k>/<traj>/photo/<n>.jpg      (n = 0, 25, 50, ...; required)
<src>/{train,val}/<k>/<traj>/depth/<n>.png      (uint16 mm ray length; required)
<src>/{train,val}/<k>/<traj>/instance/<n>.png   (uint16 instance ids; required unless require_instance=false)
<src>/*.pb or <src>/{train,val}/*.pb            (optional protobufs, e.g. scenenet_rgbd_val.pb: BACKGROUND ids)
--src may also be a split root (<k>/<traj>/...), one <k> folder (<traj>/...) or one trajectory folder."""
    sky_rule = (
        "indoor, no sky: BACKGROUND-instance pixels (windows into nothing; protobuf instance_type, else instance "
        "id 0) are invalid (option background=sky makes them sky); depth 0 is invalid"
    )
    Options = SceneNetOptions

    # -- discovery ----------------------------------------------------------------------------------------------
    def _trajectories(self) -> list[Path]:
        found: list[Path] = []

        def walk(d: Path, depth: int) -> None:
            if (d / "depth").is_dir() or (d / "photo").is_dir():
                found.append(d)
                return
            if depth >= MAX_SEARCH_DEPTH:
                return
            for child in sorted(d.iterdir()):
                if child.is_dir() and not child.name.startswith("."):
                    walk(child, depth + 1)

        walk(self.root, 0)
        return found

    def _split_of(self, traj: Path) -> str:
        parts = traj.absolute().parts
        if len(parts) >= 3 and parts[-3] in SPLITS:
            return parts[-3]
        return self.options.split

    def _protobuf_files(self) -> list[tuple[str, Path]]:
        """(split, path) of every protobuf to use; split "" when neither the name nor the folder tells."""
        if self.options.protobuf:
            paths = [Path(p) if Path(p).is_absolute() else self.root / p for p in self.options.protobuf]
            for p in paths:
                if not p.is_file():
                    raise FileNotFoundError(f"scenenet: protobuf {p} (option protobuf) not found")
        else:
            paths = sorted(self.root.glob("*.pb"))
            for s in SPLITS:
                paths += sorted((self.root / s).glob("*.pb"))
        out = []
        for p in paths:
            folder = p.parent.name if p.parent != self.root else ""
            name = p.name.lower()
            split = folder if folder in SPLITS else next((s for s in SPLITS if s in name), "")
            out.append((split, p))
        return out

    def _background_table(self) -> dict[str, list[tuple[str, str, tuple[int, ...]]]]:
        """{render_path: [(split, protobuf file, BACKGROUND ids), ...]} over every protobuf in use."""
        table: dict[str, list[tuple[str, str, tuple[int, ...]]]] = {}
        for split, p in self._protobuf_files():
            for rp, ids in read_background_ids(str(p)).items():
                table.setdefault(rp, []).append((split, str(p), ids))
        return table

    def _lookup_background(
        self, table: dict[str, list[tuple[str, str, tuple[int, ...]]]], split: str, render_path: str
    ) -> tuple[tuple[int, ...], str]:
        hits = [(f, ids) for s, f, ids in table.get(render_path, []) if s == split or not s or not split]
        if not hits:
            return tuple(self.options.background_instance_ids), "option"
        if len({ids for _, ids in hits}) > 1:
            files = ", ".join(sorted(f for f, _ in hits))
            raise ValueError(
                f"scenenet: trajectory {render_path} (split {split or 'unknown'}) is listed with different BACKGROUND "
                f"ids in {files}; set the split option or name one protobuf with the protobuf option"
            )
        return hits[0][1], "protobuf"

    def discover(self) -> Discovery:
        self.check_root()
        table = self._background_table()
        refs: list[SampleRef] = []
        seen: dict[str, Path] = {}
        for traj in self._trajectories():
            abs_parts = traj.absolute().parts
            render_path = "/".join(abs_parts[-2:])
            split = self._split_of(traj)
            scene = f"{split}/{render_path}" if split else render_path
            if scene in seen:
                raise ValueError(
                    f"scenenet: trajectories {seen[scene]} and {traj} both map to scene id {scene}"
                )
            seen[scene] = traj
            bg_ids, bg_from = self._lookup_background(table, split, render_path)
            rel = traj.relative_to(self.root).as_posix()
            prefix = "" if rel == "." else f"{rel}/"
            depths = _frame_numbers(traj / "depth", ".png")
            photos = _frame_numbers(traj / "photo", ".jpg")
            hw = None
            for n in sorted(depths):
                hw = _png_hw(traj / "depth" / depths[n])
                break
            for n in sorted(set(depths) | set(photos)):
                files = (
                    ("depth", f"{prefix}depth/{depths.get(n, f'{n}.png')}"),
                    ("rgb", f"{prefix}photo/{photos.get(n, f'{n}.jpg')}"),
                    ("instance", f"{prefix}instance/{n}.png"),
                )
                extra = (
                    ("split", split),
                    ("render_path", render_path),
                    ("frame_num", n),
                    ("background_ids", bg_ids),
                    ("background_from", bg_from),
                )
                refs.append(
                    SampleRef(scene=scene, frame=str(n), camera="cam0", files=files, hw=hw, extra=extra)
                )
        refs.sort(key=lambda r: (r.scene, int(r.frame)))
        return Discovery(refs=refs)

    # -- decoding -----------------------------------------------------------------------------------------------
    def load(self, ref: SampleRef) -> Sample:
        opts = self.options
        depth_path = self.path(ref.file("depth"))
        raw = read_png_u16(depth_path)
        h, w = raw.shape
        rgb_path = self.path(ref.file("rgb"))
        image = read_image_rgb(rgb_path)
        if image.shape[:2] != (h, w):
            raise ValueError(f"{rgb_path}: photo is {image.shape[:2]}, depth {depth_path.name} is {(h, w)}")
        inst_path = self.path(ref.file("instance"))
        bg_ids = tuple(ref.get("background_ids", opts.background_instance_ids))
        if inst_path.is_file() or opts.require_instance:
            instance = read_png_u16(inst_path)
            if instance.shape != (h, w):
                raise ValueError(f"{inst_path}: instance map is {instance.shape}, depth is {(h, w)}")
            background = np.isin(instance, np.asarray(bg_ids, dtype=np.int64))
            bg_from = ref.get("background_from", "option")
        else:
            background = np.zeros((h, w), dtype=bool)
            bg_from = "none"

        has_depth = raw != opts.invalid_depth
        depth_m = raw.astype(np.float64) * opts.depth_scale
        # The FoV-derived principal point (W/2, H/2) is in opts.pixel_convention; everything below is corner.
        k = to_corner_intrinsics(
            intrinsics_from_fov(w, h, opts.fov_x_deg, opts.fov_y_deg), opts.pixel_convention
        )
        rays = camera_rays(k, h, w, "corner")
        points = points_from_rays(rays, depth_m, opts.depth_kind)
        valid = has_depth & ~background
        sky = background if opts.background == "sky" else np.zeros_like(background)
        counters = {
            "background_px": int(background.sum()),
            "background_nonzero_depth_px": int((background & has_depth).sum()),
            "zero_depth_px": int((~has_depth).sum()),
        }
        meta = self.meta(
            ref,
            split=ref.get("split", ""),
            render_path=ref.get("render_path", ""),
            frame_num=int(ref.get("frame_num", ref.frame)),
            background_ids=list(bg_ids),
            background_from=bg_from,
            counters=counters,
        )
        return Sample(
            image=image,
            points=points,
            valid=valid,
            sky=sky,
            intrinsics=k.astype(np.float32),
            meta=meta,
        )
