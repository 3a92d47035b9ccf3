"""Declarative checks for dataclass configs: a field's type hint says what it is, ``rule`` metadata what it
may be, and one walker enforces both.

Configs arrive from YAML files and ``--set section.field=value`` strings, so a wrong value otherwise surfaces
late and far from its cause (``log.every=0`` as a ZeroDivisionError after the first step, ``optim.betas=foo``
inside AdamW). Each field states its constraint once, next to its default::

    every: int = checked(10, ge=1)
    betas: tuple[float, float] = checked((0.9, 0.95), ge=0, lt=1)  # applies to each element

and ``coerce_fields`` / ``check_dataclass`` turn every value into its declared type or raise one line naming
the field, the value and what is allowed: ``run.checkpoint_every=0: expected an integer >= 1``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, get_type_hints


@dataclass(frozen=True)
class Rule:
    """Bounds for numbers (each element of a tuple), allowed values for anything."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[Any, ...] | None = None

    def describe(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        bounds = [
            f"{op} {_num(v)}"
            for op, v in ((">=", self.ge), (">", self.gt), ("<=", self.le), ("<", self.lt))
            if v is not None
        ]
        return " and ".join(bounds)

    def allows(self, v: Any) -> bool:
        if self.choices is not None:
            return v in self.choices
        if isinstance(v, float) and not math.isfinite(v):
            return False
        return not (
            (self.ge is not None and v < self.ge)
            or (self.gt is not None and v <= self.gt)
            or (self.le is not None and v > self.le)
            or (self.lt is not None and v >= self.lt)
        )


def checked(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, **rule: Any) -> Any:
    """A dataclass field with a ``Rule`` in its metadata (``factory`` for mutable defaults)."""
    return field(default=default, default_factory=factory, metadata={"rule": Rule(**rule)})


class FieldError(ValueError):
    """One bad config value: names the field, the value and what is allowed."""

    def __init__(self, where: str, value: Any, allowed: str) -> None:
        super().__init__(f"{where}={_show(value)}: expected {allowed}")


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else str(v)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _optional_inner(typ: Any) -> Any | None:
    """X for ``X | None`` / ``Optional[X]``, else None."""
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(typ)) == 2:
            return args[0]
    return None


def type_name(typ: Any) -> str:
    inner = _optional_inner(typ)
    if inner is not None:
        return f"{type_name(inner)} or null"
    origin = typing.get_origin(typ)
    if origin in (tuple, list):
        args = typing.get_args(typ) or (Any, ...)
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            return f"a list of {type_name(args[0]).removeprefix('a ').removeprefix('an ')}s"
        kinds = {type_name(a).removeprefix("a ").removeprefix("an ") for a in args}
        return f"a list of {len(args)} {kinds.pop()}s" if len(kinds) == 1 else f"a list of {len(args)} values"
    if origin is dict or typ is dict:
        return "a mapping"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(
        typ, getattr(typ, "__name__", str(typ))
    )


def _allowed(typ: Any, rule: Rule | None) -> str:
    inner = _optional_inner(typ)
    if inner is not None:
        return f"{_allowed(inner, rule)} or null"
    base = type_name(typ)
    if rule is None or not rule.describe():
        return base
    if rule.choices is not None:
        return rule.describe()
    if typing.get_origin(typ) in (tuple, list):
        return f"{base}, each {rule.describe()}"
    return f"{base} {rule.describe()}"


def _scalar(value: Any, typ: Any) -> Any:
    """``value`` as ``typ`` (YAML gives ``1e-4`` and ``"3"`` as strings) or raise ValueError."""
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "yes", "on", "false", "no", "off"):
            return value.lower() in ("true", "yes", "on")
        raise ValueError(value)
    if isinstance(value, bool):
        raise ValueError(value)  # True is an int to Python, never a count or a rate to a user
    if typ is int:
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            return int(value.strip())
        raise ValueError(value)
    if typ is float:
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            return float(value.strip())
        raise ValueError(value)
    if typ is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)):
            return str(value)  # a path or name that YAML read as a number
        raise ValueError(value)
    if typ is dict or typing.get_origin(typ) is dict:
        if isinstance(value, dict):
            return dict(value)
        raise ValueError(value)
    if typ is Any:
        return value
    if isinstance(typ, type) and isinstance(value, typ):
        return value
    raise ValueError(value)


def coerce_value(value: Any, typ: Any, rule: Rule | None, where: str) -> Any:
    """``value`` converted to ``typ`` and checked against ``rule``; FieldError otherwise."""
    inner, declared = _optional_inner(typ), typ
    if value is None:
        if inner is None and typ is not Any:
            raise FieldError(where, value, _allowed(typ, rule))
        return None
    if inner is not None:
        typ = inner
    try:
        if typing.get_origin(typ) in (tuple, list):
            args = typing.get_args(typ) or (Any, ...)
            if typing.get_origin(typ) is list:
                args = (args[0], ...)
            if not isinstance(value, (list, tuple)):
                raise ValueError(value)
            elems = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
            if len(elems) != len(value):
                raise ValueError(value)
            seq = [_scalar(v, t) for v, t in zip(value, elems)]
            out: Any = seq if typing.get_origin(typ) is list else tuple(seq)
            values = seq
        else:
            out = _scalar(value, typ)
            values = (out,)
    except ValueError:
        raise FieldError(where, value, _allowed(declared, rule)) from None
    if rule is not None and not all(rule.allows(v) for v in values):
        raise FieldError(where, value, _allowed(declared, rule))
    if isinstance(out, float) and not math.isfinite(out):
        raise FieldError(where, value, "a finite number")
    return out


def field_rule(
    cls: type, f: dataclasses.Field, extra: dict[type, dict[str, Rule]] | None = None
) -> Rule | None:
    """The field's own ``rule`` metadata, else one registered for a class this module does not own."""
    return f.metadata.get("rule") or (extra or {}).get(cls, {}).get(f.name)


def build(cls: type, data: Any, where: str, extra: dict[type, dict[str, Rule]] | None = None) -> Any:
    """A (nested) dataclass from a mapping: unknown keys, wrong types and disallowed values are FieldErrors."""
    if not isinstance(data, dict):
        raise ValueError(
            f"{where or 'config'}: expected a mapping of fields, got {_show(data)} ({type(data).__name__})"
        )
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in set(data) - set(fields))
    if unknown:
        import difflib

        hint = difflib.get_close_matches(unknown[0], list(fields), n=1)
        raise ValueError(
            f"unknown config field {f'{where}.{unknown[0]}'.lstrip('.')!r}"
            + (f" (did you mean {hint[0]!r}?)" if hint else "")
            + f"; known in {where or 'the config'}: {', '.join(fields)}"
        )
    kwargs = {}
    for key, value in data.items():
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            kwargs[key] = build(typ, {} if value is None else value, f"{where}.{key}".lstrip("."), extra)
        else:
            kwargs[key] = coerce_value(
                value, typ, field_rule(cls, fields[key], extra), f"{where}.{key}".lstrip(".")
            )
    return cls(**kwargs)


def check_dataclass(obj: Any, where: str = "", extra: dict[type, dict[str, Rule]] | None = None) -> None:
    """Check (and normalise in place) every field of an already built dataclass tree."""
    hints = get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, name = getattr(obj, f.name), f"{where}.{f.name}".lstrip(".")
        if dataclasses.is_dataclass(hints[f.name]):
            check_dataclass(value, name, extra)
        else:
            object.__setattr__(
                obj, f.name, coerce_value(value, hints[f.name], field_rule(type(obj), f, extra), name)
            )
