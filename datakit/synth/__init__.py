"""Procedural RGB-D scenes: the toolkit's built-in default dataset ``procedural`` (``datakit synth``).

Why it exists: the demo, the tests and a newcomer need a dataset that needs no download, has *exact* geometry
and known intrinsics, and still has real image cues for a small model to learn (shading from a light
direction, texture foreshortening, occlusion, thin structures, atmospheric fog, varied focal lengths and
camera pitch/roll). ``datakit synth`` renders such scenes with a vectorised numpy ray caster and writes them
in a plain raw layout that the ``procedural`` converter (``datakit/sources/procedural.py``) then reads like any
other dataset, so the demo exercises the whole convert -> shard -> stream path.

Rendering
---------
Analytic ray casts of planes, boxes, spheres and cylinders with a nearest-hit z-buffer. Each primitive is only
intersected with the rays inside the screen rectangle its bounding box projects to, so small far objects cost
little. Shading: Lambert + hemispherical ambient (+ a little Blinn-Phong on some materials), hard shadows from
the sun (outdoor) or a ceiling light (indoor), box-filtered checker / stripe / tile / brick patterns and value
noise in surface metres (so textures foreshorten correctly and do not alias at grazing angles), fog outdoors,
display gamma 2 and a little sensor noise. Geometry is float64 (z is exact to rounding); shading is float32.
``SynthConfig.workers`` renders in parallel processes with identical output (speed: ``render.py``).

* ``indoor``: the camera stands inside a closed room (floor, ceiling, four walls) with furniture-like objects
  (tables and chairs with thin legs, cabinets, pillars, lamps, balls, crates, wall frames, rods). Every ray hits
  something: no sky.
* ``outdoor``: an infinite ground plane with buildings, walls, crates, balls, poles, fences, trees and leaning
  rods under a blue gradient sky (with faint clouds and the sun). Fog blends every surface towards the sky colour
  of its direction and reaches it exactly at ``max_distance`` (30-60 m, per scene); whatever is farther along
  the ray (the far ground near the horizon included) is sky. So no non-sky ray is longer than 60 m and planar z,
  which never exceeds the ray length, always fits 16-bit millimetres (max 65.535 m).
* ``plane`` (tests and calibration only, never chosen by ``write_raw``): one textured tilted plane filling the
  view; ``meta["plane_cam"] = [nx, ny, nz, d]`` with ``n . p = d`` in camera coordinates.

Camera: pinhole, square pixels, horizontal field of view drawn from ``SynthConfig.fov_deg`` and the principal
point jittered by up to ``principal_jitter`` of the image size. K is in the **corner** pixel convention (pixel
(r, c) has its centre at (c + 0.5, r + 0.5); see ``datakit.geometry``). Camera axes are OpenCV's (x right,
y down, z forward). The world frame is the level camera frame (x right, y down = gravity, z forward) and the
camera has random yaw, pitch (positive looks up) and roll: ``p_world = R p_cam`` with
``R = Ry(yaw) Rx(pitch) Rz(roll)``, stored in ``meta["R_world_from_cam"]``.

Raw layout: ``datakit.synth.layout.RAW_LAYOUT`` is its one description (file names, depth encoding, seeding);
every tree carries it as ``README.txt``.

Modules (each imports only those above it; names with a leading underscore are internal to the package)::

    layout.py      the raw layout, its file names, the depth encoding, scene ids and per-sample seeds
    config.py      SynthConfig (what to render) and RenderedScene (what a render returns)
    maths.py       rotations, HSV colours, unit vectors
    shading.py     materials and textures (in surface metres, box-filtered), the sky's radiance
    primitives.py  Prim: closed-form ray intersections and surface attributes of box/room/sphere/cylinder/plane
    scenes.py      scene builders: indoor rooms, outdoor streets and gardens, the calibration plane
    render.py      the ray caster, shadows, lighting, fog; render_scene, render_sample
    writer.py      write_scene, write_raw (parallel, byte-identical whatever the worker count)
"""

from datakit.synth.config import OUTDOOR_MAX_DISTANCE, RenderedScene, SceneKind, SynthConfig
from datakit.synth.layout import (
    DEPTH_SCALE,
    MAX_DEPTH_M,
    RAW_LAYOUT,
    README_TEXT,
    encode_depth_mm,
    sample_seed,
    scene_id,
)
from datakit.synth.render import render_sample, render_scene
from datakit.synth.writer import write_raw, write_scene

__all__ = [
    "DEPTH_SCALE",
    "MAX_DEPTH_M",
    "OUTDOOR_MAX_DISTANCE",
    "RAW_LAYOUT",
    "README_TEXT",
    "RenderedScene",
    "SceneKind",
    "SynthConfig",
    "encode_depth_mm",
    "render_sample",
    "render_scene",
    "sample_seed",
    "scene_id",
    "write_raw",
    "write_scene",
]
