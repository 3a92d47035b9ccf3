"""`datakit`: synth | convert | unlock | inspect | verify | preview | sources | mix | query.

Every command fails the same way (``run_cli``, shared with ``pointdit``): one line on stderr naming the input,
the value and what is allowed, exit code 2; a closed output pipe (``datakit inspect ... | head``) ends the
command quietly, as it ends a coreutils program.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

from datakit.fields import FieldError, Rule, check_value


def _check_options(args: argparse.Namespace, rules: dict[str, Rule]) -> None:
    """Refuse an integer option outside its rule, named as it was typed (``--tile-height=0: expected ...``)."""
    for dest, rule in rules.items():
        if getattr(args, dest) is not None:  # None: the option's "not given" default
            check_value(getattr(args, dest), int, rule, "--" + dest.replace("_", "-"))


def _parse_size(text: str) -> int | tuple[int, ...]:
    parts = text.lower().split("x")
    if len(parts) not in (1, 2) or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise FieldError("--size", text, "S or HxW, positive integers (256, 240x320)")
    return tuple(int(p) for p in parts) if len(parts) == 2 else int(parts[0])


def _cmd_synth(args: argparse.Namespace) -> int:
    from datakit.synth import SynthConfig, write_raw

    _check_options(args, {"n": Rule(ge=1), "start_index": Rule(ge=0), "workers": Rule(ge=1)})
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise FieldError(
            "--out", args.out, "a directory (new, or a raw tree to extend); it is an existing file"
        )
    size = _parse_size(args.size)
    cfg = SynthConfig(
        n=args.n,
        size=size,
        seed=args.seed,
        split=args.split,
        start_index=args.start_index,
        workers=args.workers,
    )
    paths = write_raw(args.out, cfg, progress=not args.quiet)
    print(f"synth: wrote {len(paths)} procedural scenes to {args.out}")
    return 0


def _parse_kv(pairs: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise SystemExit(f"--option expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def _cmd_convert(args: argparse.Namespace) -> int:
    from datakit.convert.engine import ConvertConfig, convert

    cfg = ConvertConfig(
        source=args.name,
        src=args.src,
        out=args.out,
        options=_parse_kv(args.option),
        shard_size=args.shard_size,
        workers=args.workers,
        address=args.address,
        connect_timeout=args.connect_timeout,
        limit=args.limit,
        use_ray=not args.no_ray,
        progress=not args.quiet,
        points_dtype=args.points_dtype,
        image_codec=args.image_codec,
        follow_external_symlinks=args.follow_external_symlinks,
    )
    report = convert(cfg)
    print(report.summary())
    print(f"discovered={report.discovered} converted={report.converted} failed={report.failed}")
    if report.converted == 0:  # nothing usable was produced: that is not a success
        why = (
            f"every one of the {report.failed} samples failed (reasons in {report.out}/failures.parquet)"
            if report.failed
            else f"no samples were discovered under {args.src}"
        )
        print(f"datakit convert: error: {why}", file=sys.stderr)
        return 1
    return 0


def _cmd_unlock(args: argparse.Namespace) -> int:
    from datakit.store.lock import break_lock

    print(break_lock(args.out))
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from datakit.inspect import summarize

    print(summarize(args.dataset))
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from datakit.inspect import verify

    result = verify(args.dataset, progress=not args.quiet)
    for p in result.problems[:50]:
        print(f"PROBLEM {p}")
    if len(result.problems) > 50:
        print(f"... and {len(result.problems) - 50} more problems")
    for note in result.notes:
        print(f"NOTE {note}")
    status = "OK" if result.ok else "FAILED"
    print(
        f"verify {args.dataset}: {status}: {result.checked} samples checked, {len(result.problems)} problems"
    )
    return 0 if result.ok else 1


def _cmd_preview(args: argparse.Namespace) -> int:
    from datakit.inspect import preview_grid
    from datakit.pictures import save_png

    _check_options(args, {"n": Rule(ge=1), "tile_height": Rule(ge=1, le=4096)})
    grid = preview_grid(args.dataset, n=args.n, tile_height=args.tile_height)
    path = save_png(args.png, grid)
    print(f"preview: wrote {path} ({grid.shape[1]}x{grid.shape[0]}): rgb | depth | points xyz | valid/sky")
    return 0


def _cmd_sources(args: argparse.Namespace) -> int:
    from datakit.sources import available_sources

    sources = {n: c for n, c in available_sources().items() if not n.startswith("_")}  # "_x": test doubles
    if args.name and args.name not in sources:
        raise FieldError("name", args.name, f"a dataset datakit knows: {', '.join(sources)}")
    if args.markdown:
        print(sources_markdown(sources))
        return 0
    for name, cls in sources.items():
        if args.name and name != args.name:
            continue
        print(f"{name}: {cls.description}")
        if args.name or args.verbose:
            print(f"  sky: {cls.sky_rule}")
            print("  layout under --src:")
            print(textwrap.indent(textwrap.dedent(cls.layout).strip(), "    "))
            opts = _options_help(cls.Options)
            if opts:
                print("  options (--option key=value):")
                for line in opts:
                    print(f"    {line}")
            print()
    if not args.name and not args.verbose:
        print("\n`datakit sources NAME` shows the raw layout and options of one dataset.")
    return 0


def _options_help(options_cls) -> list[str]:
    import dataclasses

    lines = []
    for f in dataclasses.fields(options_cls):
        default = f.default if f.default is not dataclasses.MISSING else "(required)"
        typ = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        lines.append(f"{f.name}: {typ} = {default!r}")
    return lines


def sources_markdown(sources) -> str:
    """The README's dataset table, generated from the converters themselves so it never drifts."""
    lines = ["| name | what it reads | sky rule | options (default) |", "| --- | --- | --- | --- |"]
    for name, cls in sources.items():
        opts = "<br>".join(f"`{o}`" for o in _options_help(cls.Options)) or "none"
        desc = " ".join(cls.description.split()).replace("|", "\\|")
        sky = " ".join(cls.sky_rule.split()).replace("|", "\\|")
        lines.append(f"| `{name}` | {desc} | {sky} | {opts.replace('|', chr(92) + '|')} |")
    return "\n".join(lines)


