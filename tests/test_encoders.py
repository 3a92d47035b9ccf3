"""pointdit.model.encoders: a tiny DINOv3 written with save_pretrained, loaded back, and checked layer by layer
against transformers' own DINOv3ViTBackbone; the linear patch embedding."""

from __future__ import annotations

import warnings

import pytest
import torch
import torch.nn.functional as F
from transformers import DINOv3ViTBackbone, DINOv3ViTConfig, DINOv3ViTModel

from pointdit.model.configs import get_config
from pointdit.model.encoders import DINOv3Encoder, LinearEncoder, build_encoder, load_dinov3, uniform_layers
from pointdit.model.network import build_model, patchify

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


@pytest.fixture(scope="module")
def dinov3_dir(tmp_path_factory):
    torch.manual_seed(0)
    cfg = DINOv3ViTConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=4,
        num_attention_heads=2,
        patch_size=16,
        num_register_tokens=4,
        layerscale_value=0.5,
    )
    model = DINOv3ViTModel(cfg)
    path = tmp_path_factory.mktemp("dinov3-tiny")
    model.save_pretrained(path)
    return str(path)


def images(b=2, h=64, w=48, seed=0):
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


def test_loads_the_saved_weights(dinov3_dir):
    saved = DINOv3ViTModel.from_pretrained(dinov3_dir)
    enc = build_encoder(get_config("tiny", encoder="dinov3"), dinov3_dir)
    assert isinstance(enc, DINOv3Encoder)
    for (name, a), (_, b) in zip(saved.state_dict().items(), enc.model.state_dict().items()):
        assert torch.equal(a, b), name
    assert enc.layers == (0, 1, 2, 3) == uniform_layers(4)


@pytest.mark.parametrize("layers", [(0, 1, 2, 3), (1, 3), (2,)])
def test_selected_layers_match_transformers_backbone(dinov3_dir, layers):
    """HF's DINOv3ViTBackbone (stage k+1 = block k, final norm applied, prefix dropped) is the reference."""
    enc = build_encoder(get_config("tiny", encoder="dinov3", dinov3_layers=layers), dinov3_dir)
    img = images()
    tokens = enc(img)
    assert tokens.shape == (2, 4 * 3, 32 * len(layers))
    backbone = DINOv3ViTBackbone.from_pretrained(dinov3_dir, out_indices=[k + 1 for k in layers]).eval()
    with torch.no_grad():
        maps = backbone(pixel_values=(img - MEAN) / STD).feature_maps
    want = torch.cat([m.flatten(2).transpose(1, 2) for m in maps], dim=-1)
    torch.testing.assert_close(tokens, want, atol=1e-5, rtol=1e-5)


def test_hidden_state_indexing_and_norm_switch(dinov3_dir):
    hf = DINOv3ViTModel.from_pretrained(dinov3_dir).eval()
    img = images()
    with torch.no_grad():
        out = hf(pixel_values=(img - MEAN) / STD, output_hidden_states=True)
    assert len(out.hidden_states) == 5  # embeddings + 4 blocks
    last = build_encoder(get_config("tiny", encoder="dinov3", dinov3_layers=(3,)), dinov3_dir)
    torch.testing.assert_close(last(img), out.last_hidden_state[:, 5:], atol=1e-5, rtol=1e-5)
    raw = build_encoder(
        get_config("tiny", encoder="dinov3", dinov3_layers=(0, 2), dinov3_norm=False), dinov3_dir
    )
    want = torch.cat([out.hidden_states[1][:, 5:], out.hidden_states[3][:, 5:]], dim=-1)
    torch.testing.assert_close(raw(img), want, atol=1e-5, rtol=1e-5)


def test_stays_frozen_and_in_eval_mode(dinov3_dir):
    model = build_model(get_config("tiny", encoder="dinov3"), encoder_weights=dinov3_dir)
    model.train()
    assert model.training and not model.encoder.model.training
    img = images(h=64, w=64)
    a, b = model.encoder(img), model.encoder(img)
    assert torch.equal(a, b) and not a.requires_grad
    # the check above is meaningful: in train mode DINOv3 jitters its RoPE coordinates
    hf = model.encoder.model.train()
    x = (img - MEAN) / STD
    with torch.no_grad():
        outs = [hf(pixel_values=x).last_hidden_state for _ in range(4)]
    hf.eval()
    assert any(not torch.allclose(outs[0], o) for o in outs[1:])
    trainable = {id(p) for p in model.trainable_parameters()}
    assert not any(id(p) in trainable for p in model.encoder.parameters())


def test_tokens_follow_the_trunk_grid(dinov3_dir):
    model = build_model(get_config("tiny", encoder="dinov3"), encoder_weights=dinov3_dir)  # trunk patch 8
    img = images(h=64, w=64)
    enc = model.encoder(img)  # 4 x 4 DINOv3 tokens
    cond = model.encode_image(img)  # 8 x 8 trunk tokens: each DINOv3 token covers 2 x 2 trunk patches
    assert cond.shape == (2, 64, 128)
    grid = cond.transpose(1, 2).reshape(2, 128, 8, 8)
    torch.testing.assert_close(grid[:, :, 2:4, 6:8], enc[:, 4 * 1 + 3, :, None, None].expand(2, 128, 2, 2))


def test_missing_weights_are_a_clear_error(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="does not exist") as err:
        build_model(get_config("B"), encoder_weights=str(missing))
    msg = str(err.value)
    assert (
        str(missing) in msg and "facebook/dinov3-vitb16-pretrain-lvd1689m" in msg and "save_pretrained" in msg
    )
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_dinov3(tmp_path / "empty", "vitb16")


def test_weights_of_another_size_are_refused(dinov3_dir):
    with pytest.raises(ValueError, match="hidden_size=32"):
        load_dinov3(dinov3_dir, "vitb16")


def test_bad_inputs(dinov3_dir):
    enc = build_encoder(get_config("tiny", encoder="dinov3"), dinov3_dir)
    with pytest.raises(ValueError, match="multiple of its patch size 16"):
        enc(torch.rand(1, 3, 70, 64))
    with pytest.raises(ValueError, match="block indices below 4"):
        build_encoder(get_config("tiny", encoder="dinov3", dinov3_layers=(1, 4)), dinov3_dir)


def test_building_without_weights_warns():
    with pytest.warns(UserWarning, match="without weights"):
        build_encoder(get_config("tiny", encoder="dinov3"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build_model(get_config("L"), device="meta")  # counting shapes is not a mistake


def test_linear_encoder_is_a_per_patch_linear_map():
    enc = LinearEncoder(8, 24)
    assert all(p.requires_grad for p in enc.parameters()) and not enc.frozen
    img = images(h=32, w=16)
    tokens = enc(img)
    assert tokens.shape == (2, 8, 24)
    w = enc.proj.weight.permute(0, 2, 3, 1).reshape(24, -1)  # (out, p, p, C) like patchify
    torch.testing.assert_close(
        tokens, F.linear(patchify(img * 2 - 1, 8), w, enc.proj.bias), atol=1e-5, rtol=1e-5
    )
