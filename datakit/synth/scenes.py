"""Scene builders: random rooms (indoor), streets and gardens (outdoor) and the calibration plane, as lists of
primitives with materials, a light and, outdoors, a sky.

Why the drawing order matters: every builder draws from one ``numpy.random.Generator`` in a fixed order, so a
scene is a pure function of its seed; adding or reordering a draw changes every scene after it. A refactor
that must not change the data is checked by rendering a small tree before and after and comparing checksums.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from datakit.synth.config import OUTDOOR_MAX_DISTANCE
from datakit.synth.maths import F32, _hsv, _ry, _tilt_rot, _unit, _yaw_rot
from datakit.synth.primitives import Prim
from datakit.synth.shading import Material, _random_material


@dataclass
class _Scene:
    prims: list[Prim]
    kind: str
    light: dict[str, Any]
    sky: dict[str, Any] | None
    max_distance: float  # ray length beyond which a pixel is sky (outdoor) / inf
    extra: dict[str, Any]


def _box(name: str, center: Any, half: Any, yaw: float, mats: list[Material], shadow: bool = True) -> Prim:
    return Prim(
        "box", name, np.asarray(center, np.float64), _yaw_rot(yaw), np.asarray(half, np.float64), mats, shadow
    )


def _facing_camera(center: np.ndarray) -> np.ndarray:
    """Upright local frame whose +z looks at the camera (the world origin), so the u seam of the wrapped
    texture coordinates of spheres and cylinders (at local -z) is on the hidden side."""
    return _yaw_rot(float(np.arctan2(-center[0], -center[2])))


def _cyl(
    name: str, center: Any, r: float, half_len: float, rot: np.ndarray | None, mats: list[Material]
) -> Prim:
    c = np.asarray(center, np.float64)
    rot = _facing_camera(c) if rot is None else rot
    return Prim("cylinder", name, c, rot, np.array([r, half_len, 0.0]), mats)


def _sphere(name: str, center: Any, r: float, mats: list[Material]) -> Prim:
    c = np.asarray(center, np.float64)
    return Prim("sphere", name, c, _facing_camera(c), np.array([r, 0.0, 0.0]), mats)


def _local_to_world(origin: np.ndarray, yaw: float, offset: Any) -> np.ndarray:
    """A point given in an object's yawed frame (x right, y down, z forward) in world coordinates."""
    return origin + _ry(yaw) @ np.asarray(offset, np.float64)


def _table(rng: np.random.Generator, base: np.ndarray, yaw: float, floor_y: float) -> list[Prim]:
    """Top slab on four thin legs; ``base`` is the centre of the footprint on the floor."""
    hx, hz = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.6)
    height, thick = rng.uniform(0.45, 0.95), rng.uniform(0.015, 0.04)
    r = rng.uniform(0.015, 0.04)
    top, leg = _random_material(rng, "wood"), _random_material(rng, "any", ("solid", "stripes"))
    prims = [_box("table_top", base + np.array([0, -height, 0]), (hx, thick, hz), yaw, [top])]
    leg_half = (height - thick) / 2
    for sx in (-1, 1):
        for sz in (-1, 1):
            c = _local_to_world(base, yaw, (sx * (hx - 2 * r), -leg_half, sz * (hz - 2 * r)))
            prims.append(_cyl("table_leg", c, r, leg_half, None, [leg]))
    return prims


def _chair(rng: np.random.Generator, base: np.ndarray, yaw: float) -> list[Prim]:
    h = rng.uniform(0.18, 0.28)
    seat_y = rng.uniform(0.4, 0.5)
    r = rng.uniform(0.012, 0.025)
    mat, leg = _random_material(rng), _random_material(rng, "grey", ("solid",))
    prims = [_box("chair_seat", base + np.array([0, -seat_y, 0]), (h, 0.02, h), yaw, [mat])]
    for sx in (-1, 1):
        for sz in (-1, 1):
            c = _local_to_world(base, yaw, (sx * (h - r), -seat_y / 2, sz * (h - r)))
            prims.append(_cyl("chair_leg", c, r, seat_y / 2, None, [leg]))
    back_h = rng.uniform(0.2, 0.45)
    prims.append(
        _box(
            "chair_back",
            _local_to_world(base, yaw, (0, -seat_y - back_h, h - 0.02)),
            (h, back_h, 0.02),
            yaw,
            [mat],
        )
    )
    return prims


