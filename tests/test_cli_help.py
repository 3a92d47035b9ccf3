"""`--help` of every `datakit` and `pointdit` sub-command: each option says what it is and shows its default."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from datakit.cli import build_parser as datakit_parser
from pointdit.cli import build_parser as pointdit_parser


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _commands() -> list[tuple[str, argparse.ArgumentParser]]:
    out = []
    for prog, build in (("datakit", datakit_parser), ("pointdit", pointdit_parser)):
        out += [(f"{prog} {name}", sub) for name, sub in _subcommands(build()).items()]
    return out


def test_there_are_commands_to_walk() -> None:
    names = [n for n, _ in _commands()]
    assert {"datakit synth", "datakit convert", "datakit query", "pointdit train", "pointdit eval"} <= set(
        names
    )


@pytest.mark.parametrize("name, sub", _commands(), ids=[n for n, _ in _commands()])
def test_every_option_has_help_that_shows_its_default(name: str, sub: argparse.ArgumentParser) -> None:
    formatter = sub._get_formatter()  # the parser's own formatter class: what `--help` prints
    bad = []
    for action in sub._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        label = "/".join(action.option_strings) or action.metavar or action.dest
        if not (action.help or "").strip():
            bad.append(f"{label}: no help text")
            continue
        shown = formatter._expand_help(action)
        if action.option_strings and "default" not in shown and "(required)" not in shown:
            bad.append(f"{label}: the help shows no default: {shown!r}")
    assert not bad, f"{name}: " + "; ".join(bad)


@pytest.mark.parametrize("command", ["inspect", "verify", "preview"])
def test_dataset_commands_name_their_input(command: str) -> None:
    sub = _subcommands(datakit_parser())[command]
    positional = [a for a in sub._actions if not a.option_strings]
    assert [a.dest for a in positional] == ["dataset"]
    assert positional[0].metavar == "DATASET" and "s3://" in positional[0].help


def test_help_runs_as_a_command() -> None:
    datakit = str(Path(sys.executable).with_name("datakit"))
    proc = subprocess.run([datakit, "inspect", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    assert proc.stdout.startswith("usage: datakit inspect [-h] DATASET\n"), proc.stdout
