"""The paper's network wires, pinned as properties (issue 14): each test fails if one wire of Sec. 3.2 is cut.

* positions: without any position signal the trunk is equivariant to a cyclic shift of the patch grid (every
  op is per token or attention); the 2-D RoPE alone and the added sin-cos table alone must each break that;
* time: the output changes when only t changes (adaLN on the t embedding);
* DINOv3: four uniformly spaced blocks (DPT's rule: every depth/4-th block, ending at the last), an encoder
  of the variant's own size and width, tokens concatenated to N x 4D.
"""

from __future__ import annotations

import pytest
import torch

from pointdit.model.configs import get_config
from pointdit.model.encoders import DINOV3_PRESETS
from pointdit.model.network import PointDiT, build_model

RES = 32  # tiny: patch 8, a 4 x 4 token grid


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def model() -> PointDiT:
    """A tiny PointDiT whose zero-initialised layers (adaLN, head) are perturbed, so that every path carries
    signal."""
    torch.manual_seed(0)
    m = build_model(get_config("tiny", resolution=RES, pos_ref_resolution=RES)).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in m.trainable_parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    return m


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(1, 3, RES, RES, generator=g)
    img = torch.rand(1, 3, RES, RES, generator=g)
    return z, img, torch.tensor([0.3])


def _shift_gap(m: PointDiT) -> float:
    """max |F(shift z, shift c) - shift F(z, c)| / max |F| for a cyclic shift by one patch to the right."""
    z, img, t = _inputs()
    p = m.patch_size

    def roll(x: torch.Tensor) -> torch.Tensor:
        return torch.roll(x, shifts=p, dims=-1)

    with torch.no_grad():
        out = m(z, t, image=img)
        moved = m(roll(z), t, image=roll(img))
    return float((moved - roll(out)).abs().max() / out.abs().max())


class _Positions:
    """Temporarily replace the model's position tables: the sin-cos table by zeros and / or RoPE by the
    identity rotation (cos 1, sin 0)."""

    def __init__(self, m: PointDiT, table: bool, rope: bool) -> None:
        self.m, self.table, self.rope = m, table, rope

    def __enter__(self) -> PointDiT:
        m = self.m
        self.saved = (m.pos_embed, m.rope.cos, m.rope.sin)
        if not self.table:
            m.pos_embed = torch.zeros_like(m.pos_embed)
        if not self.rope:
            m.rope.cos, m.rope.sin = torch.ones_like(m.rope.cos), torch.zeros_like(m.rope.sin)
        return m

    def __exit__(self, *exc) -> None:
        self.m.pos_embed, self.m.rope.cos, self.m.rope.sin = self.saved


def test_without_positions_the_trunk_is_shift_equivariant(model):
    """The control for the two tests below: with both position signals off, a shifted input gives the shifted
    output (to float32 rounding), so any asymmetry they find comes from the positions alone."""
    with _Positions(model, table=False, rope=False) as m:
        assert _shift_gap(m) < 1e-5


def test_rope_alone_breaks_shift_equivariance(model):
    """RoPE is applied to q and k in every attention layer: with the sin-cos table zeroed, the shifted input
    must still give a different (not merely shifted) output."""
    with _Positions(model, table=False, rope=True) as m:
        assert _shift_gap(m) > 1e-3


def test_sincos_table_alone_breaks_shift_equivariance(model):
    """The fixed 2-D sin-cos table is added to the fused tokens: with RoPE made the identity, the shifted input
    must still give a different output."""
    with _Positions(model, table=True, rope=False) as m:
        assert _shift_gap(m) > 1e-3


def test_the_added_table_is_the_2d_sincos_of_the_grid(model):
    """Of the fused tokens, exactly the 2-D sin-cos table of the token grid is added: MAE's layout, the first
    half of the channels encodes the column, the second half the row, base 10000."""
    d, (gh, gw) = model.config.hidden, model.grid
    table = model.pos_embed.reshape(gh, gw, d).double()
    quarter = d // 4
    omega = 1.0 / 10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter)
    col = torch.arange(gw, dtype=torch.float64)[:, None] * omega
    row = torch.arange(gh, dtype=torch.float64)[:, None] * omega
    torch.testing.assert_close(table[0, :, :quarter], col.sin(), atol=1e-6, rtol=0)
    torch.testing.assert_close(table[0, :, quarter : 2 * quarter], col.cos(), atol=1e-6, rtol=0)
    torch.testing.assert_close(table[:, 0, 2 * quarter : 3 * quarter], row.sin(), atol=1e-6, rtol=0)
    torch.testing.assert_close(table[:, 0, 3 * quarter :], row.cos(), atol=1e-6, rtol=0)


def test_output_depends_on_t(model):
    """x_hat = F(z_t, t | c): with z_t and the image fixed, another t gives another prediction."""
    z, img, _ = _inputs()
    with torch.no_grad():
        outs = [model(z, torch.tensor([t]), image=img) for t in (0.0, 0.3, 0.9)]
    scale = float(outs[0].abs().max())
    assert scale > 0
    for a, b in ((0, 1), (1, 2), (0, 2)):
        assert float((outs[a] - outs[b]).abs().max()) > 1e-3 * scale, (a, b)


# -- the DINOv3 branch ------------------------------------------------------------------------------------------

# The paper's pairing: the encoder scales with the variant (ViT-L features for PointDiT-L), the same patch size
# 16 and embedding dimension D in both branches.
VARIANTS = [("B", "vitb16"), ("L", "vitl16"), ("H", "vith16plus")]


@pytest.mark.parametrize("name, encoder", VARIANTS)
def test_four_uniformly_spaced_dinov3_layers(name: str, encoder: str):
    """DPT's selection: blocks depth/4 - 1, 2 depth/4 - 1, ... depth - 1 (0-based), i.e. four picks with the
    same gap depth/4 from the stem, the last one the final block. (8, 9, 10, 11) for B or the
    (4, 11, 17, 23) variant for L both fail it."""
    cfg = get_config(name)
    assert cfg.encoder == "dinov3" and cfg.dinov3 == encoder
    depth = DINOV3_PRESETS[encoder]["num_hidden_layers"]
    layers = cfg.dinov3_layers
    assert layers is not None and len(layers) == 4
    gaps = [b - a for a, b in zip((-1,) + tuple(layers), layers)]
    assert gaps == [depth // 4] * 4 and depth % 4 == 0, (layers, depth)


@pytest.mark.parametrize("name, encoder", VARIANTS)
def test_built_encoder_uses_those_layers_and_the_trunk_width(name: str, encoder: str):
    """The model as built (meta device: shapes only) takes the config's four blocks and fuses N x 4D image
    tokens with N x D point tokens (a 5D -> D linear), D being both the trunk's and the encoder's width."""
    cfg = get_config(name)
    m = build_model(cfg, device="meta")
    d = DINOV3_PRESETS[encoder]["hidden_size"]
    assert m.encoder.layers == cfg.dinov3_layers
    assert cfg.hidden == d and m.encoder.out_dim == 4 * d
    assert cfg.patch_size == 16 == m.encoder.patch_size
    assert tuple(m.fuse.weight.shape) == (d, 5 * d)