def _cmd_mix(args: argparse.Namespace) -> int:
    from datakit.load.mixture import build_mixture, summarize_mixture

    path = build_mixture(args.spec, args.root, args.out, allow_missing=args.allow_missing)
    print(summarize_mixture(path))
    print(f"mix: wrote {path}")
    return 0


def _cmd_query(args: argparse.Namespace) -> int:
    from datakit.query import format_result, run_query

    print(format_result(run_query(args.sql, args.root), args.format))
    return 0


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default, ``(required)``, or ``(default: off)`` for a switch, unless
    the help text says what the default is itself."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is argparse.SUPPRESS or "default" in text:
            return text
        if action.required:
            return f"{text} (required)"
        if isinstance(action, argparse._StoreTrueAction):
            return f"{text} (default: off)"
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return f"{text} (default: {_shown(action.default)})"
        return text


def _shown(default: object) -> str:
    """A default as a user would type it: ``none`` for unset, a list's items space-separated."""
    if default is None or default == []:
        text = "none"
    elif isinstance(default, list | tuple):
        text = " ".join(str(v) for v in default)
    else:
        text = str(default)
    return text.replace("%", "%%")  # argparse %-formats help strings


def show_defaults(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``HelpFormatter`` for a parser and every sub-command parser under it (``pointdit`` uses it too)."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                show_defaults(sub)
    return parser


DATASET_HELP = (
    "a converted dataset: its folder (--out of `datakit convert`) or s3:// URL, or a manifest parquet"
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="datakit", description="Raw RGB-D datasets -> zarr shards + parquet manifests."
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser(
        "synth", help="render procedural RGB-D scenes (the built-in dataset) into a raw folder"
    )
    s.add_argument("--out", required=True, help="raw folder to write (the --src of `datakit convert`)")
    s.add_argument("--n", type=int, default=64, help="number of scenes")
    s.add_argument("--size", default="256", help="image size: S or HxW")
    s.add_argument("--seed", type=int, default=0, help="the scenes are a function of (seed, split, index)")
    s.add_argument("--split", default="train", help="another name renders disjoint scenes (e.g. eval)")
    s.add_argument("--start-index", type=int, default=0, help="extend an existing tree")
    s.add_argument("--workers", type=int, default=1, help="processes (the output does not depend on it)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_synth)

    c = sub.add_parser("convert", help="convert a raw dataset to shards and a manifest (Ray tasks)")
    c.add_argument("name", help="dataset name (see `datakit sources`)")
    c.add_argument("--src", required=True, help="raw dataset root, as downloaded and extracted")
    c.add_argument("--out", required=True, help="output folder or s3:// URL (shards, manifest.parquet, ...)")
    c.add_argument("--workers", type=int, default=None, help="local Ray CPUs (default: all cores)")
    c.add_argument(
        "--address",
        default=None,
        help="join an existing Ray cluster (e.g. auto, host:6379 or ray://host:10001; default: a private "
        "local session)",
    )
    c.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,
        help="seconds to wait for the cluster at --address before giving up",
    )
    c.add_argument("--shard-size", type=int, default=64, help="samples per shard")
    c.add_argument(
        "--limit", type=int, default=None, help="convert only the first N discovered samples (default: all)"
    )
    c.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="converter option, repeatable (`datakit sources NAME` lists them; default: none)",
    )
    c.add_argument("--no-ray", action="store_true", help="run in this process (debugging)")
    c.add_argument(
        "--points-dtype",
        choices=("float16", "float32"),
        default=None,
        help="stored point dtype (default: the converter's; float32 for the evaluation benchmarks)",
    )
    c.add_argument(
        "--image-codec", default="lossless", help="lossless (default) or jpeg:Q, an opt-in lossy image"
    )
    c.add_argument(
        "--follow-external-symlinks",
        action="store_true",
        help="read sample files through symbolic links that point outside --src (refused by default)",
    )
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_convert)

    u = sub.add_parser("unlock", help="remove the writer lock a dead conversion left on an object store")
    u.add_argument("out", metavar="OUT", help="the conversion's --out (a folder or s3:// URL)")
    u.set_defaults(func=_cmd_unlock)

    i = sub.add_parser("inspect", help="summarise a converted dataset or a mixture")
    i.add_argument("dataset", metavar="DATASET", help=DATASET_HELP + " or a mixture parquet")
    i.set_defaults(func=_cmd_inspect)

    v = sub.add_parser("verify", help="read every sample; non-zero exit on any problem")
    v.add_argument("dataset", metavar="DATASET", help=DATASET_HELP)
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_verify)

    pv = sub.add_parser("preview", help="picture grid: rgb | depth | points | mask")
    pv.add_argument("dataset", metavar="DATASET", help=DATASET_HELP + " or a mixture parquet")
    pv.add_argument("--n", type=int, default=8, help="samples, spread evenly over the manifest")
    pv.add_argument("--out", dest="png", default="preview.png", help="the PNG to write")
    pv.add_argument("--tile-height", type=int, default=160, help="height of each panel in pixels")
    pv.set_defaults(func=_cmd_preview)

    so = sub.add_parser("sources", help="the datasets datakit knows and the raw layout each expects")
    so.add_argument("name", nargs="?", help="one dataset: its raw layout and options (default: list all)")
    so.add_argument("--verbose", "-v", action="store_true", help="layout and options of every dataset")
    so.add_argument("--markdown", action="store_true", help="print the README dataset table")
    so.set_defaults(func=_cmd_sources)

    m = sub.add_parser("mix", help="build a mixture parquet from a spec and converted datasets")
    m.add_argument("spec", help="mixture YAML (manifests/stage2.yaml)")
    m.add_argument("--root", required=True, help="folder holding one converted dataset per name")
    m.add_argument("--out", required=True, help="the mixture parquet to write (a path or s3:// URL)")
    m.add_argument("--allow-missing", action="store_true", help="drop missing datasets and renormalise")
    m.set_defaults(func=_cmd_mix)

    q = sub.add_parser("query", help="SQL (DuckDB) over the manifests, failures and exclusions under a root")
    q.add_argument(
        "sql",
        metavar="SQL",
        help="tables: manifest, failures, excluded (each with dataset and folder columns)",
    )
    q.add_argument(
        "root",
        metavar="ROOT",
        nargs="?",
        default=".",
        help="a converted dataset, a folder (or s3:// URL) of them, or one manifest/mixture parquet",
    )
    q.add_argument("--format", choices=("table", "csv", "json"), default="table", help="how rows are printed")
    q.set_defaults(func=_cmd_query)
    return show_defaults(p)


