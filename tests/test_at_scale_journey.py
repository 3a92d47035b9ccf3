"""The at-scale path as one journey, each step the command a user runs on a cluster, all on 127.0.0.1:

synth -> ``datakit convert`` on a real 2-node Ray cluster to ``s3://`` (moto's server) -> ``datakit mix`` on
``s3://`` -> ``torchrun`` with 2 gloo ranks streaming from ``s3://`` -> ``kill -9`` of the whole job after a
checkpoint -> ``pointdit train --resume`` on 1 rank (same global batch, the run's saved config) ->
``pointdit eval`` and ``pointdit predict`` from the result.

What is bit-identical, and checked: the shards the cluster uploaded equal a local in-process conversion byte
for byte; the checkpoint the killed job left is the one it wrote (it loads, at its step); the resumed run
continues from that step with the run's own config (same global batch, resolution, seed), and resuming the
same checkpoint a second time gives bit-identical weights (the resume is a pure function of the checkpoint).
What is not: the 1-rank continuation against an uninterrupted 2-rank run: the same samples in the same global
batches, but a 2-rank all-reduce sums gradients in another order, so the weights agree to float rounding only
(checked with a tolerance).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.test_ray_cluster import two_node_cluster

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TRAIN = [
    "--config", str(ROOT / "configs" / "tiny.yaml"), "--max-steps", "16",
    "--set", "model.resolution=32", "--set", "data.global_batch=4", "--set", "run.checkpoint_every=2",
    "--set", "log.image_every=0", "--set", "log.every=1",
]  # fmt: skip


def _run(args: list[str], env: dict, timeout: float = 300) -> subprocess.CompletedProcess:
    out = subprocess.run(args, env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert out.returncode == 0, (
        f"{' '.join(args)} -> {out.returncode}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    )
    return out


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def _torchrun(nproc: int, args: list[str], env: dict, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "torchrun"), "--standalone", f"--nproc_per_node={nproc}", "-m", "pointdit.cli", *args],
        env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True, **kw,
    )  # fmt: skip


def _kill_9_job(job: subprocess.Popen) -> None:
    """SIGKILL the launcher and every process under it at once, as a node failure would (the ranks must die
    too: ranks orphaned by a killed torchrun go on training over gloo)."""
    from datakit.convert.ray_local import _descendants

    victims = [job.pid] + [pid for pid, _ in _descendants(job.pid)]
    for pid in victims:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    job.wait(timeout=30)
    deadline = time.time() + 30
    while any(Path(f"/proc/{pid}").exists() and "Z" not in _state(pid) for pid in victims):
        assert time.time() < deadline, "the job's processes did not die"
        time.sleep(0.1)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


@pytest.mark.slow
def test_cluster_to_s3_to_torchrun_kill_resume_eval_predict(tmp_path: Path, s3_server) -> None:
    from datakit.convert.engine import ConvertConfig, convert
    from datakit.synth import SynthConfig, write_raw

    env = {
        **os.environ,
        **s3_server.env(),
        "PYTHONPATH": str(ROOT),
        "RAY_DEDUP_LOGS": "0",
        "OMP_NUM_THREADS": "1",
    }
    raw = tmp_path / "raw"
    write_raw(raw, SynthConfig(n=24, size=48, seed=21), progress=False)
    eval_raw = tmp_path / "raw-eval"
    write_raw(eval_raw, SynthConfig(n=4, size=48, seed=21, split="eval"), progress=False)
    bucket = f"s3://{s3_server.bucket}/journey"

    # 1. a real two-node Ray cluster on loopback converts to the object store
    ray_tmp = Path(f"/tmp/dkj-{os.getpid()}")
    ray_tmp.mkdir(exist_ok=True)
    with two_node_cluster(env, ray_tmp) as (address, _, _):
        _run(
            [str(BIN / "datakit"), "convert", "procedural", "--src", str(raw), "--out", f"{bucket}/shards/procedural",
             "--address", address, "--shard-size", "4", "--quiet"],
            env, timeout=400,
        )  # fmt: skip
    _run([str(BIN / "datakit"), "verify", f"{bucket}/shards/procedural"], env)
    local = tmp_path / "local"
    convert(ConvertConfig("procedural", raw, local, shard_size=4, use_ray=False, progress=False))
    import s3fs

    fs = s3fs.S3FileSystem(
        key=env["AWS_ACCESS_KEY_ID"], secret=env["AWS_SECRET_ACCESS_KEY"],
        client_kwargs={"endpoint_url": env["AWS_ENDPOINT_URL"], "region_name": env["AWS_DEFAULT_REGION"]},
    )  # fmt: skip
    remote_root = f"{s3_server.bucket}/journey/shards/procedural"
    remote = {p[len(remote_root) + 1 :] for p in fs.find(f"{remote_root}/shards")}
    files = sorted(p.relative_to(local).as_posix() for p in (local / "shards").rglob("*") if p.is_file())
    assert set(files) == remote and len(files) >= 6
    for rel in files:
        assert fs.cat(f"{remote_root}/{rel}") == (local / rel).read_bytes(), f"{rel} differs on s3"

    # 2. the mixture lives on the object store too
    mixture = f"{bucket}/mixture.parquet"
    _run([str(BIN / "datakit"), "mix", str(ROOT / "manifests" / "demo.yaml"), "--root", f"{bucket}/shards",
          "--out", mixture], env)  # fmt: skip

    # 3. torchrun, 2 gloo ranks streaming from s3://; kill -9 the whole job once step 4 is checkpointed
    run = tmp_path / "run"
    job = _torchrun(2, ["train", *TRAIN, "--source", mixture, "--out", str(run)], env)
    ckpt4 = run / "checkpoints" / "step_00000004.pt"
    deadline = time.time() + 400
    while not ckpt4.exists():
        assert job.poll() is None, f"the job ended before step 4:\n{job.stdout.read()[-4000:]}"
        assert time.time() < deadline, "no step-4 checkpoint in time"
        time.sleep(0.02)
    _kill_9_job(job)
    killed_at = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["step"]
    assert 4 <= killed_at < 16, killed_at  # the last complete checkpoint the killed job wrote

    # 4. resume on ONE rank, as the README says: the run's saved config, same global batch
    twin = tmp_path / "twin"
    subprocess.run(["cp", "-r", str(run), str(twin)], check=True)
    _run([str(BIN / "pointdit"), "train", "--out", str(run), "--max-steps", "16", "--resume"], env)
    final = run / "checkpoints" / "step_00000016.pt"
    state = torch.load(final, map_location="cpu", weights_only=True)
    assert state["step"] == 16
    assert state["config"]["data"]["global_batch"] == 4 and state["config"]["model"]["resolution"] == 32
    logged = [json.loads(ln)["step"] for ln in (run / "log.jsonl").read_text().splitlines() if ln.strip()]
    assert logged == sorted(set(logged)) and logged[-1] == 16, (
        logged
    )  # cut back to the checkpoint, no repeats
    _run([str(BIN / "pointdit"), "train", "--out", str(twin), "--max-steps", "16", "--resume"], env)
    for k, v in _weights(final).items():  # the resume is a pure function of the checkpoint
        assert torch.equal(v, _weights(twin / "checkpoints" / "step_00000016.pt")[k]), k

    # the uninterrupted 2-rank run: same samples, other all-reduce order -> equal to float rounding
    straight = tmp_path / "straight"
    job = _torchrun(2, ["train", *TRAIN, "--source", mixture, "--out", str(straight)], env)
    out, _ = job.communicate(timeout=400)
    assert job.returncode == 0, out[-4000:]
    ref = _weights(straight / "checkpoints" / "step_00000016.pt")
    for k, v in _weights(final).items():
        torch.testing.assert_close(v, ref[k], rtol=1e-3, atol=1e-5, msg=k)

    # 5. eval and predict from the result
    _run([str(BIN / "datakit"), "convert", "procedural", "--src", str(eval_raw), "--out",
          str(tmp_path / "shards" / "procedural_eval"), "--no-ray", "--quiet"], env)  # fmt: skip
    _run([str(BIN / "pointdit"), "eval", "--checkpoint", str(final), "--mixture",
          str(tmp_path / "shards" / "procedural_eval"), "--resolution", "32", "--steps", "1",
          "--out", str(tmp_path / "report"), "--quiet"], env)  # fmt: skip
    assert list((tmp_path / "report").rglob("*.md"))
    image = next((eval_raw).rglob("*.png"))
    _run([str(BIN / "pointdit"), "predict", str(image), "--checkpoint", str(final), "--out",
          str(tmp_path / "pred")], env)  # fmt: skip
    assert list((tmp_path / "pred").rglob("*.ply"))
