"""Symbolic links in ``--src`` that lead out of it: refused before any work, unless asked for.

A raw tree assembled from links inside it is fine, but a link that leaves ``--src`` (``rgb_00001.png ->
/etc/shadow``, a folder linked to another disk) makes the conversion read files nobody pointed it at, and
their bytes end up in shards. Every file a discovered sample names is resolved; one that lands outside the
resolved ``--src`` is refused with one line naming the link and its target, unless the conversion is started
with ``--follow-external-symlinks`` (``ConvertConfig.follow_external_symlinks``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from datakit.sources import SampleRef

__all__ = ["ExternalSymlink", "check_links"]


class ExternalSymlink(ValueError):
    """A sample's file is reached through a symbolic link that points outside ``--src``."""


def _inside(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def _offending_link(root: Path, rel: str) -> tuple[Path, str] | None:
    """The first link on the way from ``root`` to ``rel`` whose target lies outside ``root``."""
    here = root
    real_root = root.resolve()
    for part in Path(rel).parts:
        here = here / part
        if here.is_symlink() and not _inside(here.resolve(), real_root):
            return here, os.readlink(here)
    return None


def check_links(root: str | Path, refs: Iterable[SampleRef]) -> None:
    """Raise :class:`ExternalSymlink` for the first sample file that resolves outside ``root``.

    Each folder is resolved once and each file costs one ``lstat`` (a real path only for a file that is
    itself a link): a dataset of millions of frames in a few thousand folders is checked at the cost of its
    folders, not of a ``realpath`` per file."""
    root = Path(root)
    real_root = root.resolve()
    folders: dict[Path, Path] = {}
    seen: set[str] = set()
    for ref in refs:
        for _, rel in ref.files:
            if rel in seen:
                continue
            seen.add(rel)
            path = root / rel
            folder = folders.get(path.parent)
            if folder is None:
                folder = folders[path.parent] = path.parent.resolve()
            real = path.resolve() if path.is_symlink() else folder / path.name
            if _inside(real, real_root):
                continue
            found = _offending_link(root, rel)
            if found is None:  # an absolute path or "..": not a link, the source's own business
                continue
            link, target = found
            raise ExternalSymlink(
                f"--src: {link} is a symbolic link to {target} ({link.resolve()}), outside --src {real_root}; "
                "pass --follow-external-symlinks to follow links out of the source tree"
            )
