"""The ray caster and ``render_scene``: primary rays (z-buffer over screen-rectangle-culled primitives),
hard shadows (tile-culled), lighting, fog, exposure, gamma and sensor noise.

Speed (one core, numpy): roughly 20 images/s at 256 x 256 and 5 images/s at 512 x 512 (render only). The two
culling steps are exact (tests/test_synth.py ``test_culling_is_exact`` renders without them and compares).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from datakit.geometry import camera_rays, intrinsics_matrix
from datakit.synth.config import RenderedScene, SceneKind, SynthConfig
from datakit.synth.layout import sample_seed
from datakit.synth.maths import F32, _rx, _ry, _rz, _unit
from datakit.synth.primitives import Prim
from datakit.synth.scenes import _indoor, _outdoor, _plane_scene, _Scene
from datakit.synth.shading import _albedo, _sky_color


def _screen_rect(
    corners: np.ndarray, r_cw: np.ndarray, k: np.ndarray, h: int, w: int
) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (r0, r1, c0, c1) that contains the projection of a convex hull of world corners;
    the full image if any corner is behind the camera; None if it is off-screen."""
    pc = corners @ r_cw  # world -> camera: R^T p, as row vectors p @ R
    if np.any(pc[:, 2] <= 1e-3):
        return 0, h, 0, w
    u = k[0, 0] * pc[:, 0] / pc[:, 2] + k[0, 2]
    v = k[1, 1] * pc[:, 1] / pc[:, 2] + k[1, 2]
    c0, c1 = int(np.floor(u.min())) - 1, int(np.ceil(u.max())) + 1
    r0, r1 = int(np.floor(v.min())) - 1, int(np.ceil(v.max())) + 1
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


_TILE = 16