def _lamp(rng: np.random.Generator, base: np.ndarray, height: float, outdoor: bool) -> list[Prim]:
    r = rng.uniform(0.02, 0.06) if not outdoor else rng.uniform(0.05, 0.12)
    pole = _random_material(rng, "grey", ("solid", "stripes"))
    prims = [_cyl("lamp_pole", base + np.array([0, -height / 2, 0]), r, height / 2, None, [pole])]
    if rng.random() < 0.7:
        rs = rng.uniform(0.12, 0.3) * (1.5 if outdoor else 1.0)
        shade = _random_material(rng, "any", ("solid", "noise"))
        shade.spec = 0.4
        prims.append(_sphere("lamp_globe", base + np.array([0, -height - rs * 0.8, 0]), rs, [shade]))
    return prims


def _fence(rng: np.random.Generator, start: np.ndarray, yaw: float) -> list[Prim]:
    n = int(rng.integers(3, 9))
    spacing, height = rng.uniform(0.8, 2.5), rng.uniform(0.8, 1.6)
    r = rng.uniform(0.02, 0.06)
    mat = _random_material(rng, "wood", ("solid", "stripes", "noise"))
    prims = []
    for i in range(n):
        c = _local_to_world(start, yaw, (i * spacing, -height / 2, 0.0))
        prims.append(_cyl("fence_post", c, r, height / 2, None, [mat]))
    length = (n - 1) * spacing
    for y in rng.choice([0.3, 0.55, 0.85], size=int(rng.integers(1, 3)), replace=False):
        c = _local_to_world(start, yaw, (length / 2, -height * y, 0.0))
        prims.append(_box("fence_rail", c, (length / 2, rng.uniform(0.02, 0.05), 0.015), yaw, [mat]))
    return prims


def _tree(rng: np.random.Generator, base: np.ndarray) -> list[Prim]:
    trunk_h, r = rng.uniform(1.5, 4.0), rng.uniform(0.08, 0.3)
    bark = _random_material(rng, "wood", ("noise", "stripes"))
    leaves = _random_material(rng, "green", ("noise",))
    crown = rng.uniform(0.8, 2.5)
    return [
        _cyl("tree_trunk", base + np.array([0, -trunk_h / 2, 0]), r, trunk_h / 2, None, [bark]),
        _sphere("tree_crown", base + np.array([0, -trunk_h - crown * 0.7, 0]), crown, [leaves]),
    ]


def _rod(rng: np.random.Generator, base: np.ndarray, outdoor: bool) -> list[Prim]:
    """A thin leaning rod / pipe with one end on the floor."""
    length = rng.uniform(1.0, 3.0) if not outdoor else rng.uniform(2.0, 6.0)
    tilt = rng.uniform(0.1, 1.2)
    yaw = rng.uniform(0, 2 * np.pi)
    rot = _tilt_rot(yaw, tilt)
    axis = rot.T @ np.array([0.0, -1.0, 0.0])  # local -y (up end) in world
    if axis[1] > 0:
        axis = -axis
    center = base + axis * length / 2
    return [_cyl("rod", center, rng.uniform(0.01, 0.04), length / 2, rot, [_random_material(rng, "grey")])]


def _polar(
    rng: np.random.Generator, yaw: float, half_fov: float, r_lo: float, r_hi: float
) -> tuple[float, float]:
    """A horizontal position (x, z) roughly inside the view cone (log-uniform distance)."""
    az = yaw + rng.uniform(-half_fov - 0.2, half_fov + 0.2)
    r = float(np.exp(rng.uniform(np.log(r_lo), np.log(r_hi))))
    return r * np.sin(az), r * np.cos(az)


