"""The procedural renderer: exact geometry against analytic surfaces, determinism, sky rules, variety."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datakit.geometry import camera_rays
from datakit.synth import (
    MAX_DEPTH_M,
    OUTDOOR_MAX_DISTANCE,
    SynthConfig,
    encode_depth_mm,
    render_sample,
    render_scene,
    sample_seed,
    scene_id,
    write_raw,
)

H, W = 30, 44  # non-square, so a swapped axis shows
CFG = SynthConfig(size=(H, W))
# Rendered z is float64 from closed-form intersections: any error beyond rounding is a bug.
EXACT = 1e-9


def points_cam(scene) -> np.ndarray:
    rays = camera_rays(scene.k, *scene.z.shape, "corner")
    return rays * np.where(scene.sky, np.nan, scene.z)[..., None]


def to_world(scene, p_cam: np.ndarray) -> np.ndarray:
    return p_cam @ np.asarray(scene.meta["R_world_from_cam"]).T


def surface_residual(obj: dict, pw: np.ndarray) -> np.ndarray:
    """Distance-like residual of world points pw (M, 3) from the analytic surface of one object."""
    q = (pw - np.asarray(obj["center"])) @ np.asarray(obj["rot"]).T
    size = np.asarray(obj["size"])
    if obj["type"] == "sphere":
        return np.abs(np.linalg.norm(q, axis=1) - size[0])
    if obj["type"] in ("box", "room"):
        inside = np.abs(q) - size  # on the surface: max over axes is 0
        return np.abs(inside.max(axis=1))
    if obj["type"] == "cylinder":
        side = np.abs(np.hypot(q[:, 0], q[:, 2]) - size[0])
        cap = np.abs(np.abs(q[:, 1]) - size[1])
        on_side = (np.abs(q[:, 1]) <= size[1] + 1e-9) & (side < 1e-6)
        on_cap = (np.hypot(q[:, 0], q[:, 2]) <= size[0] + 1e-9) & (cap < 1e-6)
        return np.where(on_side | on_cap, np.minimum(side, cap), np.inf)
    if obj["type"] == "plane":
        return np.abs(q[:, 1])
    raise AssertionError(obj["type"])


@pytest.fixture(scope="module")
def scenes():
    """A handful of renders of each kind (tiny, so the module stays fast)."""
    return {kind: [render_scene(seed, H, W, kind) for seed in range(6)] for kind in ("indoor", "outdoor")}


def test_plane_scene_matches_analytic_depth():
    for seed in range(3):
        s = render_scene(seed, H, W, "plane")
        nx, ny, nz, d = s.meta["plane_cam"]
        rays = camera_rays(s.k, H, W, "corner")
        z = d / (rays @ np.array([nx, ny, nz]))
        assert not s.sky.any() and np.all(np.isfinite(s.z))
        np.testing.assert_allclose(s.z, z, rtol=EXACT)
        # a wrong pixel convention (int-centre rays for a corner K) is far outside that tolerance
        z_wrong = d / (camera_rays(s.k, H, W, "int-centre") @ np.array([nx, ny, nz]))
        assert np.max(np.abs(z_wrong / s.z - 1)) > 1e4 * EXACT


def test_every_hit_lies_on_its_object(scenes):
    for kind, group in scenes.items():
        for s in group:
            pw = to_world(s, points_cam(s))
            for i, obj in enumerate(s.meta["objects"]):
                m = s.instance == i
                if m.any():
                    res = surface_residual(obj, pw[m])
                    assert res.max() < 1e-7 * (1 + np.abs(pw[m]).max()), (kind, obj["name"], res.max())


def test_floor_and_ground_planes_in_camera_frame(scenes):
    """Every floor (indoor) / ground (outdoor) pixel satisfies n . p = h with the camera-frame plane in meta."""
    for kind, group in scenes.items():
        for s in group:
            nx, ny, nz, h = s.meta["ground_plane_cam"]
            n = np.array([nx, ny, nz])
            up = -n  # the plane normal in camera coords points down (world +y); the visible side faces up
            floor = (s.instance == 0) & (s.normal @ up > 0.999)
            assert floor.any(), (kind, "no floor visible")
            p = points_cam(s)[floor]
            np.testing.assert_allclose(p @ n, h, atol=1e-9 * max(1.0, h))
            assert s.meta["objects"][0]["name"] == ("room" if kind == "indoor" else "ground")


def test_floor_after_millimetre_encoding_within_quantisation(scenes):
    """The uint16 mm round trip moves a point along its ray by at most 0.5 mm * |ray| (z = 1 rays)."""
    s = scenes["indoor"][0]
    depth = s.depth_mm.astype(np.float64) / 1000.0
    rays = camera_rays(s.k, H, W, "corner")
    p = rays * depth[..., None]
    nx, ny, nz, h = s.meta["ground_plane_cam"]
    floor = (s.instance == 0) & (s.normal @ -np.array([nx, ny, nz]) > 0.999)
    err = np.abs(p[floor] @ np.array([nx, ny, nz]) - h)
    bound = 0.5e-3 * np.linalg.norm(rays[floor], axis=-1) + 1e-12
    assert np.all(err <= bound)


def test_sky_only_outdoors_and_depth_range(scenes):
    for s in scenes["indoor"]:
        assert not s.sky.any() and np.all(np.isfinite(s.z)) and s.z.min() > 0.05
        assert s.meta["kind"] == "indoor" and s.meta["max_distance"] is None
    assert any(s.sky.any() for s in scenes["outdoor"])
    for s in scenes["outdoor"]:
        hit = ~s.sky
        assert np.all(np.isinf(s.z[s.sky])) and np.all(s.instance[s.sky] == -1)
        assert np.all(np.isfinite(s.z[hit])) and s.z[hit].min() > 0.05
        ray = s.z * np.linalg.norm(camera_rays(s.k, H, W, "corner"), axis=-1)
        assert ray[hit].max() <= s.meta["max_distance"] <= OUTDOOR_MAX_DISTANCE[1] < MAX_DEPTH_M
        mm = s.depth_mm
        assert np.all(mm[s.sky] == 0) and np.all(mm[hit] > 0)
        # sky pixels are blue-ish gradient (blue channel above red on average)
        if s.sky.sum() > 20:
            sky_rgb = s.image[s.sky].astype(float).mean(0)
            assert sky_rgb[2] > sky_rgb[0]


def test_encode_depth_refuses_what_uint16_mm_cannot_hold():
    sky = np.zeros((2, 2), bool)
    with pytest.raises(ValueError, match="65.535"):
        encode_depth_mm(np.full((2, 2), 70.0), sky)
    with pytest.raises(ValueError, match="0.5 mm"):
        encode_depth_mm(np.full((2, 2), 1e-4), sky)
    z = np.array([[1.0, 2.0], [np.inf, 65.535]])
    np.testing.assert_array_equal(
        encode_depth_mm(z, np.array([[False, False], [True, False]])), [[1000, 2000], [0, 65535]]
    )


def test_pure_function_of_the_seed():
    a = render_scene(7, H, W, "outdoor")
    b = render_scene(np.random.default_rng(7), H, W, "outdoor")
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.z, b.z)
    c = render_scene(8, H, W, "outdoor")
    assert not np.array_equal(a.image, c.image)
    # sample i depends on (seed, split, index) only
    s1 = render_sample(SynthConfig(n=3, size=(H, W), seed=1), 2)
    s2 = render_sample(SynthConfig(n=50, size=(H, W), seed=1, start_index=2), 2)
    np.testing.assert_array_equal(s1.image, s2.image)
    other_split = render_sample(SynthConfig(size=(H, W), seed=1, split="eval"), 2)
    assert not np.array_equal(s1.image, other_split.image)
    assert not np.array_equal(
        sample_seed(1, "train", 2).generate_state(4), sample_seed(1, "eval", 2).generate_state(4)
    )


def test_variety_focal_lengths_angles_kinds_and_thin_structures():
    cfg = SynthConfig(size=(H, W), seed=3)
    samples = [render_sample(cfg, i) for i in range(12)]
    fx = [s.k[0, 0] for s in samples]
    assert len({round(f, 6) for f in fx}) == len(fx)
    fov = [s.meta["fov_x_deg"] for s in samples]
    assert min(fov) >= cfg.fov_deg[0] and max(fov) <= cfg.fov_deg[1] and max(fov) - min(fov) > 15
    np.testing.assert_allclose([2 * np.rad2deg(np.arctan(W / 2 / f)) for f in fx], fov, rtol=1e-9)
    assert (
        np.std([s.meta["pitch_deg"] for s in samples]) > 3
        and np.std([s.meta["roll_deg"] for s in samples]) > 3
    )
    kinds = {s.meta["kind"] for s in samples}
    assert kinds == {"indoor", "outdoor"}
    # Images are textured and shaded, not flat colour fields.
    assert all(s.image.reshape(-1, 3).std(0).max() > 8 for s in samples)
    # thin structures (cylinders under 6 cm radius: legs, posts, rods) are generated and visible somewhere
    thin_visible = 0
    for s in samples:
        for i, obj in enumerate(s.meta["objects"]):
            if obj["type"] == "cylinder" and obj["size"][0] < 0.06 and (s.instance == i).any():
                thin_visible += 1
    assert thin_visible > 0
    aspect = render_sample(SynthConfig(size=(H, W), aspect_range=(1.2, 2.0)), 0)
    assert aspect.image.shape[0] == H and 1.2 * H - 1 <= aspect.image.shape[1] <= 2.0 * H + 1


def test_shading_follows_the_light():
    """Shadows (of the sun here) only ever remove direct light, and they do occur; geometry is unaffected."""
    s_on = render_scene(5, H, W, "outdoor", SynthConfig(noise_std=0.0))
    s_off = render_scene(5, H, W, "outdoor", SynthConfig(noise_std=0.0, shadows=False))
    np.testing.assert_array_equal(s_on.z, s_off.z)
    diff = s_on.image.astype(int) - s_off.image.astype(int)
    assert diff.max() <= 0 and diff.min() < -10  # shadows exist and only remove light


def read_tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_write_raw_layout_and_determinism(tmp_path):
    cfg = SynthConfig(n=3, size=(H, W), seed=11)
    paths = write_raw(tmp_path / "a", cfg, progress=False)
    assert (
        [p.name for p in paths]
        == [scene_id("train", i) for i in range(3)]
        == ["train_000000", "train_000001", "train_000002"]
    )
    tree_a = read_tree(tmp_path / "a")
    for sid in ("train_000000", "train_000001", "train_000002"):
        for f in ("rgb.png", "depth.png", "sky.png", "intrinsics.json", "meta.json"):
            assert f"scenes/{sid}/{f}" in tree_a
    assert "README.txt" in tree_a and b"millimetres" in tree_a["README.txt"]
    intr = json.loads(tree_a["scenes/train_000001/intrinsics.json"])
    assert intr["convention"] == "corner" and (intr["height"], intr["width"]) == (H, W)
    # same config -> identical bytes; a longer run starting elsewhere reproduces the overlapping samples
    write_raw(tmp_path / "b", cfg, progress=False)
    assert read_tree(tmp_path / "b") == tree_a
    write_raw(tmp_path / "c", SynthConfig(n=2, size=(H, W), seed=11, start_index=1), progress=False)
    tree_c = read_tree(tmp_path / "c")
    for f in ("rgb.png", "depth.png", "sky.png", "intrinsics.json", "meta.json"):
        assert tree_c[f"scenes/train_000002/{f}"] == tree_a[f"scenes/train_000002/{f}"]
    assert "scenes/train_000000/rgb.png" not in tree_c
    # a held-out split: other ids, other images
    ev = write_raw(tmp_path / "d", SynthConfig(n=1, size=(H, W), seed=11, split="eval"), progress=False)
    assert ev[0].name == "eval_000000"
    assert (ev[0] / "rgb.png").read_bytes() != tree_a["scenes/train_000000/rgb.png"]


def test_write_raw_workers_do_not_change_the_output(tmp_path):
    cfg = SynthConfig(n=3, size=(16, 24), seed=2)
    write_raw(tmp_path / "one", cfg, progress=False)
    write_raw(tmp_path / "two", SynthConfig(n=3, size=(16, 24), seed=2, workers=2), progress=False)
    assert read_tree(tmp_path / "one") == read_tree(tmp_path / "two")


def test_culling_is_exact(monkeypatch):
    """Screen-rectangle culling of primary rays and tile culling of shadow rays change nothing: the same
    scenes cast against every primitive / every caster without culling give identical results."""
    import datakit.synth.render as synth  # the caster looks both helpers up in its own module

    culled = [render_scene(seed, H, W, kind) for seed in (1, 4) for kind in ("indoor", "outdoor")]
    shadow_calls = []
    real_shadows = synth._shadows

    def brute_shadows(prims, casters, p, n, pix, hw, light):
        got = real_shadows(prims, casters, p, n, pix, hw, light)
        o = p + n * (1e-4 + 1e-5 * np.sqrt((p**2).sum(1)))[:, None]
        sun = light["type"] == "sun"
        want = np.zeros(len(p), bool)
        for i in casters:
            d = np.broadcast_to(light["dir"], o.shape) if sun else light["pos"][None] - o
            want |= prims[i].intersect(o, d) < (np.inf if sun else 1.0)
        shadow_calls.append((int(want.sum()), int((got != want).sum())))
        return want

    monkeypatch.setattr(synth, "_screen_rect", lambda corners, r_cw, k, h, w: (0, h, 0, w))
    monkeypatch.setattr(synth, "_shadows", brute_shadows)
    brute = [render_scene(seed, H, W, kind) for seed in (1, 4) for kind in ("indoor", "outdoor")]
    for a, b in zip(culled, brute):
        np.testing.assert_array_equal(a.z, b.z)
        np.testing.assert_array_equal(a.instance, b.instance)
        np.testing.assert_array_equal(a.image, b.image)
    assert len(shadow_calls) == 4 and all(bad == 0 for _, bad in shadow_calls)
    assert sum(n for n, _ in shadow_calls) > 0


def test_the_layout_text_describes_every_file_written(tmp_path):
    """RAW_LAYOUT is the one description of the raw tree: every file the writer puts down is named in it, the
    tree's README.txt carries it, and the converter shows it (``datakit sources procedural``)."""
    from datakit.sources.procedural import ProceduralSource
    from datakit.synth import RAW_LAYOUT

    write_raw(tmp_path, SynthConfig(n=1, size=(8, 12)), progress=False)
    names = {p.name for p in tmp_path.rglob("*") if p.is_file()}
    assert names == {
        "README.txt",
        "synth.json",
        "rgb.png",
        "depth.png",
        "sky.png",
        "intrinsics.json",
        "meta.json",
    }
    assert all(f" {name} " in RAW_LAYOUT for name in names)
    assert RAW_LAYOUT in (tmp_path / "README.txt").read_text(encoding="utf-8")
    assert ProceduralSource.layout.startswith(RAW_LAYOUT)
