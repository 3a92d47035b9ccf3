"""The README's dataset table is generated from the converters; this keeps the two from drifting apart."""

from __future__ import annotations

import re
from pathlib import Path

from datakit.cli import sources_markdown
from datakit.sources import available_sources

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_dataset_table_is_current() -> None:
    text = README.read_text()
    m = re.search(r"<!-- datasets-table:start -->\n(.*)\n<!-- datasets-table:end -->", text, flags=re.S)
    assert m, "README lacks the dataset table markers"
    expected = sources_markdown({n: c for n, c in available_sources().items() if not n.startswith("_")})
    assert m.group(1) == expected, "regenerate with: datakit sources --markdown"


def test_readme_opens_with_the_two_commands() -> None:
    head = README.read_text().split("```")[1]
    assert "make demo" in head and "make test" in head
