"""pointdit.model.network and pointdit.model.configs: init, shapes, positions, checkpoints, parameter counts, FLOPs."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
import torch.nn.functional as F

from pointdit.model.configs import ModelConfig, get_config
from pointdit.model.network import (
    RoPE2D,
    build_model,
    flops_breakdown,
    flops_per_sample,
    interpolate_pos_embed,
    interpolated_positions,
    parameter_counts,
    patchify,
    sincos_2d,
    unpatchify,
)


def tiny(**overrides):
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a DINOv3 without weights warns; random features are fine here
        return build_model(get_config("tiny", **overrides))


def randomise(model: torch.nn.Module, seed: int = 1) -> None:
    """Give the zero-initialised layers values, so that outputs depend on every input."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.trainable_parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))


def test_a_fresh_model_predicts_zeros():
    for overrides in ({}, {"point_embed_bottleneck": 16}, {"encoder": "dinov3"}, {"global_cond": True}):
        model = tiny(**overrides)
        out = model(torch.randn(2, 3, 64, 64), torch.rand(2), image=torch.rand(2, 3, 64, 64))
        assert out.shape == (2, 3, 64, 64)
        assert torch.equal(out, torch.zeros_like(out)), overrides


def test_gradients_reach_the_head_and_not_the_frozen_encoder():
    model = tiny(encoder="dinov3")
    out = model(torch.randn(2, 3, 64, 64), torch.rand(2), image=torch.rand(2, 3, 64, 64))
    (out - torch.randn_like(out)).pow(2).mean().backward()
    assert model.final_layer.linear.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.encoder.parameters())
    assert not any(p.requires_grad for p in model.encoder.parameters())


def test_patchify_order_and_inverse():
    x = torch.randn(2, 3, 16, 24)
    tokens = patchify(x, 8)
    assert tokens.shape == (2, 6, 192)
    # token 4 = row 1, column 1; each token is (p, p, C) flattened
    torch.testing.assert_close(tokens[1, 4].view(8, 8, 3), x[1, :, 8:16, 8:16].permute(1, 2, 0))
    assert torch.equal(unpatchify(tokens, 8, 2, 3), x)


@pytest.mark.parametrize(
    "name,trunk_m,encoder_m",
    [("B", 133.67, 85.66), ("L", 463.62, 303.13), ("H", 959.84, 840.59)],
)
def test_parameter_counts_match_the_paper(name, trunk_m, encoder_m):
    cfg = get_config(name)
    model = build_model(cfg, device="meta")
    counts = parameter_counts(model)
    total_m = counts["total"] / 1e6
    assert abs(total_m / cfg.paper_params_m - 1) < 0.02, (name, total_m, cfg.paper_params_m)
    # model.md section 3's breakdown: the trunk is what trains, DINOv3 is frozen
    assert abs(counts["trainable"] / 1e6 - trunk_m) < 0.01
    assert abs(counts["encoder"] / 1e6 - encoder_m) < 0.01
    assert counts["trainable"] + counts["encoder"] == counts["total"]
    assert model.encoder.out_dim == 4 * cfg.hidden  # D_DINOv3 = D_JiT: the fused input is 5D
    assert model.fuse.in_features == 5 * cfg.hidden


def test_flops_match_model_md():
    # model.md 4.1 (GFLOPs): B@256 48.0 + 47.1, L@512 735.4 + 727.2, H@512 1481 + 1902
    for name, res, trunk, enc in [("B", 256, 48.0, 47.1), ("L", 512, 735.4, 727.2), ("H", 512, 1481, 1902)]:
        f = flops_breakdown(get_config(name), res)
        assert abs(f["trunk"] / 1e9 / trunk - 1) < 0.005 and abs(f["encoder"] / 1e9 / enc - 1) < 0.005
        assert f["train"] == pytest.approx(3 * f["trunk"] + f["encoder"])
        assert flops_per_sample(get_config(name), res) == pytest.approx(f["trunk"] + f["encoder"])
    # attention makes the trunk grow faster than the token count
    assert flops_per_sample(get_config("B"), 512) > 4 * flops_per_sample(get_config("B"), 256)


def test_interpolating_the_table_to_its_own_grid_is_the_identity():
    table = sincos_2d(64, 16, 16).unsqueeze(0)
    assert torch.equal(interpolate_pos_embed(table, 16), table)


