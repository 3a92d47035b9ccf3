"""The one derivation of reproducible random streams: (seed, key, key, ...) -> a generator or a seed.

Every draw that must be reproducible -- the loader's sequence and substitutes, each sample's augmentation, the
trainer's per-sample flow time and noise, evaluation's starting noise, the synthetic scenes -- is seeded here,
from the run seed and keys that name it, never from a global RNG, a worker id or the batch it lands in. That
is what makes a stream a pure function of its position (exact resume, any worker or rank count).

Keys are ints or strings. An int is used as it is (masked to 64 bits, so a negative int is its two's
complement); a string is replaced by the 64-bit BLAKE2b hash of its UTF-8 bytes, so that sample ids do not
collide (a 32-bit CRC would: millions of ids give many pairs). The words go to NumPy's ``SeedSequence``
unchanged, which is why the stream's integer-keyed sequence is the same as before this module existed
(``datakit.load.sequence.SEQUENCE_VERSION`` 1). ``SeedSequence`` zero-pads its entropy and splits ints wider than
32 bits into words, so ``(1,)`` and ``(1, 0)``, or ``(2**32,)`` and ``(0, 1)``, give the same stream: make the
first key a tag naming the purpose (a string, or one of the stream's integer tags) and give each tag a fixed
number of keys.
"""

from __future__ import annotations

import hashlib

import numpy as np

MASK64 = (1 << 64) - 1
MASK63 = (1 << 63) - 1  # torch.Generator.manual_seed takes a non-negative int64


def _word(key: int | str) -> int:
    if isinstance(key, str):
        return int.from_bytes(hashlib.blake2b(key.encode("utf-8"), digest_size=8).digest(), "little")
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        return int(key) & MASK64
    raise TypeError(f"seed keys are ints or strings, got {type(key).__name__} {key!r}")


def seed_sequence(seed: int, *keys: int | str) -> np.random.SeedSequence:
    """The ``SeedSequence`` of (seed, keys...): the one derivation every generator in the project comes from."""
    return np.random.SeedSequence([_word(seed), *(_word(k) for k in keys)])


def seeded_rng(seed: int, *keys: int | str) -> np.random.Generator:
    """A NumPy generator (PCG64) for (seed, keys...)."""
    return np.random.Generator(np.random.PCG64(seed_sequence(seed, *keys)))


def torch_seed(seed: int, *keys: int | str) -> int:
    """A 63-bit int for ``torch.Generator().manual_seed`` from (seed, keys...), the same derivation."""
    return int(seed_sequence(seed, *keys).generate_state(1, np.uint64)[0]) & MASK63


__all__ = ["seed_sequence", "seeded_rng", "torch_seed"]
