"""The one field coercer (datakit.fields): a CLI string, a YAML value or a value built in code reaches the same
declared type through the same rule, and every refusal reads ``<where>=<value>: expected <what is allowed>``."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

import pytest

from datakit import Rule, coerce_value
from datakit.fields import FieldError, check_fields, check_value, parse_fields, parse_text
from datakit.sources import get_source, parse_options
from datakit.sources.base import POSITIVE, POSITIVE_OR_INF, Check, validate_options

WORDING = re.compile(r"^[^=\n]+=.+: expected [^\n]+$")


def _refusal(fn, *args) -> str:
    with pytest.raises(FieldError) as info:
        fn(*args)
    msg = str(info.value)
    assert WORDING.match(msg), msg
    return msg


def test_three_entry_points_one_type_one_rule() -> None:
    rule = Rule(ge=1)
    assert parse_text("3", int, rule, "n") == 3  # a command-line string
    assert coerce_value("3", int, rule, "n") == 3 == coerce_value(3.0, int, rule, "n")  # YAML values
    check_value(3, int, rule, "n")  # built in code: checked, never converted
    assert _refusal(check_value, "3", int, rule, "n") == "n='3': expected an integer >= 1"
    assert (
        _refusal(check_value, 3.0, int, rule, "n") == "n=3.0: expected an integer >= 1"
    )  # nothing converted
    for fn in (parse_text, coerce_value, check_value):
        assert _refusal(fn, "0" if fn is not check_value else 0, int, rule, "n").endswith(
            ": expected an integer >= 1"
        )
    assert (
        _refusal(parse_text, "3.0", int, rule, "n") == "n='3.0': expected an integer >= 1"
    )  # text: no rounding


def test_numbers_are_finite_unless_the_rule_says_inf() -> None:
    for fn, inf, nan in ((parse_text, "inf", "nan"), (coerce_value, math.inf, math.nan)):
        assert _refusal(fn, inf, float, Rule(gt=0), "x").endswith("expected a number > 0")
        assert fn(inf, float, Rule(gt=0, finite=False), "x") == math.inf
        assert _refusal(fn, nan, float, Rule(gt=0, finite=False), "x").endswith(
            "expected a number > 0 or inf"
        )
        assert _refusal(fn, inf, float, None, "x").endswith("expected a number")  # no rule: still finite


def test_text_forms() -> None:
    assert parse_text("4,7", tuple[int, ...], Rule(ge=0), "ids") == (4, 7)
    assert parse_text("", tuple[int, ...], None, "ids") == ()
    assert parse_text("none", float | None, Rule(gt=0), "f") is None
    assert parse_text("", str | None, None, "s") is None
    assert [parse_text(t, bool, None, "b") for t in ("1", "yes", "On", "0", "no", "FALSE")] == [True] * 3 + [
        False
    ] * 3
    assert _refusal(coerce_value, "1", bool, None, "b") == "b='1': expected true or false"  # YAML has its own
    assert parse_text("ray", Literal["z", "ray"], None, "k") == "ray"
    assert (
        _refusal(parse_text, "curved", Literal["z", "ray"], None, "k")
        == "k='curved': expected one of 'z', 'ray'"
    )
    assert (
        _refusal(parse_text, "1,2,3", tuple[int, int], None, "hw")
        == "hw='1,2,3': expected a list of 2 integers"
    )


def test_rule_pieces() -> None:
    assert _refusal(check_value, (1, 2, 3), tuple[int, ...], Rule(ge=0, lengths=(0, 4)), "c") == (
        "c=(1, 2, 3): expected a list of 0 or 4 integers, each >= 0"
    )
    check_value((), tuple[int, ...], Rule(ge=0, lengths=(0, 4)), "c")
    assert _refusal(coerce_value, "zero", str, Rule(choices=("ddp", "fsdp")), "p") == (
        "p='zero': expected one of 'ddp', 'fsdp'"
    )
    assert (
        _refusal(check_value, [1, 2], tuple[int, ...], None, "t") == "t=[1, 2]: expected a list of integers"
    )
    assert coerce_value([1, 2], tuple[int, ...], None, "t") == (1, 2)  # YAML has no tuples


@dataclass
class _Opts:
    lo: float = 0.1
    hi: float = math.inf
    mode: Literal["a", "b"] = "a"
    checks = {"lo": Check(ge=0, below="hi"), "hi": POSITIVE_OR_INF}  # noqa: RUF012


def test_dataclass_paths_share_the_wording() -> None:
    opts = parse_fields(_Opts, {"lo": "1", "hi": "inf"}, noun="option")
    assert (opts.lo, opts.hi) == (1.0, math.inf)
    check_fields(opts, "toy: option ")
    with pytest.raises(ValueError, match=r"^option lo='-1': expected a number >= 0$"):
        parse_fields(_Opts, {"lo": "-1"}, noun="option")
    with pytest.raises(ValueError, match=r"^unknown option 'mid'; known: \['hi', 'lo', 'mode'\]$"):
        parse_fields(_Opts, {"mid": "1"}, noun="option")
    with pytest.raises(
        ValueError, match=re.escape("toy: option lo=6.0: expected a number >= 0 below hi (= 5.0)")
    ):
        check_fields(_Opts(lo=6.0, hi=5.0), "toy: option ")

    @dataclass
    class Typo:
        x: float = 1.0
        checks = {"y": POSITIVE}  # noqa: RUF012

    with pytest.raises(TypeError, match="names 'y', which is not a field"):
        check_fields(Typo())


def test_a_converter_option_and_a_config_field_refuse_alike() -> None:
    """The same rule on both sides: the same values refused, with the same "expected ..." tail."""
    procedural = get_source("procedural")
    for raw in ("0", "-1", "nan", "inf", "abc"):
        with pytest.raises(ValueError) as conv:
            parse_options(procedural.Options, {"depth_scale": raw})
        with pytest.raises(ValueError) as cfg:
            coerce_value(raw, float, POSITIVE, "optim.blr")
        assert (
            str(conv.value).split(": expected ")[1]
            == str(cfg.value).split(": expected ")[1]
            == "a number > 0"
        )
    assert parse_options(procedural.Options, {"depth_scale": "0.002"}).depth_scale == 0.002
    validate_options(procedural.Options(depth_scale=2), "procedural")  # an int is a number, unchanged