def _outdoor(rng: np.random.Generator, cam_h: float, yaw: float, half_fov: float) -> _Scene:
    ground_y = cam_h  # the ground plane y = cam_h (y down, camera at the origin)
    ground = Prim(
        "plane",
        "ground",
        np.array([0.0, ground_y, 0.0]),
        np.eye(3),
        np.zeros(3),
        [
            _random_material(
                rng, str(rng.choice(["green", "grey", "warm"])), ("noise", "tiles", "checker", "stripes")
            )
        ],
        casts_shadow=False,
    )
    groups: list[list[Prim]] = []

    def on_ground(x: float, z: float) -> np.ndarray:
        return np.array([x, ground_y, z])

    for _ in range(int(rng.integers(1, 5))):  # buildings / long walls: large occluders
        x, z = _polar(rng, yaw, half_fov, 12.0, 45.0)
        if rng.random() < 0.6:
            half = (rng.uniform(2, 8), rng.uniform(2, 12), rng.uniform(2, 8))
            name = "building"
            mats = [_random_material(rng, "grey", ("bricks", "tiles", "solid", "noise"))]
        else:
            half = (rng.uniform(2, 6), rng.uniform(0.5, 1.5), rng.uniform(0.1, 0.3))
            name = "wall"
            mats = [_random_material(rng, "any", ("bricks", "stripes", "noise"))]
        groups.append(
            [_box(name, on_ground(x, z) - np.array([0, half[1], 0]), half, rng.uniform(0, np.pi), mats)]
        )
    for _ in range(int(rng.integers(2, 9))):  # crates and balls
        x, z = _polar(rng, yaw, half_fov, 2.0, 25.0)
        if rng.random() < 0.55:
            half = rng.uniform(0.2, 1.0, size=3)
            groups.append(
                [
                    _box(
                        "crate",
                        on_ground(x, z) - np.array([0, half[1], 0]),
                        half,
                        rng.uniform(0, np.pi),
                        [_random_material(rng)],
                    )
                ]
            )
        else:
            r = rng.uniform(0.2, 1.2)
            mat = _random_material(rng)
            groups.append([_sphere("ball", on_ground(x, z) - np.array([0, r, 0]), r, [mat])])
    for _ in range(int(rng.integers(1, 7))):  # poles and lamp posts: thin structures
        x, z = _polar(rng, yaw, half_fov, 2.0, 30.0)
        groups.append(_lamp(rng, on_ground(x, z), rng.uniform(2.0, 8.0), outdoor=True))
    for _ in range(int(rng.integers(0, 3))):
        x, z = _polar(rng, yaw, half_fov, 3.0, 20.0)
        groups.append(_fence(rng, on_ground(x, z), rng.uniform(0, 2 * np.pi)))
    for _ in range(int(rng.integers(0, 4))):
        x, z = _polar(rng, yaw, half_fov, 4.0, 35.0)
        groups.append(_tree(rng, on_ground(x, z)))
    for _ in range(int(rng.integers(0, 3))):
        x, z = _polar(rng, yaw, half_fov, 2.5, 15.0)
        groups.append(_rod(rng, on_ground(x, z), outdoor=True))

    prims = [ground]
    for g in groups:  # drop any object that would swallow or touch the camera
        if not any(p.contains(np.zeros(3), margin=0.25) for p in g):
            prims.extend(g)

    el, az = rng.uniform(np.deg2rad(15), np.deg2rad(70)), rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)])
    zenith = _hsv(rng.uniform(0.55, 0.64), rng.uniform(0.45, 0.8), rng.uniform(0.55, 0.9))
    horizon = _hsv(rng.uniform(0.52, 0.62), rng.uniform(0.08, 0.3), rng.uniform(0.8, 1.0))
    sky = {
        "zenith": zenith.astype(F32),
        "horizon": horizon.astype(F32),
        "sun": sun.astype(F32),
        "clouds": float(rng.uniform(0.0, 0.6)),
        "lattice": rng.random((32, 32), dtype=F32),
    }
    light = {
        "type": "sun",
        "dir": sun,
        "color": np.array([1.0, 0.96, 0.88]) * rng.uniform(0.9, 1.3),
        "ambient": 0.5 * (zenith + horizon) * rng.uniform(0.35, 0.6),
    }
    return _Scene(
        prims, "outdoor", light, sky, float(rng.uniform(*OUTDOOR_MAX_DISTANCE)), {"ground_y": ground_y}
    )


