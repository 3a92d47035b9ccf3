"""The compiled decode loops (datakit.format.kernels) equal the numpy passes they replace, bit for bit, on
every unsigned width the codecs use, on row counts that are not a multiple of the four rows a loop walks
side by side, and on values that wrap."""

from __future__ import annotations

import numpy as np
import pytest

from datakit.format import kernels
from datakit.format.array_passes import all_finite, row_cumsum


def _rand(shape, dtype, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, np.iinfo(dtype).max, shape, dtype=np.uint64).astype(dtype)


def _unzigzag(u: np.ndarray) -> np.ndarray:
    s = u.view(u.dtype.str.replace("u", "i"))
    return ((u >> u.dtype.type(1)) ^ (-(s & 1)).view(u.dtype)).astype(u.dtype)


@pytest.mark.parametrize("dtype", [np.uint16, np.uint32])
@pytest.mark.parametrize("shape", [(512, 512), (37, 53), (3, 1024), (1, 1), (6, 2)])
def test_unzigzag_running_sum_equals_numpy(dtype, shape) -> None:
    a = _rand(shape, dtype)
    want = np.cumsum(_unzigzag(a), axis=1, dtype=dtype)
    got = kernels.unzigzag_rows_cumsum(a.copy())
    assert got.dtype == dtype
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("dtype", [np.uint16, np.uint32])
@pytest.mark.parametrize("rows", [[0, 2, 3, 5, 6, 9, 10], [36], [1, 4, 7, 8, 11]])
def test_unzigzag_running_sum_on_some_rows_up_to_a_column(dtype, rows) -> None:
    """The window decoder's use: only the kept rows, only up to the window's last column; the rest untouched."""
    a = _rand((37, 53), dtype)
    got = kernels.unzigzag_rows_cumsum(a.copy(), np.array(rows), 30)
    want = a.copy()
    want[rows, :30] = np.cumsum(_unzigzag(a[rows, :30]), axis=1, dtype=dtype)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("dtype", [np.uint16, np.uint32])
def test_unzigzag_add_equals_numpy(dtype) -> None:
    r, p = _rand((61, 47), dtype, 1), _rand((61, 47), dtype, 2)
    edge = np.array([0, 1, 2, np.iinfo(dtype).max, np.iinfo(dtype).max - 1], dtype)
    r[0, :5], p[0, :5] = edge, edge[::-1]  # the largest residuals and wrapping sums
    want = (_unzigzag(r) + p).astype(dtype)
    np.testing.assert_array_equal(kernels.unzigzag_add(r.copy(), p), want)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", [(13, 31, 3), (5, 1, 3), (64, 64, 3)])
def test_rgb_running_sum_equals_numpy(dtype, shape) -> None:
    a = _rand(shape, dtype, 3)
    np.testing.assert_array_equal(row_cumsum(a.copy()), np.cumsum(a, axis=1, dtype=dtype))


def test_running_sum_of_a_strided_or_four_channel_array_takes_numpy() -> None:
    a = _rand((9, 20, 4), np.uint8, 4)
    np.testing.assert_array_equal(row_cumsum(a.copy()), np.cumsum(a, axis=1, dtype=np.uint8))
    b = _rand((9, 40), np.uint16, 5)[:, ::2]  # not contiguous
    np.testing.assert_array_equal(row_cumsum(b.copy()), np.cumsum(b, axis=1, dtype=np.uint16))


def test_max_magnitude_bits_ignores_the_sign() -> None:
    bits = _rand((50, 70), np.uint16, 6)
    assert kernels.max_magnitude_bits(bits) == int((bits & 0x7FFF).max())
    neg_inf = np.full((8, 8, 3), 0x3C00, np.uint16)  # 1.0 ...
    neg_inf[3, 4, 2] = 0xFC00  # ... and one -inf
    assert kernels.max_magnitude_bits(neg_inf) == 0x7C00
    assert not all_finite(neg_inf.view(np.float16))
    assert all_finite(np.full((8, 8, 3), 0xFBFF, np.uint16).view(np.float16))  # -65504: the largest finite
