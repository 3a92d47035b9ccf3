"""pointdit.model.flow: time sampling, the loss against hand-computed values, the Euler sampler against an oracle
denoiser (straight-line transport), and a tiny PointDiT overfitting one batch."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from pointdit.model.configs import get_config
from pointdit.model.flow import FlowConfig, sample, sample_t, training_loss
from pointdit.model.network import build_model


class Oracle(nn.Module):
    """A perfect denoiser of one fixed target: x_hat = target (or the matching v). Records its inputs."""

    def __init__(self, target: torch.Tensor, prediction: str = "x", offset: float = 0.0) -> None:
        super().__init__()
        self.target, self.prediction, self.offset = target, prediction, offset
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.encodes = 0

    def encode_image(self, image):
        self.encodes += 1
        return image

    def forward(self, z, t, image=None, cond=None):
        self.calls.append((z.clone(), t.clone()))
        x = self.target + self.offset
        if self.prediction == "x":
            return x
        return (x - z) / (1 - t.view(-1, 1, 1, 1))


CENTROID = FlowConfig(rel_origin="centroid")  # these batches carry no camera: L_rel from the centroid


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def tiny_model(res=32, seed=0):
    torch.manual_seed(seed)
    return build_model(get_config("tiny", resolution=res, pos_ref_resolution=res))


def randomise(model, seed=1):
    g = gen(seed)
    with torch.no_grad():
        for p in model.trainable_parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))


def test_time_distribution():
    cfg = FlowConfig()
    t = sample_t(200_000, cfg, gen())
    zero = t == 0
    assert abs(zero.float().mean().item() - 0.1) < 0.005
    logit = torch.logit(t[~zero].double())
    assert abs(logit.mean().item() + 0.8) < 0.01 and abs(logit.std().item() - 0.8) < 0.01
    assert torch.equal(t, sample_t(200_000, cfg, gen()))  # seeded
    assert (sample_t(10_000, FlowConfig(p_zero=0.0), gen()) > 0).all()
    assert (sample_t(10, FlowConfig(deterministic=True), gen()) == 0).all()
    shifted = sample_t(100_000, FlowConfig(p_mean=-1.6, p_zero=0.5), gen())
    assert abs((shifted == 0).float().mean().item() - 0.5) < 0.01


def test_euler_follows_the_straight_line_and_lands_on_the_target():
    b, target = 2, torch.randn(2, 3, 8, 8, generator=gen(3))
    for steps in (1, 2, 4, 25):  # 25 steps: the last one starts at 1 - t = 0.04 < t_eps
        oracle = Oracle(target)
        out = sample(oracle, torch.rand(b, 3, 8, 8), steps=steps, generator=gen(5))
        z0 = torch.randn(b, 3, 8, 8, generator=gen(5))
        assert oracle.encodes == 1 and len(oracle.calls) == steps  # the encoder runs once per image
        for i, (z, t) in enumerate(oracle.calls):
            ti = i / steps
            assert torch.allclose(t, torch.full((b,), ti))
            torch.testing.assert_close(z, ti * target + (1 - ti) * z0, atol=1e-5, rtol=1e-5)
        if steps <= 20:
            torch.testing.assert_close(out, target, atol=1e-5, rtol=1e-5)
        else:  # last step: v_hat = (x - z) / max(1/25, 0.05), so it covers 0.8 of the remaining way
            z_last = (1 - 1 / steps) * target + z0 / steps
            torch.testing.assert_close(out, z_last + 0.8 * (target - z_last), atol=1e-5, rtol=1e-5)


def test_v_prediction_sampler():
    target = torch.randn(1, 3, 8, 8, generator=gen(3))
    oracle = Oracle(target, prediction="v")
    out = sample(oracle, torch.rand(1, 3, 8, 8), steps=3, generator=gen(1), cfg=FlowConfig(prediction="v"))
    torch.testing.assert_close(out, target, atol=1e-5, rtol=1e-5)


def test_one_step_sampling_returns_x_hat_of_the_noise():
    model = tiny_model()
    randomise(model)
    img = torch.rand(2, 3, 32, 32, generator=gen(2))
    out = sample(model, img, steps=1, init="noise", generator=gen(7))
    eps = torch.randn(2, 3, 32, 32, generator=gen(7))
    with torch.no_grad():
        x_hat = model(eps, torch.zeros(2), image=img)
    assert torch.equal(out, x_hat) and out.abs().sum() > 0
    other = sample(model, img, steps=1, init="noise", generator=gen(8))
    assert not torch.allclose(out, other)  # the seed matters


def test_zeros_init_is_deterministic():
    model = tiny_model()
    randomise(model)
    img = torch.rand(2, 3, 32, 32, generator=gen(2))
    a = sample(model, img, steps=3, init="zeros")
    torch.manual_seed(123)
    b = sample(model, img, steps=3, init="zeros")
    assert torch.equal(a, b)
    with torch.no_grad():
        x_hat = model(torch.zeros(2, 3, 32, 32), torch.zeros(2), image=img)
    assert torch.equal(sample(model, img, steps=1, init="zeros"), x_hat)


def test_sampler_uses_eval_mode_and_restores_it():
    model = build_model(get_config("H", depth=4, hidden=128, heads=4, encoder="linear", resolution=32))
    randomise(model)
    model.train()  # proj dropout 0.2 would make sampling random in train mode
    img = torch.rand(1, 3, 32, 32)
    assert torch.equal(sample(model, img, init="zeros"), sample(model, img, init="zeros"))
    assert model.training


def loss_inputs(seed=0):
    g = gen(seed)
    x = torch.randn(2, 3, 8, 8, generator=g)
    w = torch.where(torch.rand(2, 8, 8, generator=g) < 0.3, 0.01, 1.0)
    w[:, :2] = 0.0
    return torch.rand(2, 3, 8, 8, generator=g), x, w


def test_loss_at_pure_noise_is_the_weighted_point_error():
    img, x, w = loss_inputs()
    delta = 0.1
    cfg = FlowConfig(p_zero=1.0, rel_origin="centroid")  # t = 0: v_hat - v = x_hat - x
    loss, terms = training_loss(Oracle(x, offset=delta), img, x, w, cfg, gen())
    fm = (w * 3 * delta**2).mean(dim=(1, 2)).mean()
    rel = (w * 3 * delta / (x.norm(dim=1) + cfg.rel_xi)).mean(dim=(1, 2)).mean()
    torch.testing.assert_close(terms["fm"], fm)
    torch.testing.assert_close(terms["rel"], rel)
    torch.testing.assert_close(loss, fm + 0.1 * rel)
    origin = torch.tensor([[1.0, 2.0, -3.0], [0.0, 0.0, -5.0]])
    cam_cfg = FlowConfig(p_zero=1.0, rel_origin="camera")
    _, moved = training_loss(Oracle(x, offset=delta), img, x, w, cam_cfg, gen(), camera=origin)
    rel_cam = (w * 3 * delta / ((x - origin.view(2, 3, 1, 1)).norm(dim=1) + cfg.rel_xi)).mean((1, 2)).mean()
    torch.testing.assert_close(moved["rel"], rel_cam)
    no_rel, _ = training_loss(
        Oracle(x, offset=delta), img, x, w, FlowConfig(p_zero=1.0, rel_weight=0, rel_origin="centroid"), gen()
    )
    torch.testing.assert_close(no_rel, fm)


def test_v_loss_divides_the_point_error_by_one_minus_t_squared():
    img, x, w = loss_inputs()
    delta = 0.2
    oracle = Oracle(x, offset=delta)
    _, terms = training_loss(oracle, img, x, w, FlowConfig(p_zero=0.0, rel_origin="centroid"), gen(4))
    t = oracle.calls[0][1]
    per_image = (w * 3 * delta**2).mean(dim=(1, 2)) / (1 - t).clamp_min(0.05) ** 2
    torch.testing.assert_close(terms["fm"], per_image.mean())
    _, x_terms = training_loss(
        Oracle(x, offset=delta),
        img,
        x,
        w,
        FlowConfig(p_zero=0.0, loss_space="x", rel_origin="centroid"),
        gen(4),
    )
    torch.testing.assert_close(x_terms["fm"], (w * 3 * delta**2).mean(dim=(1, 2)).mean())


def test_caller_drawn_time_and_noise_are_used_as_given():
    img, x, w = loss_inputs()
    t, eps = torch.tensor([0.0, 0.5]), torch.randn(2, 3, 8, 8, generator=gen(9))
    oracle = Oracle(x, offset=0.1)
    loss, _ = training_loss(oracle, img, x, w, CENTROID, t=t, eps=eps)
    z, t_seen = oracle.calls[0]
    assert torch.equal(t_seen, t)
    torch.testing.assert_close(z, t.view(2, 1, 1, 1) * x + (1 - t.view(2, 1, 1, 1)) * eps)
    again, _ = training_loss(Oracle(x, offset=0.1), img, x, w, CENTROID, gen(123), t=t, eps=eps)
    assert torch.equal(loss, again)  # the generator is not consulted


def test_v_prediction_and_deterministic_ablations():
    img, x, w = loss_inputs()
    oracle = Oracle(x, prediction="v")  # an exact velocity: x_hat = z + (1 - t) v_hat = x
    loss, terms = training_loss(
        oracle, img, x, w, FlowConfig(prediction="v", p_zero=0.0, rel_origin="centroid"), gen()
    )
    assert loss.item() < 1e-8 and terms["rel"].item() < 1e-6
    det = Oracle(x)
    training_loss(det, img, x, w, FlowConfig(deterministic=True, rel_origin="centroid"), gen())
    z, t = det.calls[0]
    assert (z == 0).all() and (t == 0).all()


def test_gradients_flow_through_the_prediction_only():
    model = tiny_model()
    img, x, w = loss_inputs()
    img = torch.nn.functional.interpolate(img, size=32)
    x = torch.nn.functional.interpolate(x, size=32)
    w = torch.ones(2, 32, 32)
    loss, _ = training_loss(model, img, x, w, CENTROID, gen())
    loss.backward()
    assert model.final_layer.linear.weight.grad.abs().sum() > 0
    assert math.isfinite(loss.item())


def test_bad_options():
    with pytest.raises(ValueError, match="prediction"):
        FlowConfig(prediction="eps")
    with pytest.raises(ValueError, match="init"):
        sample(Oracle(torch.zeros(1, 3, 8, 8)), torch.zeros(1, 3, 8, 8), init="ones")


@pytest.fixture
def one_thread():
    """Tiny ops gain nothing from threads, and on a shared 2-core machine threads make them crawl."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_a_tiny_model_overfits_one_batch(one_thread):
    torch.manual_seed(0)
    model = tiny_model(res=32)
    g = gen(0)
    img = torch.rand(2, 3, 32, 32, generator=g)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, 32), torch.linspace(-1, 1, 32), indexing="ij")
    target = torch.stack([xx, yy, 0.5 * torch.sin(3 * xx) * torch.cos(2 * yy)])[None].repeat(2, 1, 1, 1)
    target[1] = target[1].flip(-1)
    weights = torch.ones(2, 32, 32)
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=2e-3, betas=(0.9, 0.95), weight_decay=0.0)
    cfg = FlowConfig()
    camera = torch.tensor([[0.0, 0.0, -2.0]]).repeat(2, 1)  # L_rel from a camera 2 units behind the maps
    losses = []
    for _ in range(100):
        loss, _ = training_loss(model, img, target, weights, cfg, g, camera=camera)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert last < first / 10, (first, last)
    for init in ("zeros", "noise"):  # and the one-step prediction has learnt the two maps
        pred = sample(model, img, steps=1, init=init, generator=gen(1))
        assert (pred - target).abs().mean() < 0.2 * target.abs().mean(), init
