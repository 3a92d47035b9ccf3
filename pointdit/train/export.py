"""Reading a checkpoint of either format as one dict, and consolidating a DCP checkpoint into one ``.pt`` file.

Everything that reads weights (``pointdit eval``, ``predict``, ``run.init_from``) goes through
``read_checkpoint``: a ``.pt`` file is read by ``pointdit.train.checkpoint.load_checkpoint``; a DCP step
directory (or a run whose newest checkpoint is one, local or s3://) is loaded in this one process, every
tensor at its full shape, and rearranged into the file format's layout (``model`` / ``ema1`` / ``ema2`` by
name in the model's order, ``optimizer`` index-keyed like ``Optimizer.state_dict``, ``step``, ``loader``,
``rng``, ``config``, ``model_config``). ``export_checkpoint`` writes that dict with ``torch.save``
(atomically), so the consolidated file loads like any file-format checkpoint.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed.checkpoint as dcp

from datakit import atomic_write, open_store
from pointdit.train import checkpoint as ckpt
from pointdit.train.dcp import EXTRA, quiet_single_process, unpack
from pointdit.train.dcp_store import METADATA, STEP_DIR_RE, SafeReader, StepDirs

_FILE_STEP = re.compile(r"^step_(\d{8})\.pt$")


@dataclass(frozen=True)
class Found:
    """One checkpoint: a ``.pt`` file (``file``) or a DCP step directory (``dirs`` + ``name``)."""

    step: int
    file: Path | None = None
    dirs: StepDirs | None = None
    name: str = ""

    @property
    def where(self) -> str:
        return str(self.file) if self.file is not None else self.dirs.path(self.name)


def _is_url(path: str) -> bool:
    return "://" in path and not path.startswith("file://")


def newest_in(location: str | os.PathLike) -> Found | None:
    """The newest checkpoint, of either format, in a checkpoint directory (``RUN/checkpoints`` or s3://)."""
    loc = str(location)
    found: list[Found] = []
    if not _is_url(loc):
        d = Path(loc)
        files = sorted(p for p in d.iterdir() if _FILE_STEP.match(p.name)) if d.is_dir() else []
        last = d / "last.pt"
        if files or last.exists():  # last.pt alone (its step files pruned or copied away) counts too
            step = int(_FILE_STEP.match(files[-1].name).group(1)) if files else -1
            found.append(Found(step, file=last if last.exists() else files[-1]))
    dirs = StepDirs(loc)
    name = dirs.latest()
    if name is not None:
        found.append(Found(int(STEP_DIR_RE.match(name).group(1)), dirs=dirs, name=name))
    return max(found, key=lambda f: f.step) if found else None


def locate(path: str | os.PathLike) -> Found:
    """What a checkpoint argument names: a ``.pt`` file, a DCP step directory, a checkpoint directory or a
    run directory (its ``checkpoints/``), local or s3://; the newest checkpoint where it names several."""
    loc = str(path).rstrip("/")
    if _is_url(loc):
        store = open_store(loc)
        if store.exists(METADATA):
            parent, _, name = loc.rpartition("/")
            return Found(_step_of(name), dirs=StepDirs(parent), name=name)
        candidates = [loc + "/checkpoints", loc] if store.list("checkpoints") else [loc]
    else:
        p = Path(loc)
        if p.is_file():
            return Found(-1, file=p)
        if not p.exists():
            raise FileNotFoundError(f"no checkpoint at {p}")
        if (p / METADATA).is_file():
            return Found(_step_of(p.name), dirs=StepDirs(str(p.parent)), name=p.name)
        candidates = [str(p / "checkpoints"), str(p)] if (p / "checkpoints").is_dir() else [str(p)]
    for c in candidates:
        found = newest_in(c)
        if found is not None:
            return found
    raise FileNotFoundError(f"no checkpoint under {candidates[0]}")


def _step_of(name: str) -> int:
    m = STEP_DIR_RE.match(name)
    return int(m.group(1)) if m else -1


def _nest(flat: dict[str, torch.Tensor], planner_data: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in flat.items():
        path = (planner_data or {}).get(key) or tuple(key.split(".", 1))
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = value
    return out


def read_dcp(dirs: StepDirs, name: str) -> dict[str, Any]:
    """A DCP step directory as the file format's dict, in this process (no process group needed)."""
    where = dirs.path(name)
    with SafeReader(dirs, name) as reader:
        meta = reader.read_metadata()
        flat = {k: torch.empty(v.size, dtype=v.properties.dtype) for k, v in meta.state_dict_metadata.items()}
        if EXTRA not in flat:
            raise RuntimeError(f"{where}: not a trainer checkpoint (no {EXTRA!r} entry)")
        with quiet_single_process():
            dcp.load(flat, storage_reader=reader, no_dist=True)
    nested = _nest(flat, meta.planner_data)
    extra = unpack(nested.pop(EXTRA), where)
    groups = extra.pop("param_groups")
    model_keys, ema_keys = extra.pop("model_keys"), extra.pop("ema_keys")
    order = [n for g in groups for n in g["params"]]
    index = {n: i for i, n in enumerate(order)}
    moments = nested.get("optimizer", {})
    try:
        state = {
            "model": {k: nested["model"][k] for k in model_keys},
            "ema1": {k: nested["ema1"][k] for k in ema_keys},
            "ema2": {k: nested["ema2"][k] for k in ema_keys},
            "optimizer": {
                "state": {index[n]: moments[n] for n in order if n in moments},
                "param_groups": [{**g, "params": [index[n] for n in g["params"]]} for g in groups],
            },
            **extra,
        }
    except KeyError as exc:
        raise RuntimeError(f"{where}: checkpoint lacks the entry {exc}") from None
    missing = [k for k in ckpt.REQUIRED_KEYS if k not in state]
    if missing:
        raise RuntimeError(f"{where}: checkpoint lacks {missing}")
    return state


def read_found(found: Found) -> dict[str, Any]:
    if found.file is not None:
        return ckpt.load_checkpoint(found.file, map_location="cpu")
    return read_dcp(found.dirs, found.name)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Any checkpoint argument (``locate``) as one dict in the file format's layout, read safely."""
    return read_found(locate(path))


def checkpoint_identity(path: str | os.PathLike) -> dict[str, Any]:
    """What changes whenever the weights behind ``path`` change (for caches): the resolved file or the step
    directory's commit object, its size and modification time."""
    found = locate(path)
    if found.file is not None:
        st = os.stat(found.file)
        return {"file": str(found.file.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    key = f"{found.name}/{METADATA}"
    if found.dirs.local:
        st = os.stat(found.dirs.path(key))
        return {
            "file": str(Path(found.dirs.path(key)).resolve()),
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns,
        }
    meta = found.dirs.metadata(found.name)
    save_id = getattr(getattr(meta, "storage_meta", None), "save_id", "")
    return {"file": found.dirs.path(key), "size": found.dirs.store.size(key), "save_id": str(save_id)}


def export_checkpoint(src: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Consolidate the checkpoint ``src`` names into one ``.pt`` file at ``out`` (atomically)."""
    state = read_checkpoint(src)
    out = Path(out)
    if out.is_dir():
        raise ValueError(
            f"OUT={str(out)!r}: expected a file name for the consolidated checkpoint, not a directory"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda f: torch.save(state, f))
    return out


__all__ = [
    "Found",
    "checkpoint_identity",
    "export_checkpoint",
    "locate",
    "newest_in",
    "read_checkpoint",
    "read_dcp",
]
