"""Every discovered sample is accounted for: a directory where a sample's RGB or depth file should be makes
that sample a failure naming the path, it does not vanish from discovery (issue 20, item 3).

The count to keep is the undamaged tree's: manifest + failures + excluded after the damage must equal the
samples and exclusions ``discover()`` finds before it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from datakit.convert.engine import ConvertConfig, convert
from datakit.format.manifest import read_excluded, read_failures, read_manifest
from datakit.sources import get_source
from tests.fixtures.booster import write_booster
from tests.fixtures.diode import write_diode
from tests.fixtures.dynamic_replica import write_dynamic_replica
from tests.fixtures.eden import write_eden
from tests.fixtures.eth3d import write_eth3d
from tests.fixtures.hammer import write_hammer
from tests.fixtures.ibims1 import write_ibims1
from tests.fixtures.irs import write_irs
from tests.fixtures.kitti import options as kitti_options
from tests.fixtures.kitti import write_kitti
from tests.fixtures.mvs_synth import write_mvs_synth
from tests.fixtures.nyuv2 import options as nyuv2_options
from tests.fixtures.nyuv2 import write_nyuv2_png
from tests.fixtures.omniworld_game import write_omniworld_game
from tests.fixtures.scenenet import write_dataset as write_scenenet
from tests.fixtures.synscapes import write_synscapes
from tests.fixtures.tartanair import write_tartanair
from tests.fixtures.tartanground import write_tartanground
from tests.fixtures.urbansyn import write_urbansyn
from tests.fixtures.vkitti2 import write_vkitti2

WRITERS: dict[str, Callable[[Path], object]] = {
    "vkitti2": lambda root: write_vkitti2(root, scenes=(("Scene01", "clone"),), cameras=(0,)),
    "urbansyn": write_urbansyn,
    "synscapes": write_synscapes,
    "tartanair": write_tartanair,
    "tartanground": write_tartanground,
    "omniworld_game": write_omniworld_game,
    "irs": write_irs,
    "eden": write_eden,
    "booster": write_booster,
    "hammer": write_hammer,
    "dynamic_replica": write_dynamic_replica,
    "mvs_synth": write_mvs_synth,
    "scenenet": write_scenenet,
    # the evaluation benchmarks (their split lists name samples the fixtures leave out: planted failures)
    "kitti": write_kitti,
    "nyuv2": write_nyuv2_png,
    "ibims1": write_ibims1,
    "diode": write_diode,
    "eth3d": write_eth3d,
}
# the options a fixture's dataset needs (its split file), from what its writer returns
OPTIONS: dict[str, Callable[[object], object]] = {
    "kitti": lambda info: kitti_options(info["split"]),
    "nyuv2": lambda info: nyuv2_options(info["split"]),
}
CASES = [(name, role) for name in WRITERS for role in ("rgb", "depth")]


def _convert(name: str, root: Path, out: Path, options: object = None) -> tuple[int, dict[str, str], int]:
    cfg = ConvertConfig(source=name, src=root, out=out, options=options, use_ray=False, progress=False)
    report = convert(cfg)
    failures = {f["id"]: f["reason"] for f in read_failures(out)}
    rows, excluded = read_manifest(out).num_rows, len(read_excluded(out))
    assert (report.converted, report.failed, report.excluded) == (rows, len(failures), excluded)
    return rows, failures, excluded


@pytest.mark.parametrize(("name", "role"), CASES, ids=[f"{n}-{r}" for n, r in CASES])
def test_a_directory_instead_of_a_file_is_a_failure(tmp_path, name, role):
    root = tmp_path / "raw"
    info = WRITERS[name](root)
    options = OPTIONS[name](info) if name in OPTIONS else None
    before = get_source(name)(root, options).discover()
    total = len(before.refs) + len(before.excluded)
    _, planted, _ = _convert(
        name, root, tmp_path / "before", options
    )  # failures the fixture plants on purpose
    victim = next(r for r in reversed(before.refs) if f"{name}/{r.id}" not in planted)
    if role == "depth" and not victim.has_file("depth"):
        role = "disparity"
    path = root / victim.file(role)
    assert path.is_file(), path
    path.unlink()
    path.mkdir()  # a directory where the file should be
    (path / "stray.bin").write_bytes(b"x")

    rows, failures, excluded = _convert(name, root, tmp_path / "out", options)
    assert rows + len(failures) + excluded == total
    key = f"{name}/{victim.id}"
    assert failures.keys() == planted.keys() | {key}, failures
    assert f"{path}: is a directory" in failures[key]
