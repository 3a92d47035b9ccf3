"""The trainer on CPU with the tiny config: exact resume, atomic checkpoints, stage-1 -> stage-2, DDP and
FSDP on gloo."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest
import torch

from pointdit.train import checkpoint as ckpt
from pointdit.train.trainer import FlowLoss, draw_time_and_noise, train
from tests.fixtures.shards import procedural_dataset
from tests.fixtures.train_config import tiny_config


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return procedural_dataset(tmp_path_factory.mktemp("train_data"), n=12)


def _cfg(shards: Path, out: Path, steps: int | str, **extra: str):
    return tiny_config(shards, out, steps, **{"data.num_workers": "0", "run.checkpoint_every": "3", **extra})


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        va, vb = a[k], b[k]
        if isinstance(va, dict):
            _same(va, vb)
        elif isinstance(va, torch.Tensor):
            assert torch.equal(va, vb), k
        elif isinstance(va, (list, tuple)) and va and isinstance(va[0], dict):
            for x, y in zip(va, vb):
                _same(x, y)
        else:
            assert va == vb, k


def test_exact_resume_matches_uninterrupted(shards: Path, tmp_path: Path) -> None:
    full = train(_cfg(shards, tmp_path / "full", 6))
    train(_cfg(shards, tmp_path / "half", 3))
    resumed = train(_cfg(shards, tmp_path / "half", 6), resume=True)
    assert full.step == resumed.step == 6
    a = ckpt.load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")
    b = ckpt.load_checkpoint(tmp_path / "half" / "checkpoints" / "last.pt")
    for key in ("model", "ema1", "ema2"):
        _same(a[key], b[key])
    _same(a["optimizer"]["state"], b["optimizer"]["state"])
    assert a["loader"] == b["loader"]
    _same(a["rng"], b["rng"])  # the global RNGs too (a re-created DataLoader iterator once drew from torch's)
    # the whole checkpoint: every key, the config up to the run's own folder
    assert a["config"]["run"].pop("out") != b["config"]["run"].pop("out")
    _same(a, b)
    assert full.losses[3:] == resumed.losses  # the second half saw the same batches and noise
    assert len(ckpt.list_checkpoints(tmp_path / "full")) == 2  # steps 3 and 6


def test_killed_checkpoint_write_keeps_previous(shards: Path, tmp_path: Path, monkeypatch) -> None:
    run = tmp_path / "run"
    train(_cfg(shards, run, 3))
    before = (run / "checkpoints" / "last.pt").read_bytes()

    def dying_save(obj, f, *a, **k):
        f.write(b"partial bytes of a checkpoint")
        raise KeyboardInterrupt  # the process is killed mid-write

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(shards, run, 6), resume=True)
    monkeypatch.undo()
    assert (run / "checkpoints" / "last.pt").read_bytes() == before
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".tmp")]
    state = ckpt.load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["step"] == 3
    assert [p.name for p in ckpt.list_checkpoints(run)] == ["step_00000003.pt"]


def test_stage1_to_stage2_new_resolution(shards: Path, tmp_path: Path) -> None:
    train(_cfg(shards, tmp_path / "s1", 3))
    s1 = tmp_path / "s1" / "checkpoints" / "last.pt"
    res = train(_cfg(shards, tmp_path / "s2", 2, **{"model.resolution": "40", "run.init_from": str(s1)}))
    assert res.step == 2 and all(torch.isfinite(torch.tensor(res.losses)))
    s2 = ckpt.load_checkpoint(tmp_path / "s2" / "checkpoints" / "last.pt")
    assert s2["model_config"]["resolution"] == 40
    from pointdit.loading import load_model_from_checkpoint

    model, _ = load_model_from_checkpoint(tmp_path / "s2" / "checkpoints" / "last.pt", device="cpu")
    assert model.grid == (5, 5)


def test_epochs_are_the_streams_steps_per_epoch(shards: Path, tmp_path: Path) -> None:
    """12 samples at a global batch of 5: one epoch is the stream's 12 // 5 = 2 steps (not a ceiling's 3), for
    the run's length (optim.epochs) and for the warm-up alike."""
    run = tmp_path / "run"
    extra = {"data.global_batch": "5", "optim.epochs": "1", "optim.warmup_epochs": "1"}
    res = train(_cfg(shards, run, "null", **extra))  # null: the run length comes from optim.epochs
    assert res.step == 2
    peak = 1e-2 * 5 / 256  # optim.blr x global batch / 256
    assert _log(run, "lr") == pytest.approx([0.0, peak / 2])  # steps 0 and 1 of a 2-step warm-up
    assert _log(run, "epoch") == [0.5, 1.0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fixed_batch(n: int = 4, res: int = 32):
    g = torch.Generator().manual_seed(7)
    image = torch.rand(n, 3, res, res, generator=g)
    target = torch.randn(n, 3, res, res, generator=g)
    weights = (torch.rand(n, res, res, generator=g) > 0.2).float()
    ids = [f"sample{i}" for i in range(n)]
    return image, target, weights, ids


def _build(res: int = 32):
    from pointdit.model.configs import get_config
    from pointdit.model.flow import FlowConfig
    from pointdit.model.network import build_model

    torch.manual_seed(0)
    model = build_model(get_config("tiny", resolution=res))
    # a fresh model has a zero head: perturb it so that every gradient is non-trivial
    with torch.no_grad():
        for p in model.trainable_parameters():
            p.add_(0.02 * torch.randn_like(p))
    return FlowLoss(model, FlowConfig(rel_origin="centroid"))  # the batch carries no camera


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    from pointdit.train.distributed import DistInfo, wrap_model

    module = _build()
    ddp = wrap_model(module, DistInfo(rank=rank, world_size=world))
    image, target, weights, ids = _fixed_batch()
    half = slice(rank * 2, rank * 2 + 2)
    params = module.model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=1e-3, betas=(0.9, 0.95), weight_decay=0.0)
    grads = None
    for step in range(2):
        t, eps = draw_time_and_noise(ids[half], (3, 32, 32), 0, step, module.flow, torch.device("cpu"))
        loss, _ = ddp(image[half], target[half], weights[half], t, eps)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            grads = [p.grad.detach().clone() for p in params]
        opt.step()
    torch.save({"grads": grads, "weights": [p.detach().clone() for p in params]}, f"{out}/rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_ddp_two_gloo_ranks_match_single_process(tmp_path: Path) -> None:
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    module = _build()
    image, target, weights, ids = _fixed_batch()
    t, eps = draw_time_and_noise(ids, (3, 32, 32), 0, 0, module.flow, torch.device("cpu"))
    loss, _ = module(image, target, weights, t, eps)
    loss.backward()
    single = [p.grad for p in module.model.trainable_parameters()]
    assert any(g.abs().sum() > 0 for g in single)
    for g_ddp, g_single in zip(r0["grads"], single):
        torch.testing.assert_close(g_ddp, g_single, rtol=1e-4, atol=1e-6)
    for w0, w1 in zip(r0["weights"], r1["weights"]):
        assert torch.equal(w0, w1)


# -- FSDP (run.parallel=fsdp) through the real trainer on 2 gloo ranks ------------------------------------------

FSDP_STEPS = 4
DINO = {
    "model.overrides.encoder": "dinov3",
    "model.overrides.allow_random_encoder": "true",
}  # frozen "tiny-test"
# name -> (parallel, steps, resume, overrides), run in this order by one pair of processes (one spawn, ~2 s of
# imports); "x+" resumes the run directory of "x"
FSDP_RUNS = {
    "ddp": ("ddp", FSDP_STEPS, False, {}),
    "fsdp": ("fsdp", FSDP_STEPS, False, {"run.checkpoint_format": "file"}),  # gathered into one file
    "half": ("fsdp", FSDP_STEPS // 2, False, {}),  # FSDP's default format: sharded (DCP)
    "half+": ("fsdp", FSDP_STEPS, True, {}),
    "mixed": ("ddp", FSDP_STEPS // 2, False, {}),
    "mixed+": ("fsdp", FSDP_STEPS, True, {}),  # a DDP checkpoint resumed under FSDP
    "dino_ddp": ("ddp", 2, False, DINO),
    "dino_fsdp": ("fsdp", 2, False, DINO),
}


def _fsdp_cfg(shards: Path, out: Path, parallel: str, steps: int, overrides: dict):
    extra = {
        "run.parallel": parallel,
        "run.checkpoint_every": "2",
        "log.image_every": "3",
        # below the gradients' norm, so that clipping (a global norm over DTensor shards) acts
        "optim.grad_clip": "0.05",
        **overrides,
    }
    return _cfg(shards, out, steps, **extra)


def _fsdp_worker(rank: int, world: int, ports: list[int], shards: str, out: str) -> None:
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    losses = {}
    for (name, (parallel, steps, resume, overrides)), port in zip(FSDP_RUNS.items(), ports):
        # a fresh store per run: train() ends with destroy_process_group
        os.environ["MASTER_PORT"] = str(port)
        cfg = _fsdp_cfg(Path(shards), Path(out) / name.rstrip("+"), parallel, steps, overrides)
        losses[name] = train(cfg, resume=resume).losses
    torch.save(losses, Path(out) / f"losses{rank}.pt")


@pytest.fixture(scope="module")
def fsdp_runs(shards: Path, tmp_path_factory) -> Path:
    import torch.multiprocessing as mp

    out = tmp_path_factory.mktemp("fsdp_runs")
    socks = [socket.socket() for _ in FSDP_RUNS]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    workers = mp.spawn(_fsdp_worker, args=(2, ports, str(shards), str(out)), nprocs=2, join=False)
    deadline = time.monotonic() + 600  # a collective that one rank skips would otherwise hang the suite
    while not workers.join(timeout=2):  # raises if a worker failed
        if time.monotonic() > deadline:
            for proc in workers.processes:
                proc.kill()
            pytest.fail("the FSDP workers hung")
    return out


def _last(run: Path) -> dict:
    """The run's newest checkpoint, either format, as the file format's dict (a DCP one consolidated)."""
    from pointdit.train.export import read_checkpoint

    return read_checkpoint(run)


def _close(a, b, path: str = "", rtol: float = 1e-5, atol: float = 1e-6) -> None:
    """Nested state equality, tensors within tolerance (FSDP reduces in another order than DDP)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            _close(a[k], b[k], f"{path}/{k}", rtol, atol)
    elif isinstance(a, torch.Tensor):
        from torch.distributed.tensor import DTensor

        assert isinstance(b, torch.Tensor) and not isinstance(a, DTensor) and not isinstance(b, DTensor), path
        assert a.shape == b.shape and a.dtype == b.dtype and a.device == b.device == torch.device("cpu"), path
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol, msg=lambda m: f"{path}: {m}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]", rtol, atol)
    else:
        assert a == b, path


def _log(run: Path, key: str) -> list[float]:
    import json

    return [json.loads(line)[key] for line in (run / "log.jsonl").read_text().splitlines()]


def test_fsdp_checkpoint_matches_ddp(fsdp_runs: Path) -> None:
    ddp, fsdp = _last(fsdp_runs / "ddp"), _last(fsdp_runs / "fsdp")
    assert ddp["step"] == fsdp["step"] == FSDP_STEPS and fsdp["config"]["run"]["parallel"] == "fsdp"
    from pointdit.model.configs import get_config
    from pointdit.model.network import build_model

    names = list(build_model(get_config("tiny", resolution=32)).trainable_state_dict())
    assert list(fsdp["model"]) == names  # the PointDiT names, no "model." prefix, nothing left out
    for key in ("model", "ema1", "ema2"):
        _close(ddp[key], fsdp[key], key)
    # the weights moved, and the averages differ from them: the comparison is not between initial values
    moved = [k for k in names if not torch.allclose(fsdp["model"][k], fsdp["ema2"][k], rtol=1e-4, atol=1e-6)]
    assert len(moved) > len(names) // 2
    _close(ddp["optimizer"], fsdp["optimizer"], "optimizer")  # index-keyed state + param groups, same format
    assert sorted(fsdp["optimizer"]["state"]) == list(range(len(fsdp["ema1"])))
    assert all(int(s["step"]) == FSDP_STEPS for s in fsdp["optimizer"]["state"].values())
    assert ddp["loader"] == fsdp["loader"] and ddp["model_config"] == fsdp["model_config"]
    # the logged (all-reduced) loss and the global gradient norm agree too
    for key in ("loss", "grad_norm"):
        torch.testing.assert_close(
            torch.tensor(_log(fsdp_runs / "ddp", key)), torch.tensor(_log(fsdp_runs / "fsdp", key))
        )
    assert min(_log(fsdp_runs / "fsdp", "grad_norm")) > 0.05  # so the clip acted at every step
    assert (fsdp_runs / "fsdp" / "pictures" / "step_00000003.png").exists()  # EMA sampling under FSDP
    r0, r1 = torch.load(fsdp_runs / "losses0.pt"), torch.load(fsdp_runs / "losses1.pt")
    assert r0 == r1  # both ranks log the same all-reduced losses


def test_fsdp_resume_matches_uninterrupted(fsdp_runs: Path) -> None:
    full = _last(fsdp_runs / "fsdp")
    # FSDP's default writes sharded step directories; "mixed" resumed a DDP run's file into that format
    assert (fsdp_runs / "half" / "checkpoints" / "step_00000004" / ".metadata").is_file()
    assert (fsdp_runs / "mixed" / "checkpoints" / "step_00000002.pt").is_file()
    assert (fsdp_runs / "mixed" / "checkpoints" / "step_00000004" / ".metadata").is_file()
    for resumed_run in ("half", "mixed"):  # an FSDP and a DDP checkpoint, each resumed under FSDP
        resumed = _last(fsdp_runs / resumed_run)
        assert resumed["step"] == FSDP_STEPS
        for key in ("model", "ema1", "ema2", "optimizer", "loader"):
            _close(full[key], resumed[key], f"{resumed_run}/{key}")
    losses = torch.load(fsdp_runs / "losses0.pt")
    assert len(losses["half+"]) == FSDP_STEPS // 2
    torch.testing.assert_close(torch.tensor(losses["fsdp"][FSDP_STEPS // 2 :]), torch.tensor(losses["half+"]))
    torch.testing.assert_close(
        torch.tensor(losses["fsdp"][FSDP_STEPS // 2 :]), torch.tensor(losses["mixed+"])
    )


def test_fsdp_checkpoint_loads_in_one_process(fsdp_runs: Path) -> None:
    from pointdit.loading import load_model_from_checkpoint
    from pointdit.model.flow import sample

    path = fsdp_runs / "fsdp" / "checkpoints" / "last.pt"
    state = _last(fsdp_runs / "fsdp")
    model, _ = load_model_from_checkpoint(path, device="cpu")
    for k, v in model.trainable_state_dict().items():
        assert torch.equal(v, state["ema1"][k]), k
    raw, _ = load_model_from_checkpoint(path, device="cpu", use_ema=False)
    ddp, _ = load_model_from_checkpoint(
        fsdp_runs / "ddp" / "checkpoints" / "last.pt", device="cpu", use_ema=False
    )
    image = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    a, b = sample(raw, image, steps=1, init="zeros"), sample(ddp, image, steps=1, init="zeros")
    assert a.abs().sum() > 0 and torch.isfinite(a).all()
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_fsdp_frozen_encoder_stays_out(fsdp_runs: Path) -> None:
    """A frozen DINOv3 is its own FSDP unit: not in the checkpoint, the optimizer or the EMAs, as under DDP."""
    ddp, fsdp = _last(fsdp_runs / "dino_ddp"), _last(fsdp_runs / "dino_fsdp")
    assert fsdp["model_config"]["encoder"] == "dinov3"
    assert not [k for k in fsdp["model"] if k.startswith("encoder.")]
    assert len(fsdp["optimizer"]["state"]) == len(fsdp["ema1"]) == len(ddp["ema1"])
    for key in ("model", "ema1", "ema2", "optimizer"):
        _close(ddp[key], fsdp[key], key)
