"""The streaming loader: draw frequencies, rank/worker splits, exact resume, skipped corrupt samples, batch contract."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import chisquare
from torch.utils.data import DataLoader

from datakit.load.mixture import build_mixture, parse_spec
from datakit.load.stream import DRAW_BLOCK, PointMapStream, Sequence, load_rows
from tests.fixtures.shards import corrupt_shard, write_dataset

pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create:UserWarning")

WEIGHTS = {"alpha": 0.6, "beta": 0.3, "gamma": 0.1}
SIZES = {"alpha": 20, "beta": 6, "gamma": 4}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("stream")
    shards = root / "shards"
    write_dataset(shards / "alpha", "alpha", SIZES["alpha"], shard_size=6)
    write_dataset(shards / "beta", "beta", SIZES["beta"], height=30, width=20, shard_size=4)
    write_dataset(shards / "gamma", "gamma", SIZES["gamma"], height=40, width=64)
    spec = parse_spec({"name": "t", "datasets": [{"name": k, "weight": w} for k, w in WEIGHTS.items()]})
    mix = build_mixture(spec, shards, root / "mix.parquet")
    return {"mix": mix, "alpha": shards / "alpha", "root": root}


def _ids(batches) -> list[list[str]]:
    return [b["id"] for b in batches]


def _take(stream, n: int, workers: int = 0) -> list[dict]:
    out = []
    for b in stream.loader(num_workers=workers):
        out.append(b)
        if len(out) == n:
            break
    return out


CONTRACT = {"image": torch.uint8, "points": torch.float16, "valid": torch.bool, "sky": torch.bool}


def _assert_same(a: list[dict], b: list[dict]) -> None:
    """Bit-identical batches, in the contract's dtypes on both sides (so a worker cannot widen them)."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["id"] == y["id"] and x["step"] == y["step"]
        for key, dtype in CONTRACT.items():
            assert x[key].dtype == y[key].dtype == dtype, key
            assert torch.equal(x[key], y[key]), key


def test_draw_frequencies_match_the_weights(data) -> None:
    rows = load_rows(data["mix"])
    seq = Sequence(rows, seed=123, mode="draws")
    n = 3 * DRAW_BLOCK + 517  # spans several blocks and a partial one
    drawn = seq.rows_at(5, n)
    comps = [rows.comps[c] for c in rows.comp_code[drawn]]
    observed = np.array([comps.count(k) for k in WEIGHTS])
    expected = np.array(list(WEIGHTS.values())) * n
    assert chisquare(observed, expected).pvalue > 1e-3
    # within a dataset every sample is equally likely (each has probability w_d / N_d)
    alpha = drawn[rows.comp_code[drawn] == rows.comps.index("alpha")]
    counts = np.bincount(alpha, minlength=len(rows))[rows.comp_rows[rows.comps.index("alpha")]]
    assert chisquare(counts).pvalue > 1e-3
    # the test has power: uniform-over-rows frequencies (ignoring the weights) are rejected
    uniform = np.array([SIZES[k] for k in WEIGHTS]) / sum(SIZES.values()) * n
    assert chisquare(observed, uniform).pvalue < 1e-6
    # a pure function of (seed, position): any window of the sequence is the same window
    np.testing.assert_array_equal(Sequence(rows, 123, "draws").rows_at(4000, 300), drawn[3995:4295])
    assert not np.array_equal(Sequence(rows, 124, "draws").rows_at(5, 300), drawn[:300])


def test_single_dataset_streams_epoch_permutations(data) -> None:
    stream = PointMapStream(data["alpha"], 8, batch_size=4, seed=3)
    assert stream.mode == "epochs" and stream.epoch_size == 20 and stream.steps_per_epoch == 5
    assert PointMapStream(data["alpha"], 8, batch_size=4, epoch_size=100).steps_per_epoch == 25
    seq = stream.sequence()
    e0, e1 = seq.rows_at(0, 20), seq.rows_at(20, 20)
    assert sorted(e0.tolist()) == list(range(20)) and sorted(e1.tolist()) == list(range(20))
    assert not np.array_equal(e0, e1)
    # a batch across the epoch boundary takes the end of one permutation and the start of the next
    np.testing.assert_array_equal(seq.rows_at(18, 4), np.concatenate([e0[18:], e1[:2]]))


