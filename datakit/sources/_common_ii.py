"""Small helpers shared by the synthetic driving / game converters (VKITTI2, UrbanSyn, Synscapes, TartanAir,
TartanGround, OmniWorld-Game).

Kept private (leading underscore: the registry does not import it as a source) so that each converter module
still reads like its dataset's documentation, while the few lines every one of them needs (natural sorting,
folder walks, shape checks that name the files) exist once. K in the corner convention and back-projection of
only the valid pixels are ``datakit.geometry.corner_k`` / ``points_from_depth``, shared with every converter.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from datakit.sources.base import Excluded, SampleRef

_DIGITS = re.compile(r"(\d+)")


def natural_key(text: str) -> tuple:
    """Sort key that orders embedded numbers numerically ("rgb_2" before "rgb_10") and is total."""
    parts = _DIGITS.split(text)
    return tuple((0, int(p), p) if p.isdigit() else (1, 0, p) for p in parts)


def check_hw(ref: SampleRef, root: Path, **arrays: np.ndarray) -> tuple[int, int]:
    """All arrays (keyed by their file role) must share (H, W); raise naming the files otherwise."""
    shapes = {role: tuple(a.shape[:2]) for role, a in arrays.items()}
    first = next(iter(shapes.values()))
    if any(s != first for s in shapes.values()):
        desc = ", ".join(
            f"{role} {root / ref.file(role) if ref.has_file(role) else role} {s}"
            for role, s in shapes.items()
        )
        raise ValueError(f"sample {ref.id}: resolutions differ: {desc}")
    return first  # type: ignore[return-value]


def walk_dirs(
    root: Path, max_depth: int, stop: Callable[[Path], bool] | None = None
) -> Iterator[tuple[Path, int]]:
    """Directories under ``root`` (root included, depth 0) down to ``max_depth``, in sorted order.

    ``stop(d)`` true: ``d`` is yielded but not entered (a trajectory folder with thousands of frames need not be
    listed to find the trajectories). Symlinked directories are followed (raw trees are often assembled from
    links); hidden ones are skipped.
    """
    stack: list[tuple[Path, int]] = [(root, 0)]
    while stack:
        d, depth = stack.pop()
        yield d, depth
        if depth >= max_depth or (stop is not None and stop(d)):
            continue
        try:
            names = sorted(
                (e.name for e in os.scandir(d) if e.is_dir() and not e.name.startswith(".")), key=natural_key
            )
        except OSError:
            continue
        stack.extend((d / n, depth + 1) for n in reversed(names))


def list_files(folder: Path) -> list[str]:
    """Entry names in ``folder`` sorted naturally (files, and directories too: a directory where a sample's file
    should be is listed, so that sample fails on load naming the path instead of vanishing from discovery; callers
    match names against the dataset's file patterns); empty when the folder does not exist."""
    try:
        return sorted((e.name for e in os.scandir(folder)), key=natural_key)
    except (FileNotFoundError, NotADirectoryError):
        return []


def rel(root: Path, p: Path) -> str:
    return p.relative_to(root).as_posix()


def group_by(items: list[Path], key: Callable[[Path], str]) -> dict[str, list[Path]]:
    """Items grouped by ``key``, groups and members in first-seen order."""
    out: dict[str, list[Path]] = {}
    for item in items:
        out.setdefault(key(item), []).append(item)
    return out


def pick_modality_dir(copies: list[Path], name: str, root: Path, excluded: list[Excluded]) -> Path | None:
    """The first of several copies of one trajectory folder that holds subfolder ``name``.

    Per-modality zips extracted with different nesting (``ENV/Easy/P000`` vs ``ENV/ENV/Easy/P000``) spread one
    trajectory over several folders; each modality is taken from wherever it is, and a modality present twice is
    read from the first copy and the other listed as excluded (never converted twice).
    """
    found = [c / name for c in copies if (c / name).is_dir()]
    for dup in found[1:]:
        excluded.append(Excluded(rel(root, dup), f"duplicate of {rel(root, found[0])}"))
    return found[0] if found else None