@functools.lru_cache(maxsize=16)
def _tile_order(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices of an (h, w) image in 16 x 16 tile-major order, and the tile of each of them."""
    r, c = np.divmod(np.arange(h * w), w)
    tile = (r // _TILE) * (-(-w // _TILE)) + c // _TILE
    perm = np.argsort(tile, kind="stable")
    return perm, tile[perm]


def _shadows(
    prims: list[Prim],
    casters: list[int],
    p: np.ndarray,
    n: np.ndarray,
    pix: np.ndarray,
    hw: tuple[int, int],
    light: dict[str, Any],
) -> np.ndarray:
    """Bool (L,): whether the segment from each lit point ``p`` (L, 3; normal ``n``, flat pixel index ``pix``
    in an image of size ``hw``) towards the light hits a caster.

    Culling: the points are grouped by 16 x 16 pixel tile; each caster's bounding sphere is tested against the
    light segment of each tile's bounding sphere, and only the points of overlapping tiles are ray cast exactly.
    """
    h, w = hw
    hit = np.zeros(p.shape[0], dtype=bool)
    if p.shape[0] == 0:
        return hit
    perm, tile_of = _tile_order(h, w)
    slot = np.full(h * w, -1, dtype=np.int64)
    slot[pix] = np.arange(p.shape[0])
    in_tile_order = slot[perm]
    keep = in_tile_order >= 0
    order = in_tile_order[keep]  # indices into p, tile-major
    tiles = tile_of[keep]
    ps, ns = p[order], n[order]
    starts = np.flatnonzero(np.r_[True, tiles[1:] != tiles[:-1]])
    lo, hi = np.minimum.reduceat(ps, starts, axis=0), np.maximum.reduceat(ps, starts, axis=0)
    counts = np.diff(np.r_[starts, order.size])
    centre = 0.5 * (lo + hi)
    rad = 0.5 * np.sqrt(((hi - lo) ** 2).sum(1)) + 1e-3
    sun = light["type"] == "sun"
    seg = np.broadcast_to(light["dir"], centre.shape) if sun else light["pos"][None] - centre
    smax = np.inf if sun else 1.0
    seg2 = np.einsum("ij,ij->i", seg, seg)
    hit_sorted = np.zeros(order.size, dtype=bool)
    origins = ps + ns * (1e-4 + 1e-5 * np.sqrt((ps**2).sum(1)))[:, None]
    for i in casters:
        c, r = prims[i].bounding_sphere()
        oc = c[None] - centre
        s = np.clip(np.einsum("ij,ij->i", oc, seg) / seg2, 0.0, smax)
        off = oc - s[:, None] * seg
        cand_tiles = np.einsum("ij,ij->i", off, off) < (r + rad) ** 2
        if not cand_tiles.any():
            continue
        ct = np.flatnonzero(cand_tiles)
        cs = counts[ct]
        todo = np.repeat(starts[ct] - np.cumsum(cs) + cs, cs) + np.arange(
            cs.sum()
        )  # the points of those tiles
        todo = todo[~hit_sorted[todo]]
        if todo.size == 0:
            continue
        o = origins[todo]
        d = np.broadcast_to(light["dir"], o.shape) if sun else light["pos"][None] - o
        hit_sorted[todo] = prims[i].intersect(o, d) < smax
    hit[order] = hit_sorted
    return hit


def _render(
    scene: _Scene, k: np.ndarray, r_wc: np.ndarray, h: int, w: int, shadows: bool
) -> dict[str, np.ndarray]:
    """Cast one ray per pixel centre; shade the nearest hit. Returns linear radiance and geometry."""
    d_cam = camera_rays(k, h, w, "corner")  # z = 1 rays, so the ray parameter t IS planar z
    d_w = d_cam @ r_wc.T
    t_best = np.full((h, w), np.inf)
    id_best = np.full((h, w), -1, dtype=np.int16)
    dx, dy, dz = (np.ascontiguousarray(d_w[..., j]) for j in range(3))
    for i, prim in enumerate(scene.prims):
        corners = prim.corners()
        rect = (0, h, 0, w) if corners is None else _screen_rect(corners, r_wc, k, h, w)
        if rect is None:
            continue
        win = np.s_[rect[0] : rect[1], rect[2] : rect[3]]
        t = prim.intersect_xyz(0.0, 0.0, 0.0, dx[win], dy[win], dz[win])
        closer = t < t_best[win]
        np.copyto(t_best[win], t, where=closer)
        np.copyto(id_best[win], i, where=closer)
    ray_len = np.sqrt(d_cam[..., 0] ** 2 + d_cam[..., 1] ** 2 + 1.0)  # |R d| = |d|
    sky = ~np.isfinite(t_best) | (t_best * ray_len > scene.max_distance)
    id_best[sky] = -1
    t_best[sky] = np.inf

    # Gather the hit pixels sorted by object so each object's surface attributes are one contiguous slice.
    flat_id = id_best.reshape(-1)
    idx = np.flatnonzero(flat_id >= 0)
    idx = idx[np.argsort(flat_id[idx], kind="stable")]
    ids = flat_id[idx]
    t = t_best.reshape(-1)[idx]
    rl = ray_len.reshape(-1)[idx]
    dist = (t * rl).astype(F32)
    d_hit = d_w.reshape(-1, 3)[idx]
    p = (d_hit * t[:, None]).astype(F32)
    dv = (d_hit / rl[:, None]).astype(F32)
    m = idx.size
    n = np.zeros((m, 3), F32)
    albedo = np.zeros((m, 3), F32)
    spec_k = np.zeros(m, F32)
    f = float(0.5 * (k[0, 0] + k[1, 1]))
    uniq, starts = np.unique(ids, return_index=True)
    ends = np.append(starts[1:], m)
    for i, a, b in zip(uniq, starts, ends):
        prim = scene.prims[int(i)]
        ni, uv, part = prim.surface(p[a:b])
        facing = (ni * dv[a:b]).sum(-1)
        ni = np.where(facing[:, None] > 0, -ni, ni)  # face the camera
        footprint = dist[a:b] / f / np.maximum(np.abs(facing), 0.2)
        n[a:b] = ni
        if len(prim.materials) == 1:
            albedo[a:b] = _albedo(prim.materials[0], uv, footprint)
            spec_k[a:b] = prim.materials[0].spec
            continue
        for j in np.unique(part):
            sel = np.flatnonzero(part == j) + a
            mat = prim.materials[int(j) % len(prim.materials)]
            albedo[sel] = _albedo(mat, uv[sel - a], footprint[sel - a])
            spec_k[sel] = mat.spec

    light = {key: (v.astype(F32) if isinstance(v, np.ndarray) else v) for key, v in scene.light.items()}
    if light["type"] == "sun":
        ldir = np.broadcast_to(light["dir"], p.shape)
        atten = np.ones(m, F32)
    else:
        to_l = light["pos"][None] - p
        ldist = np.linalg.norm(to_l, axis=-1)
        ldir = to_l / ldist[:, None]
        atten = 1.0 / (1.0 + (ldist / light["range"]) ** 2)
    ndl = np.clip(np.einsum("ij,ij->i", n, ldir), 0.0, None)
    casters = [i for i, pr in enumerate(scene.prims) if pr.casts_shadow]
    if shadows and casters and m:
        lit = np.flatnonzero(ndl > 0)
        blocked = _shadows(scene.prims, casters, p[lit], n[lit], idx[lit], (h, w), light)
        ndl[lit[blocked]] = 0.0
    hemi = 0.6 + 0.4 * np.clip(-n[:, 1], -1.0, 1.0)  # more ambient on up-facing surfaces
    half = _unit(ldir - dv)
    nh = np.clip(np.einsum("ij,ij->i", n, half), 0.0, 1.0) * (ndl > 0)
    nh = nh * nh
    nh = nh * nh
    nh = nh * nh
    spec = spec_k * (nh * nh) ** 2  # Blinn-Phong exponent 32 by squaring
    rad = albedo * (light["ambient"][None] * hemi[:, None] + light["color"][None] * (ndl * atten)[:, None])
    rad += (spec * atten)[:, None] * light["color"][None]
    if scene.sky is not None and np.isfinite(
        scene.max_distance
    ):  # fog: reaches the sky colour at the cut-off
        fog = np.clip(dist / scene.max_distance, 0.0, 1.0) ** 2
        horizon_dirs = dv * np.array([1.0, 0.0, 1.0], F32) + np.array([0.0, -1e-3, 0.0], F32)
        rad = rad * (1 - fog[:, None]) + _sky_color(scene.sky, horizon_dirs, clouds=False) * fog[:, None]

    radiance = np.zeros((h * w, 3), F32)
    radiance[idx] = rad
    normal_w = np.zeros((h * w, 3), F32)
    normal_w[idx] = n
    radiance = radiance.reshape(h, w, 3)
    if sky.any():
        d_sky = (d_w[sky] / ray_len[sky][:, None]).astype(F32)
        radiance[sky] = _sky_color(scene.sky, d_sky) if scene.sky is not None else 0.0
    return {
        "radiance": radiance,
        "t": t_best,
        "sky": sky,
        "instance": id_best,
        "normal_w": normal_w.reshape(h, w, 3),
    }


def _rng(rng_or_seed: np.random.Generator | int | np.random.SeedSequence) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(rng_or_seed)


def render_scene(
    rng_or_seed: np.random.Generator | int | np.random.SeedSequence,
    height: int,
    width: int,
    kind: SceneKind = "indoor",
    cfg: SynthConfig | None = None,
) -> RenderedScene:
    """Render one random scene of ``kind``; a pure function of the seed (and of ``cfg``'s ranges).

    ``z`` is exact planar depth (float64, inf on sky), K in the corner convention; ``meta`` describes the
    camera (angles in degrees, ``R_world_from_cam``), the light, the objects and, indoors/outdoors, the ground or
    floor plane in camera coordinates (``ground_plane_cam = [nx, ny, nz, d]`` with ``n . p = d``).
    """
    cfg = cfg or SynthConfig()
    rng = _rng(rng_or_seed)
    if kind not in ("indoor", "outdoor", "plane"):
        raise ValueError(f"unknown scene kind {kind!r}; expected 'indoor', 'outdoor' or 'plane'")
    fov_x = float(rng.uniform(*cfg.fov_deg))
    k = intrinsics_matrix(1.0, 1.0, 0.0, 0.0)
    fx = (width / 2.0) / np.tan(np.deg2rad(fov_x) / 2.0)
    k[0, 0] = k[1, 1] = fx
    k[0, 2] = width * (0.5 + rng.uniform(-cfg.principal_jitter, cfg.principal_jitter))
    k[1, 2] = height * (0.5 + rng.uniform(-cfg.principal_jitter, cfg.principal_jitter))
    if kind == "plane":
        yaw = pitch = roll = 0.0
        cam_h = 0.0
        scene = _plane_scene(rng)
    else:
        yaw = float(rng.uniform(0, 2 * np.pi))
        pitch_rng = cfg.pitch_outdoor_deg if kind == "outdoor" else cfg.pitch_indoor_deg
        pitch = float(np.deg2rad(rng.uniform(*pitch_rng)))
        roll = float(np.deg2rad(rng.uniform(*cfg.roll_deg)))
        if kind == "outdoor":
            cam_h = float(np.exp(rng.uniform(np.log(0.8), np.log(4.0))))
            scene = _outdoor(rng, cam_h, yaw, np.arctan(width / 2 / fx))
        else:
            cam_h = float(rng.uniform(0.6, 1.9))
            scene = _indoor(rng, cam_h, yaw)
    r_wc = _ry(yaw) @ _rx(pitch) @ _rz(roll)
    out = _render(scene, k, r_wc, height, width, cfg.shadows)

    exposure = float(rng.uniform(0.8, 1.25))
    img = np.sqrt(np.clip(out["radiance"] * exposure, 0.0, 1.0))  # display gamma 2
    if cfg.noise_std > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cfg.noise_std)
    image = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    normal_cam = (out["normal_w"] @ r_wc).astype(np.float32)  # world -> camera: R^T n

    meta: dict[str, Any] = {
        "kind": scene.kind,
        "fov_x_deg": fov_x,
        "yaw_deg": float(np.rad2deg(yaw)),
        "pitch_deg": float(np.rad2deg(pitch)),
        "roll_deg": float(np.rad2deg(roll)),
        "camera_height": cam_h,
        "R_world_from_cam": r_wc.tolist(),
        "max_distance": scene.max_distance if np.isfinite(scene.max_distance) else None,
        "light": {key: (v.tolist() if isinstance(v, np.ndarray) else v) for key, v in scene.light.items()},
        "objects": [
            {
                "type": p.kind,
                "name": p.name,
                "center": p.center.tolist(),
                "size": p.size.tolist(),
                "rot": p.rot.tolist(),
            }
            for p in scene.prims
        ],
        "exposure": exposure,
    }
    if kind != "plane":
        # The floor / ground y_world = cam_h in camera coordinates: (R^T e_y) . p_cam = cam_h.
        ground_y = float(scene.extra["floor_y" if kind == "indoor" else "ground_y"])
        meta["ground_plane_cam"] = [*(r_wc.T @ np.array([0.0, 1.0, 0.0])).tolist(), ground_y]
    for key, v in scene.extra.items():
        meta[key] = v
    return RenderedScene(
        image=image,
        z=out["t"],
        sky=out["sky"],
        k=k,
        meta=meta,
        instance=out["instance"],
        normal=normal_cam,
    )


def render_sample(cfg: SynthConfig, index: int) -> RenderedScene:
    """Sample ``index`` of ``cfg``'s split: kind (by ``outdoor_fraction``), size and scene from its own seed."""
    rng = np.random.default_rng(sample_seed(cfg.seed, cfg.split, index))
    kind: SceneKind = "outdoor" if rng.random() < cfg.outdoor_fraction else "indoor"
    h, w = cfg.hw()
    if cfg.aspect_range is not None:
        w = max(8, int(round(h * rng.uniform(*cfg.aspect_range))))
    scene = render_scene(rng, h, w, kind, cfg)
    scene.meta["index"] = int(index)
    scene.meta["split"] = cfg.split
    return scene