def test_ranks_are_disjoint_and_equal(data) -> None:
    world, b, steps = 3, 4, 5
    per_rank = [
        PointMapStream(data["mix"], 8, rank=r, world_size=world, batch_size=b, steps=steps)
        for r in range(world)
    ]
    positions = []
    for s in per_rank:
        assert len(s) == steps
        for step in range(steps):
            start, n = s.batch_positions(step)
            assert n == b
            positions.extend(range(start, start + n))
    assert sorted(positions) == list(range(world * b * steps))  # disjoint, and together the global sequence
    batches = [list(s) for s in per_rank]
    assert all(len(x) == steps for x in batches)
    seq = per_rank[0].sequence()
    rows = per_rank[0].rows
    for r, bs in enumerate(batches):
        for step, batch in enumerate(bs):
            exp = seq.rows_at((step * world + r) * b, b)
            assert batch["id"] == [rows.sample_id(int(i)) for i in exp]
    # evaluation: the ranks partition the rows, each read exactly once
    ev = [
        PointMapStream(data["mix"], 8, rank=r, world_size=world, batch_size=b, train=False)
        for r in range(world)
    ]
    seen = [i for s in ev for batch in s for i in batch["id"]]
    assert sorted(seen) == sorted(rows.sample_id(i) for i in range(len(rows)))
    assert [len(s) for s in ev] == [len(list(s)) for s in ev] == [3, 3, 2]  # 30 rows = 8 batches of <= 4


@pytest.mark.parametrize("source", ["mix", "alpha"])
def test_identical_streams_for_0_1_and_3_workers(data, source: str) -> None:
    make = lambda: PointMapStream(data[source], 16, batch_size=3, seed=5, steps=7)  # noqa: E731
    ref = list(make())
    assert [b["step"] for b in ref] == list(range(7))
    for workers in (1, 2, 3):
        got = list(DataLoader(make(), batch_size=None, num_workers=workers))
        _assert_same(ref, got)
        assert sorted({b["worker"] for b in got}) == list(range(workers))


def test_exact_resume(data) -> None:
    full = _take(PointMapStream(data["mix"], 16, batch_size=4, seed=9), 9)
    first = PointMapStream(data["mix"], 16, batch_size=4, seed=9)
    head = _take(first, 4, workers=2)
    state = first.state_dict()
    assert state["step"] == 4 and state["batch_size"] == 4 and state["world_size"] == 1
    resumed = PointMapStream(data["mix"], 16, batch_size=4, seed=0)  # the seed comes from the state
    resumed.load_state_dict(state)
    tail = _take(resumed, 5, workers=3)
    _assert_same(full, head + tail)
    # the same global batch split over two ranks resumes too: rank r's batches are the global ones r, r+2, ...
    halves = []
    for r in range(2):
        s = PointMapStream(data["mix"], 16, rank=r, world_size=2, batch_size=2, seed=0)
        s.load_state_dict(state)
        halves.append(_take(s, 2))
    for k in range(2):
        assert halves[0][k]["id"] + halves[1][k]["id"] == full[4 + k]["id"]
    with pytest.raises(ValueError, match="global batch"):
        PointMapStream(data["mix"], 16, batch_size=3).load_state_dict(state)
    # a trainer may override the step it saved (its own counter); the position follows the step
    again = PointMapStream(data["mix"], 16, batch_size=4)
    again.load_state_dict({**state, "step": 6})
    _assert_same(full[6:9], _take(again, 3))
    with pytest.raises(ValueError, match="another source"):
        PointMapStream(data["alpha"], 16, batch_size=4).load_state_dict(state)


