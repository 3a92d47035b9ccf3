"""What a decoded array must look like, stated once per converter and checked after every decode.

A reader can only say "this is a valid .npy / PNG / EXR"; it cannot know that TartanAir promises float metres or
that a Kinect never measures 300 m. Without that knowledge a uint16 file is read as metres (every pixel beyond the
sky threshold), and 32 overwritten bytes become eight wild points in a shard. An :class:`ArraySpec` is the
dataset's documented contract (dtype family, rank, channels, the plausible range of finite values and which
non-finite values mean something); :meth:`ArraySpec.check` refuses anything else with a :class:`CodecError`
naming the file, what was found and what the dataset documents.

Garbage that keeps the file's size and structure can only be caught by its values: random bytes read as float32
fall outside a plausible depth range with probability ~0.9 per value, so a handful of overwritten values is
caught with near certainty, while a real frame (whose every value lies in the range) never is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datakit.raw.codec_base import CodecError, PathLike

__all__ = ["ArraySpec"]

_KIND_NAMES = {"f": "float", "u": "unsigned integer", "i": "signed integer", "b": "boolean"}


@dataclass(frozen=True)
class ArraySpec:
    """The contract of one decoded array (e.g. a depth map).

    ``kinds``: allowed numpy dtype kinds ("f" float, "u" unsigned, "i" signed); ``itemsizes``: allowed bytes per
    value (empty = any). ``ndim``: allowed ranks; ``channels``: allowed last-axis lengths of a 3-D array.
    ``finite_range``: closed interval every finite value must lie in (None = no range check); ``zero_ok`` allows
    exact 0 (a common "no data" value) even when the interval starts above 0. ``nan_ok`` / ``posinf_ok`` /
    ``neginf_ok``: whether those values may appear (a converter then decides what they mean). ``doc``: the
    dataset's documented encoding, quoted in every error.
    """

    what: str
    kinds: str = "f"
    itemsizes: tuple[int, ...] = ()
    ndim: tuple[int, ...] = (2,)
    channels: tuple[int, ...] = ()
    finite_range: tuple[float, float] | None = None
    zero_ok: bool = True
    nan_ok: bool = False
    posinf_ok: bool = False
    neginf_ok: bool = False
    doc: str = ""

    def _fail(self, path: PathLike, problem: str) -> CodecError:
        tail = f" (the dataset documents: {self.doc})" if self.doc else ""
        return CodecError(path, f"{self.what}: {problem}{tail}")

    def check(self, path: PathLike, arr: np.ndarray) -> np.ndarray:
        """``arr`` unchanged when it meets the contract; otherwise a :class:`CodecError` naming ``path``."""
        a = np.asarray(arr)
        dt = a.dtype
        if dt.kind not in self.kinds or (self.itemsizes and dt.itemsize not in self.itemsizes):
            allowed = " or ".join(_KIND_NAMES.get(k, k) for k in self.kinds)
            sizes = f" of {'/'.join(str(8 * s) for s in self.itemsizes)} bits" if self.itemsizes else ""
            raise self._fail(
                path, f"dtype {dt} is not {allowed}{sizes} -- a different encoding or a wrong file"
            )
        if a.ndim not in self.ndim:
            raise self._fail(path, f"shape {list(a.shape)} has {a.ndim} dimensions, expected {self.ndim}")
        if a.ndim == 3 and self.channels and a.shape[2] not in self.channels:
            raise self._fail(
                path, f"shape {list(a.shape)} has {a.shape[2]} channels, expected {self.channels}"
            )
        if a.size == 0:
            raise self._fail(path, f"empty array of shape {list(a.shape)}")
        if dt.kind == "f":
            self._check_values(path, a)
        elif self.finite_range is not None:
            self._check_range(path, a, a)
        return arr

    def _check_values(self, path: PathLike, a: np.ndarray) -> None:
        finite = np.isfinite(a)
        if not finite.all():
            for flag, label, mask in (
                (self.nan_ok, "NaN", np.isnan(a)),
                (self.posinf_ok, "+inf", np.isposinf(a)),
                (self.neginf_ok, "-inf", np.isneginf(a)),
            ):
                n = int(np.count_nonzero(mask))
                if n and not flag:
                    raise self._fail(
                        path, f"{n} of {a.size} values are {label}, which the dataset never stores"
                    )
        if self.finite_range is not None:
            self._check_range(path, a[finite], a)

    def _check_range(self, path: PathLike, values: np.ndarray, a: np.ndarray) -> None:
        lo, hi = self.finite_range  # type: ignore[misc]
        with np.errstate(invalid="ignore"):
            bad = (values < lo) | (values > hi)
            if self.zero_ok:
                bad &= values != 0
        n = int(np.count_nonzero(bad))
        if n:
            examples = ", ".join(f"{float(v):.4g}" for v in values[bad][:3])
            zero = " or 0" if self.zero_ok and lo > 0 else ""
            raise self._fail(
                path,
                f"{n} of {a.size} values lie outside the plausible {lo:g}..{hi:g}{zero} (e.g. {examples}): "
                "corrupt data or a different encoding",
            )
