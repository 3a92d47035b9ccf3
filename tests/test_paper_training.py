"""The paper's training recipes (appendix, Training Details and Table 6) and its augmentations, pinned (issue 14).

The recipe tests read the shipped files configs/stage{1,2}_{B,L,H}.yaml through ``load_config`` (what
``pointdit train --config`` reads, dataclass defaults included) and compare them with the paper's numbers,
written here once. ``learning_rate`` is called at every step of a recipe. The augmentation tests check the
presets' values and properties of the output that any implementation of the same augmentation has."""

from __future__ import annotations

import colorsys
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from datakit.load.augment import AugmentConfig, augment, sample_rng
from pointdit.model.configs import get_config
from pointdit.model.flow import FlowConfig
from pointdit.train.config import load_config
from pointdit.train.trainer import learning_rate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

# ---- the paper, written once ------------------------------------------------------------------------------
# Both stages: AdamW (0.9, 0.95), weight decay 0, no gradient clipping, EMAs 0.9999 and 0.9996, bf16.
PAPER_OPTIM = dict(betas=(0.9, 0.95), weight_decay=0.0, grad_clip=None, ema_decays=(0.9999, 0.9996))
# Stage 1: 256 x 256 SceneNet, blr 5e-5, 5 warm-up epochs then constant, 30 epochs for every size.
# Stage 2: 512 x 512 mixture from the stage-1 checkpoint, blr 1e-4 constant (no warm-up); epochs per size.
PAPER_STAGE = {
    1: dict(resolution=256, augment="stage1", blr=5e-5, warmup_epochs=0.0 + 5),
    2: dict(resolution=512, augment="stage2", blr=1e-4, warmup_epochs=0.0),
}
PAPER_EPOCHS = {(1, "B"): 30, (1, "L"): 30, (1, "H"): 30, (2, "B"): 8, (2, "L"): 5, (2, "H"): 3}
PAPER_PHOTOMETRIC = dict(
    jitter_p=1.0,  # colour jitter on every sample
    brightness=0.1,
    contrast=0.1,
    saturation=0.1,
    hue=0.05,
    blur_p=0.2,  # each appearance op independently with probability 0.2
    autocontrast_p=0.2,
    equalize_p=0.2,
    channel_permute_p=0.2,
    jpeg_p=0.2,
    jpeg_quality=(40, 100),
    grayscale_p=0.2,
)
PAPER_FLIP_P = 0.5
PAPER_DOWNSCALE_P = 0.5  # stage 2: a larger image is downscaled with p = 0.5, else cropped at native size
# Ours (docs/decisions.md): the paper gives GPU counts, not the batch; every recipe uses JiT's 1024.
OUR_GLOBAL_BATCH = 1024

RECIPES = sorted(PAPER_EPOCHS)


def _recipe(stage: int, size: str, overrides: list[str] | None = None):
    return load_config(CONFIGS / f"stage{stage}_{size}.yaml", overrides)


@pytest.mark.parametrize("stage, size", RECIPES)
def test_recipe_matches_table_6(stage: int, size: str):
    cfg = _recipe(stage, size)
    paper = PAPER_STAGE[stage]
    assert cfg.model.name == size
    assert cfg.model.resolution == paper["resolution"]
    assert cfg.data.augment == paper["augment"]
    assert cfg.data.global_batch == OUR_GLOBAL_BATCH
    assert cfg.optim.blr == paper["blr"]
    assert cfg.optim.warmup_epochs == paper["warmup_epochs"]
    assert cfg.optim.epochs == PAPER_EPOCHS[(stage, size)]
    assert {k: getattr(cfg.optim, k) for k in PAPER_OPTIM} == PAPER_OPTIM
    assert cfg.run.precision == "bf16"
    # the flow settings of the paper (no recipe overrides them)
    assert asdict(cfg.flow) == asdict(FlowConfig())
    assert (cfg.flow.p_mean, cfg.flow.p_std, cfg.flow.p_zero, cfg.flow.t_eps) == (-0.8, 0.8, 0.1, 0.05)
    assert cfg.flow.rel_weight == 0.1 and cfg.flow.prediction == "x" and cfg.flow.loss_space == "v"


