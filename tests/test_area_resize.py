"""``area_resize`` is OpenCV's ``INTER_AREA`` byte for byte (``datakit.load.area_resize``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import datakit.load.area_resize as area
from datakit.load.area_resize import area_resize

SIZES = [  # (h, w) -> (dh, dw): the loader's windows, odd and prime sizes, one axis only, integer scales
    ((720, 720), (512, 512)),
    ((480, 480), (256, 256)),
    ((1000, 1000), (512, 512)),
    ((513, 513), (512, 512)),
    ((241, 240), (240, 240)),
    ((97, 131), (64, 50)),
    ((300, 7), (256, 3)),
    ((50, 200), (50, 64)),
    ((1024, 1024), (512, 512)),  # integer scale: OpenCV's other algorithm, taken from OpenCV
    ((90, 60), (45, 40)),  # integer in one axis only: the generic algorithm
]


@pytest.mark.parametrize(("src", "dst"), SIZES)
def test_area_resize_is_opencvs(src: tuple[int, int], dst: tuple[int, int]) -> None:
    rng = np.random.default_rng(src[0] * 7 + dst[1])
    for img in (
        rng.integers(0, 256, (*src, 3), dtype=np.uint8),  # noise: every rounding case
        cv2.GaussianBlur(rng.integers(0, 256, (*src, 3), dtype=np.uint8), (7, 7), 2.0),
        np.full((*src, 3), 255, np.uint8),  # saturation at the top
    ):
        ref = cv2.resize(img, dst[::-1], interpolation=cv2.INTER_AREA)
        got = area_resize(img, *dst)
        assert got.dtype == np.uint8 and got.shape == (*dst, 3)
        assert np.array_equal(got, ref), int((got != ref).sum())


def test_a_strided_window_and_the_compiled_path_are_used() -> None:
    img = np.random.default_rng(0).integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    window = img[:, 300:1020]  # what the loader resamples: a view of a larger image
    assert area._matches_cv2()
    ref = cv2.resize(np.ascontiguousarray(window), (512, 512), interpolation=cv2.INTER_AREA)
    assert np.array_equal(area._compiled_area(np.ascontiguousarray(window), 512, 512), ref)
    assert np.array_equal(area_resize(window, 512, 512), ref)


def test_an_opencv_with_another_algorithm_is_followed(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    monkeypatch.setattr(area, "_MATCHES_CV2", False)
    monkeypatch.setattr(area, "_compiled_area", lambda *a: calls.append(a))
    img = np.random.default_rng(1).integers(0, 256, (45, 45, 3), dtype=np.uint8)
    assert np.array_equal(area_resize(img, 32, 32), cv2.resize(img, (32, 32), interpolation=cv2.INTER_AREA))
    assert not calls
