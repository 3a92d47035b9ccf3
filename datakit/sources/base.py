"""The source protocol: how to find a dataset's samples under its raw root and decode one.

A source knows nothing of shards, manifests or Ray: ``discover()`` lists sample references in a deterministic
sorted order (plus what the dataset itself excludes, with reasons), and ``load(ref)`` decodes one reference into
a validated ``Sample``. Everything else is the conversion engine's job, so each converter stays a small module
that reads like the dataset's own documentation.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, get_type_hints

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


# -- option values: parsing and declarative checks --------------------------------------------------------------
@dataclass(frozen=True)
class Check:
    """What values an option may take, stated once beside the options (``checks = {"depth_scale": POSITIVE}``
    in an Options dataclass; an unannotated class attribute, so not a field). Numbers only; a tuple option is
    checked element by element; ``None`` (an Optional option switched off) always passes.

    Without a check, every float option still refuses NaN (no option means anything with NaN).
    """

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    finite: bool = True  # refuse +-inf (set False where inf means "no bound", e.g. max_depth)
    below: str | None = None  # must be < this other option's value (e.g. min_depth below max_depth)
    lengths: tuple[int, ...] | None = None  # allowed tuple lengths

    def describe(self) -> str:
        parts = [
            f"{op} {v:g}"
            for op, v in ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le))
            if v is not None
        ]
        num = ("a finite number" if self.finite else "a number (inf allowed)") + (
            " " + " and ".join(parts) if parts else ""
        )
        return num + (f", below {self.below}" if self.below else "")

    def problem(self, value: Any, options: Any) -> str | None:
        if value is None:
            return None
        if isinstance(value, tuple):
            if self.lengths is not None and len(value) not in self.lengths:
                return f"must have {' or '.join(map(str, self.lengths))} values, got {len(value)}"
            return next((p for p in (self.problem(v, options) for v in value) if p), None)
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None  # the type check reports non-numbers
        v = float(value)
        bad = math.isnan(v) or (self.finite and math.isinf(v))
        bad = (
            bad
            or (self.gt is not None and not v > self.gt)
            or (self.ge is not None and not v >= self.ge)
            or (self.lt is not None and not v < self.lt)
            or (self.le is not None and not v <= self.le)
        )
        if not bad and self.below is not None:
            other = getattr(options, self.below, None)
            if isinstance(other, int | float) and not math.isnan(other) and not v < other:
                return f"must be {self.describe()} (= {other!r})"
        return f"must be {self.describe()}" if bad else None


FINITE = Check()  # a principal point or any other real number
POSITIVE = Check(gt=0)  # a scale, focal length, baseline, ...
NON_NEGATIVE = Check(ge=0)  # a lower depth bound, an epsilon, an index
POSITIVE_OR_INF = Check(gt=0, finite=False)  # an upper depth bound where inf means "none"
COUNT = Check(ge=1)  # a stride, a search depth, an iteration count


def validate_options(options: Any, source: str = "") -> None:
    """Refuse option values that cannot mean anything (type, NaN, the declared checks, ``validate()``),
    with one message naming the source, the option, the value and what is allowed."""
    if not dataclasses.is_dataclass(options):
        return
    where = f"{source}: " if source else ""
    try:
        hints = get_type_hints(type(options))
    except Exception:  # noqa: BLE001 - unresolvable annotations: skip the type check, keep the value checks
        hints = {}
    checks: Mapping[str, Check] = getattr(type(options), "checks", {}) or {}
    for f in dataclasses.fields(options):
        value = getattr(options, f.name)
        problem = _type_problem(value, hints.get(f.name))
        if problem is None:
            check = checks.get(f.name) or f.metadata.get("check") or _NOT_NAN
            problem = check.problem(value, options)
        if problem:
            raise ValueError(f"{where}option {f.name}={value!r} is not allowed: {problem}")
    for name in checks:
        if name not in {f.name for f in dataclasses.fields(options)}:
            raise TypeError(f"{type(options).__name__}.checks names {name!r}, which is not an option")
    hook = getattr(options, "validate", None)
    if callable(hook):
        try:
            hook()
        except ValueError as exc:
            raise ValueError(f"{where}{exc}") from None


_NOT_NAN = Check(finite=False)


def _type_problem(value: Any, typ: Any) -> str | None:
    """A short reason when ``value`` does not have the option's declared type (None when it does or unknown)."""
    if typ is None:
        return None
    args = getattr(typ, "__args__", ())
    if type(None) in args:
        if value is None:
            return None
        inner = [a for a in args if a is not type(None)]
        return _type_problem(value, inner[0]) if len(inner) == 1 else None
    if typ is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return None if ok else f"expected a number, got {type(value).__name__}"
    if typ is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        return None if ok else f"expected an integer, got {type(value).__name__}"
    if typ is bool:
        return None if isinstance(value, bool) else f"expected true or false, got {type(value).__name__}"
    if typ is str:
        return None if isinstance(value, str) else f"expected a string, got {type(value).__name__}"
    if args and all(isinstance(a, str) for a in args):  # Literal[...]
        return None if value in args else f"expected one of {list(args)}"
    if typ is tuple or getattr(typ, "__origin__", None) is tuple:
        if not isinstance(value, tuple):
            return f"expected a tuple, got {type(value).__name__}"
        elem = args[0] if args else None
        return (
            next((p for p in (_type_problem(v, elem) for v in value) if p), None) if elem is not ... else None
        )
    return None


def parse_options(options_cls: type, pairs: Mapping[str, str]) -> Any:
    """Build an options dataclass from ``key=value`` strings, converting each value to the field's type."""
    if not pairs:
        return options_cls()
    hints = get_type_hints(options_cls)
    fields = {f.name: f for f in dataclasses.fields(options_cls)}
    kwargs: dict[str, Any] = {}
    for key, raw in pairs.items():
        if key not in fields:
            raise ValueError(f"unknown option {key!r}; known: {sorted(fields)}")
        kwargs[key] = _coerce(raw, hints.get(key, str), key)
    return options_cls(**kwargs)


def _coerce(raw: str, typ: Any, key: str) -> Any:
    text = str(raw)
    if typ is bool or typ == "bool":
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"option {key}={raw!r}: expected a boolean (true/false, yes/no, 1/0)")
    if typ is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"option {key}={raw!r}: expected an integer (e.g. 3)") from None
    if typ is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"option {key}={raw!r}: expected a number (e.g. 0.001, 1e-3 or inf)") from None
    args = getattr(typ, "__args__", ())
    if type(None) in args:  # Optional[X]
        if text.lower() in ("none", "null", ""):
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(text, inner[0], key) if inner else text
    if args and all(isinstance(a, str) for a in args):  # Literal[...]
        if text not in args:
            raise ValueError(f"option {key}: expected one of {list(args)}, got {raw!r}")
        return text
    if typ is tuple or getattr(typ, "__origin__", None) is tuple:
        parts = [p for p in text.split(",") if p]
        elem = args[0] if args else str
        return tuple(_coerce(p, elem, key) for p in parts)
    return text
