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


def test_readme_duckdb_manifest_query_runs(tmp_path: Path, monkeypatch) -> None:
    """The README's duckdb example, verbatim, through duckdb's Python API on two converted fixtures: one row
    per dataset with the sample count and mean valid fraction that pyarrow reads from the same manifests."""
    import duckdb  # the dev extra: a missing reader is a failure, not a skip
    import numpy as np

    from datakit.convert.engine import ConvertConfig, convert
    from datakit.format.manifest import read_manifest
    from datakit.synth import SynthConfig, write_raw
    from tests.fixtures.mvs_synth import write_mvs_synth

    m = re.search(r'`duckdb -c "([^"]+)"`', README.read_text())
    assert m, "README lacks the duckdb manifest example"
    write_raw(tmp_path / "raw" / "procedural", SynthConfig(n=3, size=16, seed=5), progress=False)
    write_mvs_synth(tmp_path / "raw" / "mvs_synth")
    for name in ("procedural", "mvs_synth"):
        convert(
            ConvertConfig(
                name, tmp_path / "raw" / name, tmp_path / "shards" / name, use_ray=False, progress=False
            )
        )
    monkeypatch.chdir(tmp_path)  # the query names 'shards/*/manifest.parquet'
    got = duckdb.sql(m.group(1)).fetchall()
    want = []
    for name in sorted(("procedural", "mvs_synth")):
        table = read_manifest(tmp_path / "shards" / name)
        want.append((name, table.num_rows, float(np.mean(table["valid_frac"].to_numpy()))))
    assert [row[:2] for row in got] == [row[:2] for row in want] and want[0][1] > 0
    np.testing.assert_allclose([row[2] for row in got], [row[2] for row in want], rtol=1e-6)
