"""The README is an executable contract: every fenced shell command in it runs here, as written, or its block
names the test that covers its equivalent (real data, a GPU or a cluster it cannot have here).

Each ```bash block of README.md is preceded by one marker:

* ``<!-- readme-test: run -->``: every command runs verbatim, in order, with ``bash`` in a scratch folder laid
  out like a checkout (``.venv``, ``configs``, ``manifests`` linked in) and must exit 0;
* ``<!-- readme-test: run-s3 -->``: the same, with the AWS_* environment of a local S3 server (127.0.0.1) that
  holds a bucket ``tour``, after the ``run`` blocks (they make the raw data it converts);
* ``<!-- readme-test: covered by tests/FILE.py::TEST (why) -->``: not runnable here; the named test exists.

So breaking a README command, or adding one without a marker, fails this file.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MARKER = re.compile(r"<!-- readme-test: (run-s3|run|covered by (\S+?)::(\w+)[^>]*) -->")
LINKED = (".venv", "configs", "manifests")


@dataclass(frozen=True)
class Block:
    line: int  # where the block opens in README.md
    marker: str | None  # "run", "run-s3", "covered", or None when the block has no marker
    commands: tuple[str, ...]
    covered_by: tuple[str, str] | None = None  # (test file, test name)


def _commands(body: str) -> tuple[str, ...]:
    """The block's commands: continuation lines joined, blank lines and whole-line comments dropped."""
    joined = re.sub(r"\s*\\\n\s*", " ", body)
    return tuple(ln.strip() for ln in joined.splitlines() if ln.strip() and not ln.strip().startswith("#"))


def readme_blocks(text: str | None = None) -> list[Block]:
    text = README.read_text() if text is None else text
    blocks = []
    for m in re.finditer(r"```(?:bash|sh)\n(.*?)```", text, flags=re.S):
        line = text.count("\n", 0, m.start()) + 1
        before = text[: m.start()].rstrip().rsplit("\n", 1)[-1]
        mk = MARKER.fullmatch(before.strip())
        if mk is None:
            blocks.append(Block(line, None, _commands(m.group(1))))
        elif mk.group(2):
            blocks.append(Block(line, "covered", _commands(m.group(1)), (mk.group(2), mk.group(3))))
        else:
            blocks.append(Block(line, mk.group(1), _commands(m.group(1))))
    return blocks


def test_every_readme_shell_block_is_run_or_names_its_test() -> None:
    blocks = readme_blocks()
    assert len(blocks) >= 6 and sum(b.marker == "run" for b in blocks) >= 1
    unmarked = [f"README.md:{b.line}" for b in blocks if b.marker is None]
    assert not unmarked, f"shell blocks without a readme-test marker: {unmarked}"
    for b in blocks:
        if b.marker == "covered":
            path, name = b.covered_by
            assert (ROOT / path).is_file(), f"README.md:{b.line} names {path}, which does not exist"
            assert re.search(rf"^(async )?def {name}\b", (ROOT / path).read_text(), flags=re.M), (
                f"README.md:{b.line} names {path}::{name}, which does not exist"
            )


def test_the_marker_parser_sees_unmarked_and_covered_blocks() -> None:
    """The guard itself: an unmarked block is reported, a covered one carries its test, comments are dropped."""
    text = (
        "x\n```bash\nmake a\n```\n"
        "<!-- readme-test: covered by tests/test_x.py::test_y (needs a GPU) -->\n```bash\n# c\nrun b \\\n  --c\n```\n"
    )
    a, b = readme_blocks(text)
    assert a.marker is None and a.commands == ("make a",)
    assert (
        b.marker == "covered"
        and b.covered_by == ("tests/test_x.py", "test_y")
        and b.commands == ("run b --c",)
    )


def _scratch_checkout(tmp: Path) -> Path:
    for name in LINKED:
        (tmp / name).symlink_to(ROOT / name)
    return tmp


def _run(cmd: str, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    out = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, (
        f"README command failed ({out.returncode}): {cmd}\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    )
    return out


def _base_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    env["RAY_DEDUP_LOGS"] = "0"
    return env


def test_readme_commands_run_as_written(tmp_path: Path, s3_server) -> None:
    """Every ``run`` block locally, then every ``run-s3`` block against the local S3 server; then what the
    journey made is there and says what it should (the checks a user makes by looking)."""
    if not (ROOT / ".venv" / "bin" / "datakit").exists():
        pytest.skip("the README's commands run from .venv (make venv)")
    import pyarrow.parquet as pq

    work = _scratch_checkout(tmp_path)
    blocks = readme_blocks()
    env = _base_env()
    outputs: dict[str, str] = {}
    for b in (b for b in blocks if b.marker == "run"):
        for cmd in b.commands:
            outputs[cmd] = _run(cmd, work, env).stdout
    tour = work / "tour"
    assert (tour / "preview.png").stat().st_size > 0
    manifest = pq.read_table(tour / "shards" / "procedural" / "manifest.parquet")
    assert manifest.num_rows == 24
    query = next(out for cmd, out in outputs.items() if "datakit query" in cmd)
    assert re.search(r"^procedural\s+24\s", query, re.M) and re.search(
        r"^procedural_eval\s+4\s", query, re.M
    ), query
    ckpts = sorted(p.name for p in (tour / "run" / "checkpoints").iterdir())
    assert "step_00000020.pt" in ckpts, ckpts
    assert list((tour / "predictions").rglob("*.ply")), "predict wrote no point cloud"
    assert list((tour / "report").rglob("*.md")), "eval wrote no report"

    s3_blocks = [b for b in blocks if b.marker == "run-s3"]
    if s3_blocks:
        env_s3 = {**env, **s3_server.env()}
        subprocess.run(
            [sys.executable, "-c", "import s3fs; s3fs.S3FileSystem().mkdir('tour')"],
            env=env_s3,
            check=True,
            timeout=60,
        )
        for b in s3_blocks:
            for cmd in b.commands:
                outputs[cmd] = _run(cmd, work, env_s3).stdout
        assert (tour / "run-s3" / "checkpoints").is_dir()
