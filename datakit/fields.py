"""The one coercer of declared fields: a raw value (a CLI ``key=value`` string or a YAML value) becomes the
dataclass field's declared type and is checked against the field's rule, or one line says why not.

Both sides declare what a value may be once, beside the field, and this module enforces it:

* the converters' Options (``datakit convert --option depth_scale=0.001``): ``checks = {"depth_scale":
  POSITIVE}`` in the Options class (``datakit.sources.base``), read from text by ``parse_text``, and checked
  again on an Options object built in code by ``check_fields`` (strict: no conversion, so a provenance
  record never depends on how a value was spelt);
* the trainer's, predictor's and evaluator's configs (YAML files and ``--set section.field=value``):
  ``every: int = checked(10, ge=1)``, read by ``build_dataclass`` / ``coerce_value`` and re-checked (and
  normalised) in place by ``check_dataclass``;
* the mixture specs (``manifests/*.yaml``, ``datakit.load.mixture``), checked value by value with ``check_value``.

Every refusal has one wording, ``<where>=<value>: expected <what is allowed>``
(``run.checkpoint_every=0: expected an integer >= 1``, ``procedural: option depth_scale='-1': expected a
number > 0``). A number is finite unless its rule says ``finite=False`` ("or inf"); NaN never means anything.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_type_hints

__all__ = [
    "FieldError",
    "Rule",
    "build_dataclass",
    "check_dataclass",
    "check_fields",
    "check_value",
    "checked",
    "coerce_value",
    "parse_fields",
    "parse_text",
]


@dataclass(frozen=True)
class Rule:
    """What values a field may take: bounds for numbers (each element of a sequence), allowed values, allowed
    sequence lengths, and an order against a sibling field. ``None`` (an Optional field switched off) always
    passes; the type itself is the field's annotation."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[Any, ...] | None = None
    finite: bool = True  # refuse +-inf (False where inf means "no bound", e.g. a max_depth)
    below: str | None = None  # must be < this sibling field's value (min_depth below max_depth)
    lengths: tuple[int, ...] | None = None  # allowed lengths of a sequence field

    def bounds(self) -> str:
        return " and ".join(
            f"{op} {_num(v)}"
            for op, v in ((">=", self.ge), (">", self.gt), ("<=", self.le), ("<", self.lt))
            if v is not None
        )

    def allows(self, v: Any) -> bool:
        if self.choices is not None:
            return v in self.choices
        if isinstance(v, bool) or not isinstance(v, int | float):
            return True  # bounds are for numbers; the type check has spoken for the rest
        v = float(v)
        if math.isnan(v) or (self.finite and math.isinf(v)):
            return False
        return not (
            (self.ge is not None and not v >= self.ge)
            or (self.gt is not None and not v > self.gt)
            or (self.le is not None and not v <= self.le)
            or (self.lt is not None and not v < self.lt)
        )


_FINITE = Rule()  # a field without a rule: any finite value of its type


def checked(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, **rule: Any) -> Any:
    """A dataclass field with a ``Rule`` in its metadata (``factory`` for mutable defaults)."""
    return field(default=default, default_factory=factory, metadata={"rule": Rule(**rule)})


class FieldError(ValueError):
    """One bad value: names where it was given, the value and what is allowed."""

    def __init__(self, where: str, value: Any, allowed: str) -> None:
        super().__init__(f"{where}={_show(value)}: expected {allowed}")


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


# -- describing a type and a rule ---------------------------------------------------------------------------------
def _optional_inner(typ: Any) -> Any | None:
    """X for ``X | None`` / ``Optional[X]``, else None."""
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(typ)) == 2:
            return args[0]
    return None


def _seq_args(typ: Any) -> tuple[Any, ...] | None:
    """The element types of a tuple / list annotation ((X, ...) when variadic), None for anything else."""
    origin = typing.get_origin(typ)
    if typ in (tuple, list):
        return (Any, ...)
    if origin is list:
        return ((typing.get_args(typ) or (Any,))[0], ...)
    if origin is tuple:
        return typing.get_args(typ) or (Any, ...)
    return None


def _bare(name: str) -> str:
    return name.removeprefix("a ").removeprefix("an ")


def type_name(typ: Any, lengths: tuple[int, ...] | None = None) -> str:
    inner = _optional_inner(typ)
    if inner is not None:
        return f"{type_name(inner, lengths)} or null"
    if typing.get_origin(typ) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(typ))
    args = _seq_args(typ)
    if args is not None:
        if len(args) == 2 and args[1] is Ellipsis:
            count = f"{' or '.join(map(str, lengths))} " if lengths else ""
            return f"a list of {count}{_bare(type_name(args[0]))}s" if args[0] is not Any else "a list"
        kinds = {_bare(type_name(a)) for a in args}
        return f"a list of {len(args)} {kinds.pop()}s" if len(kinds) == 1 else f"a list of {len(args)} values"
    if typing.get_origin(typ) is dict or typ is dict:
        return "a mapping"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(
        typ, getattr(typ, "__name__", str(typ))
    )