def _indoor(rng: np.random.Generator, cam_h: float, yaw: float) -> _Scene:
    room_w, room_d, room_h = rng.uniform(3.0, 10.0), rng.uniform(3.0, 12.0), rng.uniform(2.4, 3.8)
    assert cam_h <= room_h - 0.4, "camera heights are drawn below 1.9 m, rooms are at least 2.4 m high"
    floor_y, ceil_y = cam_h, cam_h - room_h
    # Camera at the origin; room placed so that the camera is at least 0.4 m from every wall. Of a few random
    # placements the one with the most floor in front of the camera wins (people photograph rooms, not walls).
    fwd = np.array([np.sin(yaw), np.cos(yaw)])
    best = -1.0
    for _ in range(4):
        pos = np.array(
            [
                rng.uniform(-room_w / 2 + 0.4, room_w / 2 - 0.4),
                rng.uniform(-room_d / 2 + 0.4, room_d / 2 - 0.4),
            ]
        )
        bound = np.where(fwd > 0, [room_w / 2, room_d / 2], [-room_w / 2, -room_d / 2])
        with np.errstate(divide="ignore"):
            ahead = float(np.min(np.where(fwd != 0, (bound - pos) / fwd, np.inf)))
        if ahead > best:
            best, (cx, cz) = ahead, pos
    center = np.array([-cx, (floor_y + ceil_y) / 2, -cz])
    half = np.array([room_w / 2, room_h / 2, room_d / 2])
    floor_mat = _random_material(
        rng, str(rng.choice(["wood", "grey", "any"])), ("tiles", "checker", "stripes", "noise")
    )
    ceil_mat = _random_material(rng, "grey", ("solid", "tiles"))
    ceil_mat.c1 = np.clip(ceil_mat.c1 * 0.4 + 0.55, 0, 1)
    wall_mats = [
        _random_material(rng, "any", ("solid", "bricks", "stripes", "noise", "tiles")) for _ in range(2)
    ]
    # faces (-x, +x, -y = ceiling, +y = floor, -z, +z)
    room = Prim(
        "room",
        "room",
        center,
        np.eye(3),
        half,
        [wall_mats[0], wall_mats[0], ceil_mat, floor_mat, wall_mats[1], wall_mats[1]],
        casts_shadow=False,
    )
    lo, hi = center - half, center + half

    def floor_point(margin: float = 0.3) -> np.ndarray:
        return np.array(
            [
                rng.uniform(lo[0] + margin, hi[0] - margin),
                floor_y,
                rng.uniform(lo[2] + margin, hi[2] - margin),
            ]
        )

    groups: list[list[Prim]] = []
    for _ in range(int(rng.integers(0, 3))):
        groups.append(_table(rng, floor_point(0.8), rng.uniform(0, np.pi), floor_y))
    for _ in range(int(rng.integers(0, 4))):
        groups.append(_chair(rng, floor_point(0.5), rng.uniform(0, 2 * np.pi)))
    for _ in range(int(rng.integers(1, 4))):  # cabinets / shelves against a wall
        side = int(rng.integers(0, 4))
        hx, hy, hz = (
            rng.uniform(0.3, 1.2),
            rng.uniform(0.3, min(1.1, room_h / 2 - 0.1)),
            rng.uniform(0.2, 0.35),
        )
        p = floor_point(max(hx, 0.3) + 0.05)
        if side < 2:
            p[2] = lo[2] + hz if side == 0 else hi[2] - hz
            yaw_c = 0.0
        else:
            p[0] = lo[0] + hz if side == 2 else hi[0] - hz
            yaw_c = np.pi / 2
        groups.append(
            [_box("cabinet", p - np.array([0, hy, 0]), (hx, hy, hz), yaw_c, [_random_material(rng)])]
        )
    for _ in range(int(rng.integers(0, 4))):
        r = rng.uniform(0.1, 0.45)
        groups.append([_sphere("ball", floor_point(r) - np.array([0, r, 0]), r, [_random_material(rng)])])
    for _ in range(int(rng.integers(0, 3))):  # pillars floor to ceiling
        p = floor_point(0.5)
        mat = _random_material(rng, "grey")
        if rng.random() < 0.5:
            groups.append(
                [
                    _cyl(
                        "pillar",
                        p - np.array([0, room_h / 2, 0]),
                        rng.uniform(0.08, 0.3),
                        room_h / 2,
                        None,
                        [mat],
                    )
                ]
            )
        else:
            w = rng.uniform(0.1, 0.35)
            groups.append(
                [
                    _box(
                        "pillar",
                        p - np.array([0, room_h / 2, 0]),
                        (w, room_h / 2, w),
                        rng.uniform(0, np.pi),
                        [mat],
                    )
                ]
            )
    for _ in range(int(rng.integers(0, 3))):
        groups.append(_lamp(rng, floor_point(0.4), rng.uniform(1.0, min(2.0, room_h - 0.7)), outdoor=False))
    for _ in range(int(rng.integers(0, 4))):  # picture frames on walls
        side = int(rng.integers(0, 4))
        fw, fh, depth = rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.6), rng.uniform(0.01, 0.04)
        y = (
            rng.uniform(ceil_y + fh + 0.2, floor_y - fh - 0.6)
            if room_h > 2 * fh + 0.9
            else (floor_y + ceil_y) / 2
        )
        if side < 2:
            p = np.array(
                [rng.uniform(lo[0] + fw, hi[0] - fw), y, lo[2] + depth if side == 0 else hi[2] - depth]
            )
            yaw_f = 0.0
        else:
            p = np.array(
                [lo[0] + depth if side == 2 else hi[0] - depth, y, rng.uniform(lo[2] + fw, hi[2] - fw)]
            )
            yaw_f = np.pi / 2
        groups.append(
            [
                _box(
                    "frame",
                    p,
                    (fw, fh, depth),
                    yaw_f,
                    [_random_material(rng, "any", ("noise", "stripes", "checker"))],
                )
            ]
        )
    for _ in range(int(rng.integers(0, 2))):
        groups.append(_rod(rng, floor_point(0.5), outdoor=False))
    for _ in range(int(rng.integers(0, 4))):
        half_c = rng.uniform(0.1, 0.5, size=3)
        groups.append(
            [
                _box(
                    "crate",
                    floor_point(0.5) - np.array([0, half_c[1], 0]),
                    half_c,
                    rng.uniform(0, np.pi),
                    [_random_material(rng)],
                )
            ]
        )

    prims = [room]
    for g in groups:  # drop any object that would swallow or touch the camera
        if not any(p.contains(np.zeros(3), margin=0.25) for p in g):
            prims.extend(g)
    light_pos = np.array(
        [rng.uniform(lo[0] + 0.3, hi[0] - 0.3), ceil_y + 0.15, rng.uniform(lo[2] + 0.3, hi[2] - 0.3)]
    )
    light = {
        "type": "point",
        "pos": light_pos,
        "color": np.array([1.0, 0.95, 0.85]) * rng.uniform(1.0, 2.0),
        "range": float(rng.uniform(2.5, 5.0)),
        "ambient": np.full(3, rng.uniform(0.18, 0.35)),
    }
    extra = {"floor_y": floor_y, "ceiling_y": ceil_y, "room_size": [room_w, room_h, room_d]}
    return _Scene(prims, "indoor", light, None, np.inf, extra)


def _plane_scene(rng: np.random.Generator) -> _Scene:
    n = _unit(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0]))
    d = float(rng.uniform(1.0, 8.0))
    # Local frame: local y axis = n.
    a = _unit(np.cross(n, [0.0, 1.0, 0.0]))
    b = np.cross(a, n)
    rot = np.stack([a, n, b])
    mat = _random_material(rng, "any", ("checker", "tiles"))
    prim = Prim("plane", "plane", n * d, rot, np.zeros(3), [mat], casts_shadow=False)
    light = {
        "type": "sun",
        "dir": _unit(np.array([0.3, -0.8, -0.5])),
        "color": np.ones(3),
        "ambient": np.full(3, 0.3),
    }
    return _Scene([prim], "plane", light, None, np.inf, {"plane_cam": [*n.tolist(), d]})


# ---------------------------------------------------------------------------------------------------------------
# rendering
