"""Where the optional real third-party files live: one setting for the tests and the demo.

Some tests check the toolkit against real files from the datasets' own public repositories (one Hypersim frame
with its camera table, Marigold's benchmark split lists, three photographs for ``predict``). They are not part
of this repository (their licences are their owners'); put them in one folder and point ``POINTDIT_REAL_DATA``
at it. Expected layout::

    $POINTDIT_REAL_DATA/hypersim/metadata_camera_parameters.csv
    $POINTDIT_REAL_DATA/hypersim/ai_037_002/images/scene_cam_00_geometry_hdf5/frame.0000.depth_meters.hdf5 ...
    $POINTDIT_REAL_DATA/splits/<Marigold data_split layout>
    $POINTDIT_REAL_DATA/images/*.jpg|png

Default: ``real-data/`` in the checkout (ignored by git). Tests that need a file skip with a reason naming the
missing path; the demo just leaves the photographs out.
"""

from __future__ import annotations

import os
from pathlib import Path

REAL_DATA_ENV = "POINTDIT_REAL_DATA"
DEFAULT_REAL_DATA = Path(__file__).resolve().parent.parent / "real-data"


def real_data_dir() -> Path:
    """The folder named by ``POINTDIT_REAL_DATA``, else ``real-data/`` in the checkout (may not exist)."""
    value = os.environ.get(REAL_DATA_ENV, "").strip()
    return Path(value).expanduser() if value else DEFAULT_REAL_DATA


def real_data_path(*parts: str) -> Path:
    return real_data_dir().joinpath(*parts)


def missing_reason(path: Path) -> str:
    return f"real data not found at {path} (set {REAL_DATA_ENV}; see pipelines/real_data.py)"