def test_bicubic_interpolation_samples_the_table_at_fractional_positions():
    d, g0, g = 64, 16, 32
    up = interpolate_pos_embed(sincos_2d(d, g0, g0), g)[0].view(g, g, d)
    pos = interpolated_positions(g, g0)  # (i + 0.5) / 2 - 0.5
    assert pos[0] == pytest.approx(-0.25) and pos[-1] == pytest.approx(15.25)
    # The first quarter of channels is sin(omega * column). Bicubic samples them at the nominal fractional
    # positions up to PyTorch's kernel (a = -0.75), which wobbles by < 0.05 patch even on a linear ramp.
    omega = 1.0 / 10000 ** (torch.arange(d // 4, dtype=torch.float64) / (d / 4))
    inner = slice(3, 29)  # columns whose four bicubic taps lie inside the 16-grid (the border is clamped)
    got = up[5, inner, : d // 4].double()
    err = (got - torch.sin(pos[inner, None] * omega)).abs().amax(0)
    assert (err <= 0.05 * omega + 1e-5).all(), err / omega
    # and nowhere near the regenerated integer grid 0..31 ("extend")
    assert (got[-1, 8:] - torch.sin(28.0 * omega[8:])).abs().max() > 10 * err[8:].max()


def test_set_resolution_rebuilds_consistent_positions():
    model = tiny()
    ref = model.pos_embed.clone()
    model.set_resolution(128)
    assert model.pos_embed.shape == (1, 256, 192) and model.grid == (16, 16)
    assert model.config.resolution == 128 and model.config.pos_ref_resolution == 64
    native = tiny(resolution=128)  # same reference resolution (64): same interpolated tables
    assert torch.equal(model.pos_embed, native.pos_embed) and torch.equal(model.rope.cos, native.rope.cos)
    torch.testing.assert_close(model.pos_embed, interpolate_pos_embed(ref, 16))
    # RoPE takes the same positions: the first row frequency (1.0) of token (r, 0) rotates by pos_r
    rows = interpolated_positions(16, 8)
    torch.testing.assert_close(model.rope.cos[::16, 0].double(), rows.cos(), atol=1e-6, rtol=0)
    model.set_resolution(64)
    assert torch.equal(model.pos_embed, ref)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        model.set_resolution(100)
    with pytest.raises(ValueError, match="set_resolution"):
        model(torch.zeros(1, 3, 128, 128), torch.zeros(1), image=torch.zeros(1, 3, 128, 128))


def test_extend_mode_regenerates_integer_positions():
    model = tiny(resolution=128, pos_mode="extend")
    torch.testing.assert_close(model.pos_embed[0], sincos_2d(192, 16, 16))
    torch.testing.assert_close(
        model.rope.cos[::16, 0].double(), torch.arange(16.0).double().cos(), atol=1e-6, rtol=0
    )


def test_rope_scores_depend_only_on_the_offset():
    rope = RoPE2D(16)
    rope.set_grid(torch.arange(6.0), torch.arange(6.0))
    g = torch.Generator().manual_seed(0)
    q = torch.randn(1, 1, 1, 16, generator=g).expand(1, 1, 36, 16)
    k = torch.randn(1, 1, 1, 16, generator=g).expand(1, 1, 36, 16)
    s = (rope(q) @ rope(k).transpose(-1, -2))[0, 0]

    def idx(r, c):
        return 6 * r + c

    assert s[idx(1, 2), idx(3, 1)] == pytest.approx(s[idx(2, 4), idx(4, 3)].item(), abs=1e-5)
    assert s[idx(0, 0), idx(5, 5)] == pytest.approx(s[idx(0, 0) + 0, idx(5, 5)].item())
    assert abs(s[idx(1, 2), idx(3, 1)] - s[idx(1, 2), idx(3, 2)]) > 1e-3  # but it does depend on it
    torch.testing.assert_close(rope(q).norm(dim=-1), q.norm(dim=-1))  # a rotation


def test_stage1_checkpoint_loads_into_a_stage2_model():
    small = tiny()
    randomise(small)
    state = small.trainable_state_dict()
    assert not any(k in state for k in ("pos_embed", "rope.cos", "rope.sin"))  # derived, not stored
    big = tiny(resolution=128)
    big.load_trainable_state_dict(state)
    img = torch.rand(1, 3, 128, 128)
    assert big(torch.randn(1, 3, 128, 128), torch.tensor([0.3]), image=img).abs().sum() > 0
    big.set_resolution(64)
    z, t, img = torch.randn(2, 3, 64, 64), torch.rand(2), torch.rand(2, 3, 64, 64)
    torch.testing.assert_close(big(z, t, image=img), small(z, t, image=img))
    with pytest.raises(KeyError, match="mismatch"):
        big.load_trainable_state_dict({k: v for k, v in state.items() if not k.startswith("fuse")})


def test_trainable_state_excludes_only_the_frozen_encoder():
    frozen = tiny(encoder="dinov3")
    assert not any(k.startswith("encoder.") for k in frozen.trainable_state_dict())
    assert any(k.startswith("encoder.") for k in frozen.state_dict())
    n = sum(p.numel() for p in frozen.trainable_parameters())
    assert (
        n
        == parameter_counts(frozen)["trainable"]
        == parameter_counts(frozen)["total"] - sum(p.numel() for p in frozen.encoder.parameters())
    )
    frozen.requires_grad_(True)  # even then the encoder stays out of the optimiser / EMA set
    assert sum(p.numel() for p in frozen.trainable_parameters()) == n
    linear = tiny()
    assert any(k.startswith("encoder.") for k in linear.trainable_state_dict())  # the linear embed trains


def test_patch_32_pools_the_dinov3_tokens():
    model = tiny(encoder="dinov3", patch_size=32, resolution=128, pos_ref_resolution=128)
    img = torch.rand(2, 3, 128, 128)
    tokens = model.encoder(img)  # 8 x 8 DINOv3 grid
    cond = model.encode_image(img)  # 4 x 4 trunk grid
    grid = tokens.transpose(1, 2).reshape(2, -1, 8, 8)
    want = F.avg_pool2d(grid, 2).flatten(2).transpose(1, 2)
    torch.testing.assert_close(cond, want)
    randomise(model)
    assert model(torch.randn(2, 3, 128, 128), torch.rand(2), cond=cond).shape == (2, 3, 128, 128)


def test_bf16_autocast_and_gradient_checkpointing():
    model = tiny()
    randomise(model)
    z, t, img = torch.randn(2, 3, 64, 64), torch.rand(2), torch.rand(2, 3, 64, 64)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(z, t, image=img)
    torch.testing.assert_close(out.float(), model(z, t, image=img), atol=0.1, rtol=0.1)
    model.train()
    model(z, t, image=img).square().mean().backward()
    plain = [p.grad.clone() for p in model.trainable_parameters()]
    model.zero_grad()
    model.config.grad_checkpoint = True
    model(z, t, image=img).square().mean().backward()
    for a, p in zip(plain, model.trainable_parameters()):
        torch.testing.assert_close(p.grad, a)


def test_configs():
    b = get_config("B")
    assert (b.depth, b.hidden, b.heads, b.ffn_hidden, b.patch_size) == (12, 768, 12, 2048, 16)
    assert get_config("L").ffn_hidden == 2730 and get_config("H").ffn_hidden == 3413
    assert get_config("H").proj_drop == 0.2 and get_config("L").dinov3_layers == (5, 11, 17, 23)
    assert get_config("B", hidden=384, heads=6).ffn_hidden == 1024  # derived sizes follow overrides
    assert get_config("B", resolution=512).pos_ref_resolution == 256
    cfg = get_config("tiny", resolution=128)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(KeyError, match="unknown model config"):
        get_config("XL")
    with pytest.raises(ValueError, match="multiple of 4"):
        get_config("tiny", heads=32)  # head dim 6
    with pytest.raises(ValueError, match="not a multiple of patch"):
        get_config("tiny", resolution=60)


def test_meta_model_builds_fast_and_has_the_512_grid():
    model = build_model(get_config("H", resolution=512), device="meta")
    assert model.pos_embed.shape == (1, 1024, 1280) and model.rope.cos.shape == (1024, 80)
    assert math.isclose(parameter_counts(model)["total"] / 1e6, 1800.44, abs_tol=0.01)
