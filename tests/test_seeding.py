"""``datakit.seeding``: the one derivation of reproducible random streams, and the places that use it."""

from __future__ import annotations

import os
import subprocess
import sys
import zlib
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from datakit.seeding import MASK63, seed_sequence, seeded_rng, torch_seed


def _draws(rng: np.random.Generator) -> list[int]:
    return rng.integers(0, 2**62, 4).tolist()


def test_string_keys_do_not_collide_where_a_crc32_would() -> None:
    a, b = "plumless", "buckeroo"  # a known CRC-32 collision: sample ids hashed to 32 bits would share draws
    assert zlib.crc32(a.encode()) == zlib.crc32(b.encode())
    assert torch_seed(0, "t", a) != torch_seed(0, "t", b)
    assert _draws(seeded_rng(0, "t", a)) != _draws(seeded_rng(0, "t", b))


def test_same_keys_same_stream_in_another_interpreter() -> None:
    """No Python ``hash()`` (randomised per process): a DataLoader worker or a resumed run draws the same."""
    code = (
        "from datakit.seeding import seeded_rng, torch_seed;"
        "print(torch_seed(3, 'flow-noise', 5, 'ds/a/0'), seeded_rng(3, 'augment', 7, 'x').integers(0, 2**62))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    here = f"{torch_seed(3, 'flow-noise', 5, 'ds/a/0')} {seeded_rng(3, 'augment', 7, 'x').integers(0, 2**62)}"
    assert out.stdout.split() == here.split()


def test_every_key_seed_and_tag_changes_the_stream() -> None:
    base = _draws(seeded_rng(1, "augment", 5, "x"))
    assert _draws(seeded_rng(1, "augment", 5, "x")) == base
    for other in [
        (2, "augment", 5, "x"),
        (1, "eval-noise", 5, "x"),
        (1, "augment", 6, "x"),
        (1, "augment", 5, "y"),
    ]:
        assert _draws(seeded_rng(*other)) != base, other
    seeds = {torch_seed(0, "flow-noise", step, f"id{i}") for step in range(20) for i in range(50)}
    assert len(seeds) == 1000 and all(0 <= s <= MASK63 for s in seeds)
    torch.Generator().manual_seed(max(seeds))  # in torch's range


def test_int_keys_are_seedsequence_words() -> None:
    """Integer keys go to SeedSequence as they are (negative ones as 64-bit two's complement)."""
    for words in [(0, 0xD7A3, 1, 3), (2**40 + 5, 0xE90C, 1, 0)]:
        want = np.random.Generator(np.random.PCG64(np.random.SeedSequence(list(words))))
        assert _draws(seeded_rng(*words)) == _draws(want)
    assert seed_sequence(-1, 0).entropy == [2**64 - 1, 0]


@pytest.mark.parametrize("key", [1.5, True, None, b"x"])
def test_keys_are_ints_or_strings(key) -> None:
    with pytest.raises(TypeError, match="ints or strings"):
        seeded_rng(0, "t", key)


@dataclass
class _Rows:
    """What ``Sequence`` reads of a ``RowIndex``: two components of 5 and 3 rows."""

    comp_code: np.ndarray
    comp_rows: list[np.ndarray]
    order: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return len(self.order)


def test_stream_sequence_is_still_version_1() -> None:
    """The stream's position -> row function is the one SEQUENCE_VERSION 1 names (checkpoints written before
    the seeding helper resume exactly); changing it requires a new version."""
    from datakit.load.stream import DRAW_BLOCK, SEQUENCE_VERSION, Sequence

    comp_code = np.array([0, 1, 0, 0, 1, 0, 1, 0])
    order = np.argsort(comp_code, kind="stable")
    rows = _Rows(comp_code, np.split(order, [5]), order, np.array([0.7, 0.3]))
    assert SEQUENCE_VERSION == 1
    seed, k = 11, 2

    def v1(tag: int, *words: int) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, tag, *words])))

    rng = v1(0xD7A3, 1, k)
    comp = rng.choice(2, size=DRAW_BLOCK, p=rows.weights)
    want = order[np.array([0, 5])[comp] + rng.integers(0, np.array([5, 3])[comp])]
    got = Sequence(rows, seed, "draws").rows_at(k * DRAW_BLOCK, DRAW_BLOCK)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(
        Sequence(rows, seed, "epochs").rows_at(k * 8, 8), v1(0xE90C, 1, k).permutation(8)
    )
    sub = Sequence(rows, seed, "draws").substitute(position=40, row=1, attempt=2)
    assert sub == rows.comp_rows[1][int(v1(0x5B57, 40, 2).integers(0, 3))]


def test_augmentation_noise_and_scenes_are_derived_by_the_helper() -> None:
    from datakit.load.augment import sample_rng
    from datakit.synth import sample_seed
    from pointdit.evaluate.runner import sample_noise_for

    assert _draws(sample_rng(4, 9, "ds/x/0")) == _draws(seeded_rng(4, "augment", 9, "ds/x/0"))
    gen = torch.Generator().manual_seed(torch_seed(4, "eval-noise", "ds/x/0"))
    assert torch.equal(sample_noise_for("ds/x/0", 4, 8), torch.randn(3, 8, 8, generator=gen))
    # the raw procedural layout documents SeedSequence([seed, crc32(split), index]): raw sets regenerate
    want = np.random.SeedSequence([4, zlib.crc32(b"train"), 9]).generate_state(4)
    np.testing.assert_array_equal(sample_seed(4, "train", 9).generate_state(4), want)


def test_flow_time_and_noise_per_sample_whatever_the_batch() -> None:
    from pointdit.model.flow import FlowConfig
    from pointdit.train.trainer import draw_time_and_noise

    flow, cpu = FlowConfig(), torch.device("cpu")
    t, eps = draw_time_and_noise(["a", "b", "c"], (3, 4, 4), 0, 5, flow, cpu)
    t_b, eps_b = draw_time_and_noise(["c", "b"], (3, 4, 4), 0, 5, flow, cpu)
    assert torch.equal(t[1:2], t_b[1:2]) and torch.equal(eps[1], eps_b[1]) and torch.equal(eps[2], eps_b[0])
    assert not torch.equal(eps[0], eps[1])  # another sample
    assert not torch.equal(
        draw_time_and_noise(["b"], (3, 4, 4), 0, 6, flow, cpu)[1][0], eps[1]
    )  # another step
    assert not torch.equal(
        draw_time_and_noise(["b"], (3, 4, 4), 1, 5, flow, cpu)[1][0], eps[1]
    )  # another seed