@pytest.mark.parametrize("size", ["B", "L", "H"])
def test_stage2_starts_from_the_stage1_run_of_the_same_size(size: str):
    """Stage 2 is initialised from stage 1; the fixed table of the 16 x 16 grid is interpolated to 32 x 32."""
    s1, s2 = _recipe(1, size), _recipe(2, size)
    assert s1.run.init_from is None
    assert s2.run.init_from is not None
    assert Path(s2.run.init_from).parts[: len(Path(s1.run.out).parts)] == Path(s1.run.out).parts
    m = get_config(s2.model.name, resolution=s2.model.resolution, **s2.model.overrides)
    assert m.pos_ref_resolution == 256 and m.pos_mode == "interpolate" and m.grid == 32


@pytest.mark.parametrize("stage, size", RECIPES)
def test_learning_rate_at_every_step(stage: int, size: str):
    """lr = blr x global batch / 256 after the warm-up; before it, the per-iteration linear ramp from 0."""
    cfg = _recipe(stage, size)
    spe = 40  # steps per epoch (any)
    peak = PAPER_STAGE[stage]["blr"] * cfg.data.global_batch / 256
    warm = PAPER_STAGE[stage]["warmup_epochs"] * spe
    total = PAPER_EPOCHS[(stage, size)] * spe
    got = np.array([learning_rate(cfg, step, spe) for step in range(total)])
    steps = np.arange(total)
    want = peak * np.minimum(1.0, steps / warm) if warm else np.full(total, peak)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    if stage == 2:
        assert got.min() == got.max() == pytest.approx(4e-4)  # 1e-4 x 1024 / 256, constant from step 0
    else:
        assert got[0] == 0.0 and got[int(warm)] == pytest.approx(2e-4)  # 5e-5 x 1024 / 256


def test_linear_scaling_rule_follows_the_global_batch():
    """A recipe run with another global batch (e.g. a fixed per-GPU batch on other GPU counts) scales its lr
    linearly; blr stays the paper's."""
    base = _recipe(2, "H")
    half = _recipe(2, "H", ["data.global_batch=512"])
    quad = _recipe(1, "H", ["data.global_batch=4096"])
    assert learning_rate(half, 10, 100) == pytest.approx(learning_rate(base, 10, 100) / 2)
    assert learning_rate(half, 10, 100) == pytest.approx(1e-4 * 512 / 256)
    assert learning_rate(quad, 10**6, 100) == pytest.approx(5e-5 * 4096 / 256)


def test_rel_origin_is_a_recipe_field():
    assert _recipe(2, "B", ["flow.rel_origin=centroid"]).flow.rel_origin == "centroid"
    assert _recipe(2, "B").flow.rel_origin == "camera"
    with pytest.raises(ValueError, match="rel_origin"):
        _recipe(2, "B", ["flow.rel_origin=world"])


# ---- augmentation: the presets ----------------------------------------------------------------------------


@pytest.mark.parametrize("stage", ["stage1", "stage2"])
def test_augmentation_presets_are_the_papers(stage: str):
    cfg = AugmentConfig.preset(stage)
    assert {k: getattr(cfg, k) for k in PAPER_PHOTOMETRIC} == PAPER_PHOTOMETRIC
    assert cfg.flip_p == PAPER_FLIP_P and cfg.crop == "random"
    assert cfg.allow_native == (stage == "stage2")
    if stage == "stage2":
        assert cfg.downscale_p == PAPER_DOWNSCALE_P


def test_evaluation_preset_is_deterministic():
    cfg = AugmentConfig.preset("none")
    assert cfg.crop == "center" and not cfg.is_random


# ---- augmentation: properties of the output ---------------------------------------------------------------

S = 32