def allowed(typ: Any, rule: Rule | None) -> str:
    """What ``typ`` under ``rule`` allows, in words: ``an integer >= 1``, ``a number > 0 or inf or null``."""
    inner = _optional_inner(typ)
    if inner is not None:
        return f"{allowed(inner, rule)} or null"
    rule = rule or _FINITE
    if rule.choices is not None:
        return "one of " + ", ".join(repr(c) for c in rule.choices)
    base, bounds = type_name(typ, rule.lengths), rule.bounds()
    text = (
        (f"{base}, each {bounds}" if _seq_args(typ) is not None else f"{base} {bounds}") if bounds else base
    )
    return text + (" or inf" if not rule.finite and _numeric(typ) else "")


def _numeric(typ: Any) -> bool:
    args = _seq_args(typ)
    return any(_numeric(a) for a in args if a is not Ellipsis) if args is not None else typ is float


# -- conversion: "yaml" (a YAML value), "text" (a CLI string), "strict" (already typed: check only) ----------------
_TRUE, _FALSE = ("true", "yes", "on"), ("false", "no", "off")


def _scalar(value: Any, typ: Any, mode: str) -> Any:
    """``value`` as ``typ`` or ValueError."""
    if typ is Any:
        return value
    inner = _optional_inner(typ)
    if inner is not None or typing.get_origin(typ) in (typing.Union, types.UnionType):
        if value is None or (mode == "text" and value.lower() in ("none", "null", "")):
            if type(None) in typing.get_args(typ):
                return None
            raise ValueError(value)
        for member in (a for a in typing.get_args(typ) if a is not type(None)):
            try:
                return _convert(value, member, mode)
            except ValueError:
                continue
        raise ValueError(value)
    if value is None:
        raise ValueError(value)
    if typing.get_origin(typ) is Literal:
        if value in typing.get_args(typ):
            return value
        raise ValueError(value)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if mode != "strict" and isinstance(value, str):
            words = (*_TRUE, "1", *_FALSE, "0") if mode == "text" else (*_TRUE, *_FALSE)
            if value.lower() in words:
                return value.lower() in (*_TRUE, "1")
        raise ValueError(value)
    if isinstance(value, bool):
        raise ValueError(value)  # True is an int to Python, never a count or a rate to a user
    if typ is int:
        if isinstance(value, int):
            return value
        if mode == "yaml" and isinstance(value, float) and value.is_integer():
            return int(value)
        if mode != "strict" and isinstance(value, str):
            return int(value.strip())
        raise ValueError(value)
    if typ is float:
        if isinstance(value, int | float):
            return value if mode == "strict" else float(value)
        if mode != "strict" and isinstance(value, str):
            return float(value.strip())
        raise ValueError(value)
    if typ is str:
        if isinstance(value, str):
            return value
        if mode == "yaml" and isinstance(value, int | float):
            return str(value)  # a path or name that YAML read as a number
        raise ValueError(value)
    if typ is dict or typing.get_origin(typ) is dict:
        if isinstance(value, dict):
            return value if mode == "strict" else dict(value)
        raise ValueError(value)
    if isinstance(typ, type) and isinstance(value, typ):
        return value
    if mode == "yaml":
        raise ValueError(value)
    return value  # a type this module does not know: text stays text, a built value is its own business


def _convert(value: Any, typ: Any, mode: str) -> Any:
    args = _seq_args(_optional_inner(typ) or typ)
    if args is None or (value is None and _optional_inner(typ) is not None):
        return _scalar(value, typ, mode)
    if mode == "text" and _optional_inner(typ) is not None and value.lower() in ("none", "null", ""):
        return None
    seq_type = typing.get_origin(_optional_inner(typ) or typ) or (_optional_inner(typ) or typ)
    if mode == "text":
        value = [p for p in value.split(",") if p]
    elif mode == "strict" and not isinstance(value, seq_type):
        raise ValueError(value)
    elif not isinstance(value, list | tuple):
        raise ValueError(value)
    elems = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
    if len(elems) != len(value):
        raise ValueError(value)
    out = [_scalar(v, t, mode) for v, t in zip(value, elems)]
    if mode == "strict":
        return value
    return out if seq_type is list else tuple(out)


def _checked(raw: Any, typ: Any, rule: Rule | None, where: str, mode: str) -> Any:
    try:
        out = _convert(raw, typ, mode)
    except ValueError:
        raise FieldError(where, raw, allowed(typ, rule)) from None
    if out is None:
        return None
    r = rule or _FINITE
    values = out if isinstance(out, list | tuple) and _seq_args(_optional_inner(typ) or typ) else (out,)
    if r.lengths is not None and isinstance(out, list | tuple) and len(out) not in r.lengths:
        raise FieldError(where, raw, allowed(typ, rule))
    if not all(r.allows(v) for v in values):
        raise FieldError(where, raw, allowed(typ, rule))
    return out


def coerce_value(value: Any, typ: Any, rule: Rule | None, where: str) -> Any:
    """A YAML value converted to ``typ`` (``"1e-4"`` -> 1e-4, ``[0, 0.5]`` -> (0.0, 0.5)) and checked."""
    return _checked(value, typ, rule, where, "yaml")