def one_line(exc: BaseException) -> str:
    """An error's message on one line (a KeyError's without its quotes; a multi-line one joined with "; ")."""
    text = exc.args[0] if isinstance(exc, KeyError) and len(exc.args) == 1 else str(exc)
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    return "; ".join(lines) or type(exc).__name__


def _stdout_closed() -> bool:
    """True when stdout is a pipe whose reader has gone (``... | head`` after head exited)."""
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), 0)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse, dispatch to the sub-command, and turn expected errors into one clear line and exit code 2.

    Object-store, file and value errors name what failed (bucket and key, path, option and value). A reader
    that closed our stdout ends the command quietly with 141 (128 + SIGPIPE, what a shell reports for a
    coreutils program in ``... | head``); Ctrl-C is one line and 130."""
    import os

    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError as exc:
        if not _stdout_closed():  # a socket or a child's pipe, not our reader: an error like any other
            print(f"{parser.prog} {args.command}: error: {one_line(exc)}", file=sys.stderr)
            return 2
        devnull = os.open(os.devnull, os.O_WRONLY)  # the interpreter's final flush must not fail again
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted", file=sys.stderr)
        return 130
    except (OSError, KeyError, ValueError, RuntimeError) as exc:  # StoreError is an OSError
        print(f"{parser.prog} {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "HelpFormatter",
    "main",
    "build_parser",
    "one_line",
    "run_cli",
    "show_defaults",
    "sources_markdown",
    "Path",
]