def _only(preset: AugmentConfig, **keep) -> AugmentConfig:
    """The preset with every photometric op off but those named (kept at the preset's values), no flip."""
    off = dict(
        jitter_p=0.0,
        blur_p=0.0,
        autocontrast_p=0.0,
        equalize_p=0.0,
        channel_permute_p=0.0,
        jpeg_p=0.0,
        grayscale_p=0.0,
    )
    for name in keep:
        off.pop(name)
    return replace(preset, flip_p=0.0, **off, **keep)


def _run(image: np.ndarray, cfg: AugmentConfig, n: int, tag: str) -> list[np.ndarray]:
    pts = np.zeros((S, S, 3), np.float32)
    mask = np.ones((S, S), np.uint8)
    return [augment(image, pts, mask, S, cfg, sample_rng(7, i, tag))[0] for i in range(n)]


def _total_variation(img: np.ndarray) -> float:
    x = img.astype(np.float64)
    return float(np.abs(np.diff(x, axis=0)).sum() + np.abs(np.diff(x, axis=1)).sum())


def test_blur_is_applied_to_about_one_sample_in_five():
    """Blur alone (the preset's probability): about 1 in 5 outputs of a checkerboard change, each of them
    smoother than the input. Sigmas below ~0.3 leave a uint8 image unchanged, hence the range below 0.2."""
    preset = AugmentConfig.preset("stage2")
    cfg = _only(preset, blur_p=preset.blur_p)
    board = ((np.indices((S, S)).sum(0) % 2) * 255).astype(np.uint8)[..., None].repeat(3, -1)
    outs = _run(board, cfg, 1500, "blur")
    changed = [o for o in outs if not np.array_equal(o, board)]
    rate = len(changed) / len(outs)
    assert 0.15 < rate < 0.225, rate
    assert all(_total_variation(o) < _total_variation(board) for o in changed)


def _hue(img: np.ndarray) -> float:
    r, g, b = (img.reshape(-1, 3).mean(0) / 255).tolist()
    return colorsys.rgb_to_hsv(r, g, b)[0]


def test_hue_shift_is_uniform_up_to_005_of_a_turn():
    """Colour jitter with brightness, contrast and saturation off: a pure red image's hue moves by at most
    0.05 of a turn (the paper's hue 0.05), the extremes are reached, and the shifts are centred on 0."""
    preset = AugmentConfig.preset("stage1")
    cfg = replace(_only(preset, jitter_p=preset.jitter_p), brightness=0.0, contrast=0.0, saturation=0.0)
    red = np.zeros((S, S, 3), np.uint8)
    red[..., 0] = 255
    shifts = np.array([(_hue(o) + 0.5) % 1.0 - 0.5 for o in _run(red, cfg, 400, "hue")])
    assert np.abs(shifts).max() <= 0.05 + 1 / 128  # + the hue quantisation of a uint8 image
    assert shifts.max() > 0.045 and shifts.min() < -0.045
    assert abs(shifts.mean()) < 0.005


def test_jpeg_quality_spans_40_to_100():
    """JPEG alone (the preset's probability): about 1 in 5 outputs change, and their errors span those of
    re-encoding the same (grey, textured) image at quality 40 and at quality 100, measured here with cv2."""
    preset = AugmentConfig.preset("stage2")
    cfg = _only(preset, jpeg_p=preset.jpeg_p)
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (S, S)).astype(np.float32), (0, 0), 1.0)
    image = np.clip(tex, 0, 255).astype(np.uint8)[..., None].repeat(3, -1)

    def err(a: np.ndarray) -> float:
        return float(np.abs(a.astype(np.float64) - image).mean())

    def at(q: int) -> float:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, q])
        assert ok
        return err(cv2.imdecode(buf, cv2.IMREAD_COLOR))

    errors = [err(o) for o in _run(image, cfg, 1000, "jpeg")]
    coded = [e for e in errors if e > 0]
    assert 0.15 < len(coded) / len(errors) < 0.25
    assert at(45) < at(40) and at(100) < at(95)  # the reference curve is monotone where it matters
    assert max(coded) <= 1.1 * at(40) and max(coded) >= at(45)  # qualities down to 40, not below
    assert min(coded) <= at(95) and min(coded) >= 0.5 * at(100)  # and up to 100
