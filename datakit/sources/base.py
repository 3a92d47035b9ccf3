"""The source protocol: how to find a dataset's samples under its raw root and decode one.

A source knows nothing of shards, manifests or Ray: ``discover()`` lists sample references in a deterministic
sorted order (plus what the dataset itself excludes, with reasons), and ``load(ref)`` decodes one reference into
a validated ``Sample``. Everything else is the conversion engine's job, so each converter stays a small module
that reads like the dataset's own documentation.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from datakit.fields import Rule, check_fields, parse_fields
from datakit.schema import Sample


@dataclass(frozen=True)
class SampleRef:
    """Everything needed to load one sample later, in another process: small and picklable.

    ``files`` maps a role ("rgb", "depth", "sky", ...) to a path relative to the raw root; ``hw`` is the
    expected (height, width) when the source knows it without decoding (used to group shards by resolution).
    """

    scene: str
    frame: str
    camera: str = "cam0"
    files: tuple[tuple[str, str], ...] = ()
    hw: tuple[int, int] | None = None
    extra: tuple[tuple[str, Any], ...] = ()

    @property
    def id(self) -> str:
        return f"{self.scene}/{self.camera}/{self.frame}"

    def file(self, role: str) -> str:
        for key, value in self.files:
            if key == role:
                return value
        raise KeyError(f"sample {self.id} has no file with role {role!r} (has {[k for k, _ in self.files]})")

    def has_file(self, role: str) -> bool:
        return any(key == role for key, _ in self.files)

    def get(self, key: str, default: Any = None) -> Any:
        for k, v in self.extra:
            if k == key:
                return v
        return default

    @property
    def source(self) -> str:
        """The main file of the sample (the first one listed), relative to the raw root."""
        return self.files[0][1] if self.files else ""


@dataclass(frozen=True)
class Excluded:
    """A sample the dataset itself excludes (documented exclusion list, frame without geometry)."""

    path: str
    reason: str


@dataclass
class Discovery:
    refs: list[SampleRef]
    excluded: list[Excluded] = field(default_factory=list)


@dataclass
class NoOptions:
    """Sources without options use this."""


class Source(ABC):
    """Base class of every dataset converter. Subclasses set the class attributes and implement two methods."""

    name: ClassVar[str]
    description: ClassVar[str] = ""
    layout: ClassVar[str] = ""  # the raw layout expected under --src, as shown by `datakit sources`
    sky_rule: ClassVar[str] = ""
    version: ClassVar[str] = "1"  # bump when the conversion changes its output
    points_dtype: ClassVar[str] = "float16"  # stored point dtype unless --points-dtype says otherwise
    Options: ClassVar[type] = NoOptions

    def __init__(self, root: str | Path, options: Any = None, **overrides: Any) -> None:
        self.root = Path(root)
        if options is None:
            options = self.Options()
        if overrides:
            options = dataclasses.replace(options, **overrides)
        validate_options(options, getattr(self, "name", type(self).__name__))  # before any work starts
        self.options = options

    # -- the two methods a converter implements -----------------------------------------------------------
    @abstractmethod
    def discover(self) -> Discovery:
        """All sample references under the raw root, sorted, plus documented exclusions."""

    @abstractmethod
    def load(self, ref: SampleRef) -> Sample:
        """Decode one sample (raise any exception with a clear message on bad input)."""

    # -- helpers ----------------------------------------------------------------------------------------------
    def path(self, rel: str) -> Path:
        return self.root / rel

    def check_root(self) -> None:
        if not self.root.is_dir():
            raise FileNotFoundError(
                f"{self.name}: raw root {self.root} is not a directory. Expected layout:\n{self.layout}"
            )

    def meta(self, ref: SampleRef, **extra: Any) -> dict[str, Any]:
        """The standard meta dict of a sample, plus extras."""
        out: dict[str, Any] = {
            "dataset": self.name,
            "scene": ref.scene,
            "frame": ref.frame,
            "camera": ref.camera,
            "source": ref.source,
        }
        out.update(extra)
        return out

    def options_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self.options)


# -- option values: parsed and checked by the one field coercer (datakit.fields) ---------------------------------
# What values an option may take is stated once beside the options, in an unannotated class attribute (so not a
# field): ``checks = {"depth_scale": POSITIVE, "min_depth": Check(ge=0, below="max_depth")}``. A tuple option is
# checked element by element (``lengths`` = allowed lengths); ``None`` (an Optional option switched off) always
# passes. Without a check, a float option still refuses NaN (no option means anything with NaN) and allows inf.
Check = Rule  # the converters' word for a Rule in their ``checks`` table

FINITE = Check()  # a principal point or any other real number
POSITIVE = Check(gt=0)  # a scale, focal length, baseline, ...
NON_NEGATIVE = Check(ge=0)  # a lower depth bound, an epsilon, an index
POSITIVE_OR_INF = Check(gt=0, finite=False)  # an upper depth bound where inf means "none"
COUNT = Check(ge=1)  # a stride, a search depth, an iteration count
_NOT_NAN = Check(finite=False)  # an option without a check


def validate_options(options: Any, source: str = "") -> None:
    """Refuse option values that cannot mean anything (type, NaN, the declared checks, ``validate()``),
    with one message naming the source, the option, the value and what is allowed."""
    if not dataclasses.is_dataclass(options):
        return
    where = f"{source}: " if source else ""
    check_fields(options, f"{where}option ", default=_NOT_NAN)
    hook = getattr(options, "validate", None)
    if callable(hook):
        try:
            hook()
        except ValueError as exc:
            raise ValueError(f"{where}{exc}") from None


def parse_options(options_cls: type, pairs: Mapping[str, str]) -> Any:
    """Build an options dataclass from ``key=value`` strings (``--option``): each value is converted to the
    field's type and checked against its check (``option depth_scale='-1': expected a number > 0``)."""
    if not pairs:
        return options_cls()
    return parse_fields(options_cls, pairs, noun="option", default=_NOT_NAN)