def parse_text(text: str, typ: Any, rule: Rule | None, where: str) -> Any:
    """A command-line string converted to ``typ`` and checked: ``"3"`` -> 3, ``"4,7"`` -> (4, 7) for a tuple,
    ``none`` / ``null`` / empty -> None for an Optional field, ``1/0 yes/no true/false on/off`` for a bool."""
    return _checked(str(text), typ, rule, where, "text")


def check_value(value: Any, typ: Any, rule: Rule | None, where: str) -> None:
    """Refuse a value that is not already of ``typ`` (an int is a float) or that ``rule`` does not allow."""
    _checked(value, typ, rule, where, "strict")


# -- dataclasses ----------------------------------------------------------------------------------------------------
Extra = Mapping[type, Mapping[str, Rule]]


def field_rule(cls: type, f: dataclasses.Field, extra: Extra | None = None) -> Rule | None:
    """A field's rule: its ``rule`` metadata, else the class's ``checks`` table (the converters' Options), else
    one registered for a class the caller does not own (``extra``)."""
    return (
        f.metadata.get("rule")
        or (getattr(cls, "checks", None) or {}).get(f.name)
        or (extra or {}).get(cls, {}).get(f.name)
    )


def _check_below(obj: Any, name: str, rule: Rule | None, where: str, typ: Any) -> None:
    if rule is None or rule.below is None:
        return
    value, other = getattr(obj, name), getattr(obj, rule.below, None)
    for v in (value,) if not isinstance(value, tuple) else value:
        if isinstance(v, int | float) and isinstance(other, int | float) and not math.isnan(other):
            if not v < other:
                raise FieldError(where, value, f"{allowed(typ, rule)} below {rule.below} (= {other!r})")


def check_fields(obj: Any, prefix: str = "", default: Rule | None = None) -> None:
    """Check every field of a dataclass built in code against its type (strictly: nothing is converted) and
    its rule; each field is named ``<prefix><name>`` (``procedural: option depth_scale``), and ``default`` is
    the rule of a field that states none."""
    cls = type(obj)
    names = {f.name for f in dataclasses.fields(obj)}
    for name in getattr(cls, "checks", None) or {}:
        if name not in names:
            raise TypeError(f"{cls.__name__}.checks names {name!r}, which is not a field")
    try:
        hints = get_type_hints(cls)
    except Exception:  # noqa: BLE001 - unresolvable annotations: check the rules, not the types
        hints = {}
    for f in dataclasses.fields(obj):
        rule, typ, where = field_rule(cls, f) or default, hints.get(f.name, Any), f"{prefix}{f.name}"
        check_value(getattr(obj, f.name), typ, rule, where)
        _check_below(obj, f.name, rule, where, typ)


def parse_fields(
    cls: type, pairs: Mapping[str, str], noun: str = "field", default: Rule | None = None
) -> Any:
    """``cls`` from ``key=value`` strings, each parsed to its field's type and checked against its rule
    (``default`` where the field states none); a field is named ``<noun> <key>`` (``option depth_scale``)."""
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, raw in pairs.items():
        if key not in fields:
            raise ValueError(f"unknown {noun} {key!r}; known: {sorted(fields)}")
        rule = field_rule(cls, fields[key]) or default
        kwargs[key] = parse_text(raw, hints.get(key, str), rule, f"{noun} {key}")
    return cls(**kwargs)


def build_dataclass(cls: type, data: Any, where: str = "", extra: Extra | None = None) -> Any:
    """A (nested) dataclass from a mapping (YAML): unknown keys, wrong types and disallowed values refused."""
    if not isinstance(data, dict):
        raise ValueError(
            f"{where or 'config'}: expected a mapping of fields, got {_show(data)} ({type(data).__name__})"
        )
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in set(data) - set(fields))
    if unknown:
        hint = difflib.get_close_matches(unknown[0], list(fields), n=1)
        raise ValueError(
            f"unknown config field {f'{where}.{unknown[0]}'.lstrip('.')!r}"
            + (f" (did you mean {hint[0]!r}?)" if hint else "")
            + f"; known in {where or 'the config'}: {', '.join(fields)}"
        )
    kwargs = {}
    for key, value in data.items():
        typ, name = hints[key], f"{where}.{key}".lstrip(".")
        if dataclasses.is_dataclass(typ):
            kwargs[key] = build_dataclass(typ, {} if value is None else value, name, extra)
        else:
            kwargs[key] = coerce_value(value, typ, field_rule(cls, fields[key], extra), name)
    return cls(**kwargs)


def check_dataclass(obj: Any, where: str = "", extra: Extra | None = None) -> None:
    """Check (and normalise in place: ``"7"`` -> 7) every field of an already built dataclass tree."""
    hints = get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, name = getattr(obj, f.name), f"{where}.{f.name}".lstrip(".")
        if dataclasses.is_dataclass(hints[f.name]):
            check_dataclass(value, name, extra)
        else:
            rule = field_rule(type(obj), f, extra)
            object.__setattr__(obj, f.name, coerce_value(value, hints[f.name], rule, name))
            _check_below(obj, f.name, rule, name, hints[f.name])