def test_corrupt_shard_is_skipped_counted_and_logged(tmp_path: Path, caplog) -> None:
    ds = write_dataset(tmp_path / "c", "c", 12, shard_size=4)
    corrupt_shard(ds, "shard_00001")  # samples 4..7
    bad = {f"c/scene000/cam0/{i:05d}" for i in range(4, 8)}
    stream = PointMapStream(ds, 16, batch_size=4, seed=1, steps=6)
    batches = list(stream.loader(num_workers=2))
    assert len(batches) == 6 and all(len(b["id"]) == 4 and b["image"].shape[0] == 4 for b in batches)
    ids = [i for b in batches for i in b["id"]]
    assert not bad & set(ids)
    # every draw of a corrupt sample was replaced and counted; the trainer sees the count via the batches
    seq = stream.sequence()
    drawn = seq.rows_at(0, 24)
    n_bad = int(np.isin(drawn, [4, 5, 6, 7]).sum())
    assert n_bad > 0 and stream.skipped >= n_bad
    assert sum(max(b["skipped"] for b in batches if b["worker"] == w) for w in (0, 1)) == stream.skipped
    # the substitutes are deterministic: a second run (in this process, so its log is captured) is the same
    with caplog.at_level(logging.WARNING, logger="datakit.load.stream"):
        again = list(PointMapStream(ds, 16, batch_size=4, seed=1, steps=6))
    _assert_same(batches, again)
    logged = [r.getMessage() for r in caplog.records if r.name == "datakit.load.stream"]
    assert all(m.startswith("skipping unreadable sample") and "shard_00001" in m for m in logged)
    logged_ids = [m.split()[3] for m in logged]
    drawn_bad = {stream.rows.sample_id(int(r)) for r in drawn if r in (4, 5, 6, 7)}
    assert drawn_bad <= set(logged_ids) <= bad  # logged with its id ...
    assert len(logged_ids) == len(set(logged_ids))  # ... once, however often it is drawn
    assert stream.state_dict()["skipped"] == stream.skipped
    # evaluation drops (and counts) them instead of substituting
    ev = PointMapStream(ds, 16, batch_size=4, train=False)
    out = list(ev)
    assert [len(b["id"]) for b in out] == [4, 0, 4] and ev.skipped == 4
    assert out[1]["image"].shape == (0, 3, 16, 16)


def test_batch_contract_and_evaluation_transform(tmp_path: Path) -> None:
    from tests.fixtures.shards import coord_sample

    samples = [coord_sample("e", i, 24, 40, sky_rows=3, invalid_cols=2) for i in range(5)]
    ds = write_dataset(tmp_path / "e", "e", 5, samples=samples)
    stream = PointMapStream(ds, 12, batch_size=2, train=False)
    batches = list(stream)
    assert [len(b["id"]) for b in batches] == [2, 2, 1] and len(stream) == 3
    b = batches[0]
    # the contract across the process boundary: uint8 image, points as stored (float16 here), bool masks
    assert b["image"].shape == (2, 3, 12, 12) and b["image"].dtype == torch.uint8
    assert b["points"].shape == (2, 3, 12, 12) and b["points"].dtype == torch.float16
    assert b["valid"].shape == (2, 12, 12) and b["valid"].dtype == torch.bool and b["sky"].dtype == torch.bool
    assert b["id"] == ["e/scene000/cam0/00000", "e/scene000/cam0/00001"]
    # the image encodes its pixel (R = column): channels first, the same window as the points
    assert b["image"][0, 2].eq(0).all() and b["image"][1, 2].eq(1).all()  # B = the sample number
    # shorter side (24) to 12, centre crop: the window is source columns 8..31, every other pixel
    x = b["points"][0, 0].float().numpy()
    cols = x + 40 / 2 - 0.5
    assert np.all((cols[~b["sky"][0].numpy()] >= 8) & (cols[~b["sky"][0].numpy()] <= 31))
    # centre-aligned nearest neighbour: output column j samples source column 8 + 2 j + 1
    np.testing.assert_allclose(cols[6], 8 + 2 * np.arange(12) + 1)
    geo = b["valid"][0].numpy()
    assert (
        geo.sum() > 100 and np.abs(b["image"][0, 0].numpy()[geo] - cols[geo]).max() <= 1.0
    )  # R = its column
    # sky: the top 3 source rows -> the top 1.5 output rows; sky points are zero; masks are disjoint
    sky = b["sky"][0].numpy()
    assert sky[0].all() and not sky[2:].any()
    assert np.all(b["points"][0].float().numpy()[:, sky] == 0)
    assert not (b["valid"] & b["sky"]).any()
    # training batches: flips negate X, so X still increases from left to right in every valid row
    train = PointMapStream(ds, 12, batch_size=5, seed=2, steps=4, augment="stage1")
    for tb in train:
        for k in range(tb["points"].shape[0]):
            v = tb["valid"][k].numpy()
            xr = tb["points"][k, 0].float().numpy()
            for r in range(4, 12):
                xs = xr[r][v[r]]
                assert np.all(np.diff(xs) >= 0)


