"""The stream decodes only what each window keeps (``datakit.load.windowed``); its batches are exactly what
``augment_into`` makes of the whole decoded samples, for every preset, points dtype, sample shape and the
photometric split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from datakit import PointMapStream
from datakit.load.augment import PHOTO_COLUMNS, augment_into, sample_rng
from tests.fixtures.shards import coord_sample, write_dataset


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Landscape, portrait, square and small samples (smaller than S: upscaled), in float16 and float32 groups."""
    samples = []
    for i, (h, w) in enumerate([(36, 64), (64, 36), (40, 40), (20, 30), (36, 64), (48, 80)] * 2):
        s = coord_sample("m", i, h, w, sky_rows=3, invalid_cols=2)
        rng = np.random.default_rng(i)
        s.points[..., 2] = np.where(s.valid, 2.0 + 5.0 * rng.random((h, w)), 0.0).astype(np.float32)
        s.image[...] = rng.integers(0, 256, s.image.shape, dtype=np.uint8)
        if i in (4, 10):
            s.points[0, 0, 2] = 70000.0  # beyond float16: the group is stored as float32
        samples.append(s)
    return write_dataset(tmp_path_factory.mktemp("mixed") / "m", "m", 0, samples=samples, shard_size=6)


def _reference(stream: PointMapStream, step: int, on_device: bool) -> dict[str, np.ndarray]:
    """The batch built from whole decoded samples with augment_into, the loader's former path."""
    start, n = stream.batch_positions(step)
    rows = stream.sequence().rows_at(start, n)
    size = stream.resolution
    random = stream.train and stream.augment.is_random
    out = {
        "image": np.empty((n, 3, size, size), np.uint8),
        "points": np.empty((n, 3, size, size), np.float32),
        "mask": np.empty((n, size, size), np.uint8),
        "photometric": np.zeros((n, len(PHOTO_COLUMNS))),
    }
    for j, row in enumerate(rows):
        image, points, mask = stream.read_row(int(row))
        rng = sample_rng(stream.seed, start + j, stream.rows.sample_id(int(row))) if random else None
        pts = np.empty((3, size, size), points.dtype)
        augment_into(
            image, points, mask, stream.augment, rng, out["image"][j], pts, out["mask"][j],
            out["photometric"][j] if on_device else None,
        )  # fmt: skip
        out["points"][j] = pts
    return out


@pytest.mark.parametrize("on_device", [False, True])
@pytest.mark.parametrize(("preset", "size"), [("stage2", 32), ("stage1", 32), ("none", 32), ("stage2", 16)])
def test_windowed_batches_are_augment_into_of_the_whole_samples(
    mixed: Path, preset: str, size: int, on_device: bool
) -> None:
    train = preset != "none"
    stream = PointMapStream(
        mixed, size, seed=3, train=train, augment=preset if train else None, batch_size=2, steps=12,
        photometric_on_device=on_device,
    )  # fmt: skip
    dtypes = set()
    for step, batch in enumerate(stream):
        ref = _reference(stream, step, on_device)
        dtypes.add(batch["points"].dtype)
        assert np.array_equal(batch["image"].numpy(), ref["image"])
        got = batch["points"].float().numpy()
        assert got.tobytes() == ref["points"].tobytes()  # float16 widens exactly: same bits as float32
        mask = ref["mask"]
        assert torch.equal(batch["valid"], torch.from_numpy(mask & 1 > 0))
        assert torch.equal(batch["sky"], torch.from_numpy(mask & 2 > 0))
        if on_device:
            assert np.array_equal(batch["photometric"].numpy(), ref["photometric"])
    assert dtypes == {torch.float16, torch.float32}  # both kinds of batch were compared


@pytest.mark.parametrize("preset", ["stage2", "stage1"])
def test_read_ahead_predecodes_and_serves_a_row_twice_unchanged(mixed: Path, preset: str) -> None:
    """Read-ahead threads decode what no window changes (``FetchedSample.predecode``) and serve a row drawn at
    two positions from one fetch: the batches are those of the stream without read-ahead."""

    def batches(prefetch: int) -> tuple[list[dict], PointMapStream]:
        s = PointMapStream(mixed, 32, seed=5, augment=preset, batch_size=4, steps=8, prefetch=prefetch)
        return list(s), s

    plain, _ = batches(0)
    ahead, stream = batches(2)
    rows = [int(r) for t in range(8) for r in stream.sequence().rows_at(*stream.batch_positions(t))]
    assert len(rows) > len(set(rows))  # some rows are drawn at several positions (12 rows, 32 draws)
    assert stream._ahead is not None and stream._ahead.hits > 0
    for a, b in zip(plain, ahead, strict=True):
        for key in ("image", "points", "valid", "sky"):
            assert torch.equal(a[key], b[key]), key


def test_a_row_whose_manifest_size_disagrees_with_its_shard_is_skipped(tmp_path: Path, caplog) -> None:
    """The size check runs on the fetched arrays' shapes before anything is decoded: a manifest that says
    another size than the shard holds skips the row, naming both, instead of cropping the wrong window."""
    from datakit.format.manifest import read_manifest, write_manifest

    ds = write_dataset(tmp_path / "s", "s", 3)
    rows = read_manifest(ds).to_pylist()
    rows[1]["height"] = 20
    write_manifest(ds, rows, "s", "fixture-1")
    stream = PointMapStream(ds, 16, batch_size=3, train=False)
    (batch,) = list(stream)
    assert len(batch["id"]) == 2 and stream.skipped == 1
    assert any("manifest says 20x40" in r.getMessage() for r in caplog.records)
