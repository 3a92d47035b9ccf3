"""The analytic surfaces the renderer casts rays against: box, room (a box seen from inside), sphere, cylinder,
plane. Closed-form intersections in float64, so a rendered z is exact to rounding (tests/test_synth.py checks
every hit against its surface).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from datakit.synth.maths import _EPS
from datakit.synth.shading import Material

_CORNER_SIGNS = np.array([(sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


@dataclass
class Prim:
    """One analytic surface in its local frame: ``p_local = rot @ (p_world - center)``.

    box / room: axis-aligned in local coords with half extents ``size``; the room is seen from inside.
    sphere: radius ``size[0]``. cylinder: local y axis, radius ``size[0]``, half length ``size[1]``.
    plane: the local y = 0 plane (infinite).
    ``materials`` is indexed by part: box/room faces 0..5 = (-x, +x, -y, +y, -z, +z); cylinder 0 side, 1 caps.
    """

    kind: str
    name: str
    center: np.ndarray
    rot: np.ndarray
    size: np.ndarray
    materials: list[Material]
    casts_shadow: bool = True

    def corners(self) -> np.ndarray | None:
        """World corners (8, 3) of a local bounding box, or None for unbounded/enclosing primitives."""
        if self.kind in ("plane", "room"):
            return None
        if self.kind == "box":
            h = self.size
        elif self.kind == "sphere":
            h = np.full(3, self.size[0])
        else:
            h = np.array([self.size[0], self.size[1], self.size[0]])
        return (_CORNER_SIGNS * h) @ self.rot + self.center

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        if self.kind == "sphere":
            return self.center, float(self.size[0])
        if self.kind == "cylinder":
            return self.center, float(np.hypot(self.size[0], self.size[1]))
        return self.center, float(np.linalg.norm(self.size))

    def contains(self, p: np.ndarray, margin: float) -> bool:
        """Whether world point ``p`` is inside the (margin-inflated) primitive."""
        q = self.rot @ (np.asarray(p, np.float64) - self.center)
        if self.kind == "box":
            return bool(np.all(np.abs(q) < self.size + margin))
        if self.kind == "sphere":
            return bool(np.linalg.norm(q) < self.size[0] + margin)
        if self.kind == "cylinder":
            return bool(np.hypot(q[0], q[2]) < self.size[0] + margin and abs(q[1]) < self.size[1] + margin)
        return False

    def __post_init__(self) -> None:
        r = self.rot
        if np.array_equal(r, np.eye(3)):
            self._rot_kind = "identity"
        elif r[1, 1] == 1.0 and r[0, 1] == 0 and r[2, 1] == 0 and r[1, 0] == 0 and r[1, 2] == 0:
            self._rot_kind = "yaw"
        else:
            self._rot_kind = "general"

    def to_local(self, x: Any, y: Any, z: Any) -> tuple[Any, Any, Any]:
        """Rotate world-frame vector components (scalars or arrays) into the local frame."""
        r = self.rot
        if self._rot_kind == "identity":
            return x, y, z
        if self._rot_kind == "yaw":
            return r[0, 0] * x + r[0, 2] * z, y, r[2, 0] * x + r[2, 2] * z
        return (
            r[0, 0] * x + r[0, 1] * y + r[0, 2] * z,
            r[1, 0] * x + r[1, 1] * y + r[1, 2] * z,
            r[2, 0] * x + r[2, 1] * y + r[2, 2] * z,
        )

    # -- intersection -----------------------------------------------------------------------------------------
    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Smallest ray parameter t > 0 of rays ``o + t d`` (o (3,) or (M, 3), d (M, 3)); inf on a miss."""
        o = np.asarray(o, np.float64)
        return self.intersect_xyz(o[..., 0], o[..., 1], o[..., 2], d[..., 0], d[..., 1], d[..., 2])

    def intersect_xyz(
        self, ox: Any, oy: Any, oz: Any, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray
    ) -> np.ndarray:
        """``intersect`` on separate components (any broadcastable shapes; origins may be scalars).

        Component arrays keep every operation on contiguous memory, which is most of the speed of the caster.
        """
        c = self.center
        ox, oy, oz = ox - c[0], oy - c[1], oz - c[2]
        # Spheres are rotation invariant and upright cylinders yaw invariant: skip their rotation.
        if not (self.kind == "sphere" or (self.kind == "cylinder" and self._rot_kind != "general")):
            ox, oy, oz = self.to_local(ox, oy, oz)
            dx, dy, dz = self.to_local(dx, dy, dz)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if self.kind in ("box", "room"):
                tmin: Any = -np.inf
                tmax: Any = np.inf
                for o_k, d_k, h_k in ((ox, dx, self.size[0]), (oy, dy, self.size[1]), (oz, dz, self.size[2])):
                    inv = 1.0 / d_k
                    t1 = (-h_k - o_k) * inv
                    t2 = (h_k - o_k) * inv
                    if self.kind == "box":
                        tmin = np.fmax(tmin, np.fmin(t1, t2))
                    tmax = np.fmin(tmax, np.fmax(t1, t2))
                if self.kind == "room":
                    return np.where(tmax > _EPS, tmax, np.inf)
                return np.where((tmax >= tmin) & (tmin > _EPS), tmin, np.inf)
            if self.kind == "sphere":
                a = dx * dx + dy * dy + dz * dz
                b = ox * dx + oy * dy + oz * dz
                cc = ox * ox + oy * oy + oz * oz - self.size[0] ** 2
                disc = b * b - a * cc
                t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
                return np.where((disc >= 0) & (t > _EPS), t, np.inf)
            if self.kind == "cylinder":
                r, hl = self.size[0], self.size[1]
                a = dx * dx + dz * dz
                b = ox * dx + oz * dz
                cc = ox * ox + oz * oz - r * r
                disc = b * b - a * cc
                ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
                ok = (disc >= 0) & (ts > _EPS) & (np.abs(oy + ts * dy) <= hl)
                t = np.where(ok, ts, np.inf)
                inv = 1.0 / dy
                for cap in (-hl, hl):
                    tc = (cap - oy) * inv
                    x, z = ox + tc * dx, oz + tc * dz
                    okc = (tc > _EPS) & (x * x + z * z <= r * r) & (tc < t)
                    t = np.where(okc, tc, t)
                return t
            if self.kind == "plane":
                t = -oy / dy
                return np.where(t > _EPS, t, np.inf)
        raise ValueError(f"unknown primitive kind {self.kind!r}")

    # -- surface attributes -----------------------------------------------------------------------------------
    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World normals (M, 3, outward), surface coordinates (M, 2, metres) and part index (M,) at hits p."""
        rot = self.rot.astype(p.dtype)
        q = p - self.center.astype(p.dtype)
        if self._rot_kind != "identity":
            q = q @ rot.T
        m = q.shape[0]
        size = [float(v) for v in self.size]  # python floats keep float32 inputs float32
        if self.kind in ("box", "room"):
            qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
            ax, ay, az = np.abs(qx) / size[0], np.abs(qy) / size[1], np.abs(qz) / size[2]
            fx = (ax >= ay) & (ax >= az)
            fy = ~fx & (ay >= az)
            fz = ~fx & ~fy
            pos = np.where(fx, qx, np.where(fy, qy, qz)) > 0
            sgn = np.where(pos, q.dtype.type(1), q.dtype.type(-1))
            nl = np.stack([fx * sgn, fy * sgn, fz * sgn], axis=1)
            uv = np.stack([np.where(fx, qz, qx), np.where(fy, qz, qy)], axis=1)
            part = 2 * (fy + 2 * fz) + pos
        elif self.kind == "sphere":
            nl = q / size[0]
            r = size[0]
            uv = np.stack(
                [np.arctan2(nl[:, 0], nl[:, 2]) * r, np.arccos(np.clip(-nl[:, 1], -1, 1)) * r], axis=1
            )
            part = np.zeros(m, np.int64)
        elif self.kind == "cylinder":
            r, hl = size[0], size[1]
            rho = np.hypot(q[:, 0], q[:, 2])
            side = np.abs(rho - r) < np.abs(np.abs(q[:, 1]) - hl)
            safe = np.maximum(rho, 1e-12)
            zero = np.zeros(m, q.dtype)
            nl = np.where(
                side[:, None],
                np.stack([q[:, 0] / safe, zero, q[:, 2] / safe], axis=1),
                np.stack([zero, np.sign(q[:, 1]), zero], axis=1),
            )
            uv = np.where(
                side[:, None],
                np.stack([np.arctan2(q[:, 0], q[:, 2]) * r, q[:, 1]], axis=1),
                np.stack([q[:, 0], q[:, 2]], axis=1),
            )
            part = (~side).astype(np.int64)
        else:  # plane
            nl = np.tile(np.array([0.0, 1.0, 0.0], q.dtype), (m, 1))
            uv = q[:, [0, 2]]
            part = np.zeros(m, np.int64)
        return (nl if self._rot_kind == "identity" else nl @ rot), uv, part