def test_points_cross_in_their_stored_dtype_and_values(tmp_path: Path) -> None:
    from datakit.load.augment import AugmentConfig, augment
    from tests.fixtures.shards import coord_sample

    far = coord_sample("p", 0, 24, 40)
    far.points[5, 20, 2] = 70000.0  # beyond float16: its shard group is stored as float32
    samples = [far] + [coord_sample("p", i, 24, 40) for i in range(1, 5)]
    ds = write_dataset(
        tmp_path / "p", "p", 0, samples=samples, shard_size=2
    )  # rows 0, 1 float32; 2.. float16
    stream = PointMapStream(ds, 16, batch_size=3, train=False)
    stored = [stream.read_row(i)[1].dtype for i in range(5)]
    assert stored == [np.float32] * 2 + [np.float16] * 3
    batches = list(stream)
    # float16 only when every sample of the batch is stored so; one float32 sample widens its batch
    assert [b["points"].dtype for b in batches] == [torch.float32, torch.float16]
    for b in batches:
        for k, sid in enumerate(b["id"]):
            row = int(sid.rsplit("/", 1)[1])
            image, points, mask = stream.read_row(row)
            ref_img, ref_pts, _, _ = augment(image, points, mask, 16, AugmentConfig.none(), None)
            got = b["points"][k].permute(1, 2, 0).numpy()
            if got.dtype == ref_pts.dtype:  # the stored bits, untouched
                assert got.tobytes() == np.ascontiguousarray(ref_pts).tobytes()
            np.testing.assert_array_equal(got.astype(np.float32), ref_pts.astype(np.float32))
            np.testing.assert_array_equal(b["image"][k].permute(1, 2, 0).numpy(), ref_img)
    assert float(batches[0]["points"][0, 2].max()) == 70000.0  # not rounded to float16's inf / 65504
    # and through DataLoader workers (shared-memory batches) the dtypes and bits are the same
    train = lambda: PointMapStream(ds, 16, batch_size=1, seed=4, steps=5, augment="stage2")  # noqa: E731
    a, b = list(train()), list(DataLoader(train(), batch_size=None, num_workers=2))
    assert [x["points"].dtype for x in a] == [x["points"].dtype for x in b]
    assert (
        sorted(str(x["points"].dtype) for x in a) == ["torch.float16"] * 3 + ["torch.float32"] * 2
    )  # one epoch
    for x, y in zip(a, b):
        assert x["image"].dtype == y["image"].dtype == torch.uint8
        for key in ("image", "points", "valid", "sky"):
            assert torch.equal(x[key], y[key]), key


def test_direct_shard_reads_equal_zarr_and_fail_loudly(tmp_path: Path) -> None:
    from datakit.load.stream import DirectArray, ShardCache
    from tests.fixtures.shards import coord_sample

    far = coord_sample("f", 0, 24, 40)
    far.points[0, 0, 2] = 70000.0  # beyond float16: write_shard stores this subgroup's points as float32
    samples = [far] + [coord_sample("f", i, 24, 40) for i in range(1, 4)] + [coord_sample("f", 9, 30, 20)]
    ds = write_dataset(tmp_path / "f", "f", 0, samples=samples, shard_size=5)
    rows = load_rows(ds)
    fast, ref = ShardCache(direct=True), ShardCache(direct=False)
    dtypes = set()
    for i in range(len(rows)):
        key = (
            rows.roots[rows.root_code[i]],
            rows.shards[rows.shard_code[i]],
            rows.groups[rows.group_code[i]],
        )
        a, b = fast.read(*key, int(rows.index[i])), ref.read(*key, int(rows.index[i]))
        assert all(isinstance(x, DirectArray) for x in fast.arrays(*key))
        for x, y in zip(a, b):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
        dtypes.add(a[1].dtype)
    assert dtypes == {np.dtype("float32"), np.dtype("float16")}
    # a damaged chunk (index intact) fails to decode instead of returning garbage
    arr = DirectArray(str(ds / "shards" / "shard_00000.zarr" / "r24x40" / "image"))
    off, nb = (int(v) for v in arr.index[2])
    with open(arr.path, "r+b") as f:
        f.seek(off)
        f.write(bytes(range(256)) * (nb // 256) + bytes(nb % 256))
    arr = DirectArray(arr.path.rsplit("/c/", 1)[0])
    np.testing.assert_array_equal(arr[1], ref.read(rows.roots[0], "shards/shard_00000.zarr", "r24x40", 1)[0])
    with pytest.raises(Exception):  # noqa: B017 - zstd's own error type
        arr[2]
