"""The paper's loss, pinned on known inputs (issue 14): the v-loss clip at t -> 1, the default sky weight, the
flow constants, and the two origins of the relative point loss (``flow.rel_origin``).

Every case uses an oracle network whose error x_hat - x is known, so each expected value is written out by hand
from eqs. 5, 6 and 8 of the paper; defaults are used as shipped (no explicit argument where the default is the
thing under test)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from pointdit.model.flow import FlowConfig, camera_in_normalized_frame, predict, training_loss
from pointdit.model.normalize import normalize_points

# The paper's numbers (Sec. 3.1 and 3.3), written once.
PAPER_FLOW = dict(
    p_mean=-0.8,
    p_std=0.8,
    p_zero=0.1,
    t_eps=0.05,
    rel_weight=0.1,
    prediction="x",
    loss_space="v",
    noise_scale=1.0,
)
PAPER_SKY_WEIGHT = 0.01
PAPER_SKY_RADIUS = 3.0


class Offset(nn.Module):
    """x_hat = target + delta, whatever z and t: the error of every pixel is known."""

    def __init__(self, target: torch.Tensor, delta: torch.Tensor | float) -> None:
        super().__init__()
        self.target, self.delta = target, delta
        self.seen_t: list[torch.Tensor] = []

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        return image

    def forward(self, z, t, image=None, cond=None):
        self.seen_t.append(torch.as_tensor(t).clone())
        return self.target + self.delta


def _batch(b: int = 2, h: int = 4, w: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g), torch.randn(b, 3, h, w, generator=g), g


def test_flow_defaults_are_the_papers():
    cfg = FlowConfig()
    assert {k: getattr(cfg, k) for k in PAPER_FLOW} == PAPER_FLOW


def test_v_loss_at_t_097_divides_the_error_by_005():
    """At t = 0.97, 1 - t = 0.03 is below the clip: v_hat - v = (x_hat - x) / 0.05, so a per-coordinate error
    delta costs 3 (delta / 0.05)^2 per pixel; at t = 0.5 it costs 3 (delta / 0.5)^2 (the clip inactive)."""
    img, x, g = _batch()
    delta = 0.01
    t = torch.tensor([0.97, 0.5])
    eps = torch.randn(x.shape, generator=g)
    weights = torch.ones(2, 4, 4)
    cfg = FlowConfig()  # the shipped clip
    camera = torch.tensor([[0.0, 0.0, -2.0]]).repeat(2, 1)
    _, terms = training_loss(Offset(x, delta), img, x, weights, cfg, camera=camera, t=t, eps=eps)
    per_image = torch.tensor([3 * (delta / 0.05) ** 2, 3 * (delta / 0.5) ** 2])
    torch.testing.assert_close(terms["fm"], per_image.mean(), rtol=1e-5, atol=0)
    # the same division on the sampler's side: v_hat = (x_hat - z_t) / 0.05 at t = 0.97
    z = t.view(-1, 1, 1, 1) * x + (1 - t.view(-1, 1, 1, 1)) * eps
    x_hat, v_hat = predict(Offset(x, delta), z, t, img, cfg)
    torch.testing.assert_close(v_hat[0], (x_hat[0] - z[0]) / 0.05)
    torch.testing.assert_close(v_hat[1], (x_hat[1] - z[1]) / 0.5)


def test_default_sky_weight_is_001_in_the_loss():
    """normalize_points' default weights, fed to the loss: an error on a sky pixel costs 0.01 of the same
    error on a valid pixel, and nothing on an invalid one."""
    h = w = 4
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    depth = 2.0 + 0.1 * u
    pts = torch.stack([(u - 2) * depth / 4, (v - 2) * depth / 4, depth])[None]
    valid = torch.ones(1, h, w, dtype=torch.bool)
    sky = torch.zeros(1, h, w, dtype=torch.bool)
    sky[0, 0, 0] = True
    valid[0, 3, 3] = False
    norm = normalize_points(pts, valid, sky)  # defaults: the shipped sky weight and radius
    assert norm.weights[0, 0, 0].item() == pytest.approx(PAPER_SKY_WEIGHT, abs=1e-9)
    assert norm.weights[0, 3, 3].item() == 0.0 and norm.weights[0, 1, 1].item() == 1.0
    assert norm.points[0, :, 0, 0].norm().item() == pytest.approx(PAPER_SKY_RADIUS, rel=1e-6)
    cfg = FlowConfig(p_zero=1.0, rel_weight=0.0)  # t = 0: L_fm = sum_i w_i |x_hat_i - x_i|^2 / M
    camera = camera_in_normalized_frame(norm.centroid, norm.scale)

    def fm_with_error_at(i: int, j: int) -> float:
        delta = torch.zeros(1, 3, h, w)
        delta[0, :, i, j] = 0.5
        img = torch.zeros(1, 3, h, w)
        _, terms = training_loss(
            Offset(norm.points, delta), img, norm.points, norm.weights, cfg, torch.Generator(), camera
        )
        return float(terms["fm"])

    valid_cost, sky_cost, invalid_cost = (
        fm_with_error_at(1, 1),
        fm_with_error_at(0, 0),
        fm_with_error_at(3, 3),
    )
    assert valid_cost == pytest.approx(3 * 0.25 / (h * w), rel=1e-6)
    assert sky_cost == pytest.approx(PAPER_SKY_WEIGHT * valid_cost, rel=1e-5)
    assert invalid_cost == 0.0


def test_the_drawn_t_reaches_the_network():
    img, x, _ = _batch()
    t = torch.tensor([0.25, 0.75])
    net = Offset(x, 0.0)
    training_loss(
        net, img, x, torch.ones(2, 4, 4), FlowConfig(rel_origin="centroid"), t=t, eps=torch.zeros_like(x)
    )
    assert torch.equal(net.seen_t[0], t)


# -- the relative point loss: |x_i| from the camera (default) or from the centroid ------------------------------


def _scene(scale: float = 1.0):
    """A metric point map (1, 3, 6, 8): a slanted plane in front of a pinhole camera at the origin."""
    h, w = 6, 8
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    depth = 1.5 + 0.3 * u + 0.1 * v
    pts = torch.stack([(u - w / 2) * depth / 6, (v - h / 2) * depth / 6, depth])[None] * scale
    ones = torch.ones(1, h, w, dtype=torch.bool)
    return pts, ones, ~ones


def test_camera_is_at_minus_mu_over_s_after_normalisation():
    """x_tilde - c = X / s for every valid pixel: measured from c, the normalised map is the camera-frame map
    in units of its scale."""
    pts, valid, sky = _scene()
    norm = normalize_points(pts, valid, sky)
    mu = pts.mean((2, 3))
    s = (pts - mu[:, :, None, None]).norm(dim=1).mean()
    camera = camera_in_normalized_frame(norm.centroid, norm.scale)
    torch.testing.assert_close(camera, -mu / s)
    torch.testing.assert_close(norm.points - camera.view(1, 3, 1, 1), pts / s, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("origin", ["camera", "centroid"])
def test_relative_loss_divides_by_the_distance_from_its_origin(origin: str):
    """L_rel = mean_i 3 delta / (|x_i - o| + xi) for a uniform error delta: o = -mu / s (the camera) or 0 (the
    centroid), written from the metric map by hand. The two differ, and both are scale-invariant."""
    pts, valid, sky = _scene()
    delta, xi = 0.02, FlowConfig().rel_xi
    mu = pts.mean((2, 3))
    s = (pts - mu[:, :, None, None]).norm(dim=1).mean()
    dist = {"camera": pts.norm(dim=1) / s, "centroid": (pts - mu[:, :, None, None]).norm(dim=1) / s}
    want = {k: (3 * delta / (d + xi)).mean() for k, d in dist.items()}
    assert abs(float(want["camera"] - want["centroid"])) > 0.1 * float(want["camera"])

    cfg = FlowConfig(p_zero=1.0, rel_origin=origin)
    for scale in (1.0, 37.0):
        norm = normalize_points(pts * scale, valid, sky)
        camera = camera_in_normalized_frame(norm.centroid, norm.scale)
        _, terms = training_loss(
            Offset(norm.points, delta), torch.zeros_like(pts), norm.points, norm.weights, cfg, None, camera
        )
        torch.testing.assert_close(terms["rel"], want[origin], rtol=1e-4, atol=0)


def test_rel_origin_default_and_validation():
    """The default measures from the camera, which the loss then needs; no silent fallback to the centroid."""
    assert FlowConfig().rel_origin == "camera"
    img, x, _ = _batch()
    with pytest.raises(ValueError, match="rel_origin='camera' needs camera"):
        training_loss(Offset(x, 0.1), img, x, torch.ones(2, 4, 4), FlowConfig(), torch.Generator())
    with pytest.raises(ValueError, match="rel_origin"):
        FlowConfig(rel_origin="world")
    assert "rel_origin" in {f.name for f in dataclasses.fields(FlowConfig)}
