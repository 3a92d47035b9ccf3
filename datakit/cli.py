"""`datakit`: synth | convert | unlock | inspect | verify | preview | sources | mix."""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path


def _cmd_synth(args: argparse.Namespace) -> int:
    from datakit.synth import SynthConfig, write_raw

    size = tuple(int(v) for v in args.size.lower().split("x")) if "x" in args.size else int(args.size)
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

    print(summarize(args.out))
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from datakit.inspect import verify

    result = verify(args.out, progress=not args.quiet)
    for p in result.problems[:50]:
        print(f"PROBLEM {p}")
    if len(result.problems) > 50:
        print(f"... and {len(result.problems) - 50} more problems")
    status = "OK" if result.ok else "FAILED"
    print(f"verify {args.out}: {status}: {result.checked} samples checked, {len(result.problems)} problems")
    return 0 if result.ok else 1


def _cmd_preview(args: argparse.Namespace) -> int:
    from datakit.inspect import preview_grid
    from datakit.pictures import save_png

    grid = preview_grid(args.out, n=args.n, tile_height=args.tile_height)
    path = save_png(args.png, grid)
    print(f"preview: wrote {path} ({grid.shape[1]}x{grid.shape[0]}): rgb | depth | points xyz | valid/sky")
    return 0


def _cmd_sources(args: argparse.Namespace) -> int:
    from datakit.sources import available_sources

    sources = {n: c for n, c in available_sources().items() if not n.startswith("_")}  # "_x": test doubles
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="datakit", description="Raw RGB-D datasets -> zarr shards + parquet manifests."
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser(
        "synth", help="render procedural RGB-D scenes (the built-in dataset) into a raw folder"
    )
    s.add_argument("--out", required=True)
    s.add_argument("--n", type=int, default=64)
    s.add_argument("--size", default="256", help="S or HxW")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--split", default="train", help="another name renders disjoint scenes (e.g. eval)")
    s.add_argument("--start-index", type=int, default=0, help="extend an existing tree")
    s.add_argument("--workers", type=int, default=1, help="processes (the output does not depend on it)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_synth)

    c = sub.add_parser("convert", help="convert a raw dataset to shards and a manifest (Ray tasks)")
    c.add_argument("name", help="dataset name (see `datakit sources`)")
    c.add_argument("--src", required=True, help="raw dataset root, as downloaded and extracted")
    c.add_argument("--out", required=True)
    c.add_argument("--workers", type=int, default=None, help="local Ray CPUs (default: all cores)")
    c.add_argument(
        "--address", default=None, help="join an existing Ray cluster (e.g. auto or ray://host:10001)"
    )
    c.add_argument("--shard-size", type=int, default=64)
    c.add_argument("--limit", type=int, default=None, help="convert only the first N discovered samples")
    c.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="converter option")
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
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=_cmd_convert)

    u = sub.add_parser("unlock", help="remove the writer lock a dead conversion left on an object store")
    u.add_argument("out")
    u.set_defaults(func=_cmd_unlock)

    i = sub.add_parser("inspect", help="summarise a converted dataset or a mixture")
    i.add_argument("out")
    i.set_defaults(func=_cmd_inspect)

    v = sub.add_parser("verify", help="read every sample; non-zero exit on any problem")
    v.add_argument("out")
    v.add_argument("--quiet", action="store_true")
    v.set_defaults(func=_cmd_verify)

    pv = sub.add_parser("preview", help="picture grid: rgb | depth | points | mask")
    pv.add_argument("out", help="conversion output dir, manifest or mixture parquet")
    pv.add_argument("--n", type=int, default=8)
    pv.add_argument("--out", dest="png", default="preview.png")
    pv.add_argument("--tile-height", type=int, default=160)
    pv.set_defaults(func=_cmd_preview)

    so = sub.add_parser("sources", help="the datasets datakit knows and the raw layout each expects")
    so.add_argument("name", nargs="?")
    so.add_argument("--verbose", "-v", action="store_true")
    so.add_argument("--markdown", action="store_true", help="print the README dataset table")
    so.set_defaults(func=_cmd_sources)

    m = sub.add_parser("mix", help="build a mixture parquet from a spec and converted datasets")
    m.add_argument("spec", help="mixture YAML (manifests/stage2.yaml)")
    m.add_argument("--root", required=True, help="folder holding one converted dataset per name")
    m.add_argument("--out", required=True)
    m.add_argument("--allow-missing", action="store_true", help="drop missing datasets and renormalise")
    m.set_defaults(func=_cmd_mix)
    return p


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse, dispatch to the sub-command, and turn expected errors into one clear line and exit code 2."""
    from datakit.store.core import StoreError  # object-store errors name bucket and key: one line too

    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, PermissionError, StoreError, KeyError, ValueError, RuntimeError) as exc:
        print(f"{parser.prog} {args.command}: error: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["main", "build_parser", "run_cli", "sources_markdown", "Path"]
