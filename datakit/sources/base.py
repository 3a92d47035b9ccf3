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
        raise ValueError(f"option {key}: expected a boolean, got {raw!r}")
    if typ is int:
        return int(text)
    if typ is float:
        return float(text)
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
