"""Where DCP checkpoints live and how their files are read safely: step directories on a local disk or s3://.

Layout: ``<checkpoint dir>/step_<8 digits>/`` holds one ``__<rank>_<n>.distcp`` file per rank (written in
parallel by ``torch.distributed.checkpoint``) and ``.metadata``, which DCP's coordinator writes only after
every rank has written its data. A step directory is therefore complete exactly when its ``.metadata``
exists; ``last`` is a small pointer file (``step_<8 digits>``, written atomically after the metadata) naming
the newest complete one, so a save killed at any moment leaves ``last`` on the previous checkpoint.

Object stores have no directories and no rename: ``StoreWriter`` lets DCP write each rank's files into a
local staging directory, and every rank uploads its own files through the project's one store layer
(``datakit.open_store``) before DCP's final collective; the coordinator uploads ``.metadata`` in ``finish``,
after that collective, so the commit object is the last one written here too. ``SafeReader`` downloads what
its rank needs to a temporary directory. Removing a step directory deletes ``.metadata`` first: a half-deleted
directory is incomplete, never a corrupt checkpoint.

Safety: DCP's ``.metadata`` is a pickle. It is read with ``SafeUnpickler``, which rebuilds only DCP's own
metadata classes, ``torch.Size``, dtypes and layouts (the same spirit as ``torch.load(weights_only=True)``
for the file format) and refuses any other global, naming the file. The checkpoint must hold tensors only:
DCP stores non-tensor values as pickled bytes that its loader reads with ``weights_only=False``, so a
``.metadata`` announcing such an entry is refused before anything is read. The shard files themselves are
read by DCP with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import io
import os
import pickle
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch.distributed.checkpoint import FileSystemReader, FileSystemWriter
from torch.distributed.checkpoint.metadata import StorageMeta, TensorStorageMetadata

from datakit import Store, atomic_write, open_store
from pointdit.train.checkpoint import UnsafeCheckpointError

METADATA = ".metadata"
POINTER = "last"
STEP_DIR_RE = re.compile(r"^step_(\d{8})$")

# (module, name) -> what a DCP .metadata may ask the unpickler for; every one builds data, none runs code.
_DCP_META = "torch.distributed.checkpoint.metadata"
_ALLOWED: dict[tuple[str, str], Any] = {}


def _allowed() -> dict[tuple[str, str], Any]:
    if not _ALLOWED:
        import pathlib

        from torch.distributed.checkpoint import filesystem, metadata

        for name in (
            "Metadata",
            "TensorStorageMetadata",
            "TensorProperties",
            "ChunkStorageMetadata",
            "MetadataIndex",
            "StorageMeta",
            "_MEM_FORMAT_ENCODING",
            "BytesStorageMetadata",  # read, so that ``load_metadata`` can refuse it by name
        ):
            _ALLOWED[(_DCP_META, name)] = getattr(metadata, name)
        _ALLOWED[("torch.distributed.checkpoint.filesystem", "_StorageInfo")] = filesystem._StorageInfo
        _ALLOWED[("torch", "Size")] = torch.Size
        _ALLOWED[("torch.serialization", "_get_layout")] = torch.serialization._get_layout
        _ALLOWED[("pathlib", "PosixPath")] = pathlib.PosixPath
        _ALLOWED[("pathlib", "PurePosixPath")] = pathlib.PurePosixPath
        _ALLOWED[("collections", "OrderedDict")] = __import__("collections").OrderedDict
    return _ALLOWED


class SafeUnpickler(pickle.Unpickler):
    """Rebuilds DCP metadata and nothing else (see the module docstring); a refused global raises."""

    def find_class(self, module: str, name: str) -> Any:
        found = _allowed().get((module, name))
        if found is not None:
            return found
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed")


def load_metadata(data: bytes, where: str) -> Any:
    """A ``.metadata`` pickle -> ``Metadata``, refused (one line naming ``where``) unless it is plain DCP
    metadata of tensors only."""
    from torch.distributed.checkpoint.metadata import Metadata

    try:
        meta = SafeUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as exc:
        raise UnsafeCheckpointError(
            f"{where}: refused to load: the DCP metadata asks for Python objects a checkpoint never holds "
            f"({exc}) and may run code when unpickled; only DCP's metadata classes are read"
        ) from None
    except Exception as exc:  # noqa: BLE001 - truncated or not a pickle at all
        raise RuntimeError(
            f"{where}: not a readable DCP metadata file ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(meta, Metadata):
        raise UnsafeCheckpointError(f"{where}: refused to load: a {type(meta).__name__}, not DCP Metadata")
    bad = [k for k, v in meta.state_dict_metadata.items() if not isinstance(v, TensorStorageMetadata)]
    if bad:
        raise UnsafeCheckpointError(
            f"{where}: refused to load: entries {bad[:4]} are pickled objects, not tensors "
            "(DCP would unpickle them with weights_only=False); a checkpoint holds tensors only"
        )
    return meta


class StepDirs:
    """The step directories under one checkpoint location (a local folder or an s3:// prefix)."""

    def __init__(self, location: str | os.PathLike) -> None:
        self.location = str(location)
        self.store: Store = open_store(self.location)
        self.local = "://" not in self.location or self.location.startswith("file://")

    @staticmethod
    def name(step: int) -> str:
        return f"step_{int(step):08d}"

    def path(self, name: str) -> str:
        return self.store.join(name)

    def complete(self) -> list[str]:
        """Names of the complete step directories, oldest first."""
        names = {k.split("/", 1)[0] for k in self.store.list("") if k.endswith("/" + METADATA)}
        return sorted(n for n in names if STEP_DIR_RE.match(n))

    def incomplete(self) -> list[str]:
        keys = self.store.list("")
        dirs = {k.split("/", 1)[0] for k in keys if "/" in k and STEP_DIR_RE.match(k.split("/", 1)[0])}
        if self.local:
            root = Path(self.location.removeprefix("file://"))
            if root.is_dir():  # an empty directory is invisible to a listing of files
                dirs |= {p.name for p in root.iterdir() if p.is_dir() and STEP_DIR_RE.match(p.name)}
        return sorted(d for d in dirs if not self.store.exists(f"{d}/{METADATA}"))

    def latest(self) -> str | None:
        """What ``last`` names if that directory is complete, else the newest complete one."""
        done = self.complete()
        if self.store.exists(POINTER):
            named = self.store.read_bytes(POINTER).decode("utf-8", "replace").strip()
            if named in done:
                return named
        return done[-1] if done else None

    def point_to(self, name: str) -> None:
        data = (name + "\n").encode()
        if self.local:
            atomic_write(Path(self.store.join(POINTER)), lambda f: f.write(data))  # fsynced, renamed
        else:
            self.store.write_bytes(POINTER, data)  # one PUT: atomic on an object store

    def remove(self, name: str) -> None:
        """Delete a step directory, its commit object first."""
        self.store.delete(f"{name}/{METADATA}")
        for key in self.store.list(name + "/"):
            self.store.delete(key)
        if self.local:
            shutil.rmtree(self.store.join(name), ignore_errors=True)

    def metadata(self, name: str) -> Any:
        return load_metadata(self.store.read_bytes(f"{name}/{METADATA}"), self.path(f"{name}/{METADATA}"))


class StoreWriter(FileSystemWriter):
    """DCP's file writer into a local staging folder, each rank uploading its own files to ``store`` under
    ``prefix`` as soon as they are written, the coordinator's ``.metadata`` last (module docstring)."""

    def __init__(self, staging: str, store: Store, prefix: str, **kwargs: Any) -> None:
        super().__init__(staging, **kwargs)
        self.store, self.prefix = store, prefix.strip("/")
        self.coordinator = True

    def set_up_storage_writer(self, is_coordinator: bool, *args: Any, **kwargs: Any) -> None:
        super().set_up_storage_writer(is_coordinator, *args, **kwargs)
        self.coordinator = is_coordinator

    def _upload(self, name: str) -> None:
        local = Path(self.path) / name
        self.store.write_bytes(f"{self.prefix}/{name}", local.read_bytes())
        local.unlink()

    def write_data(self, plan, planner):
        fut = super().write_data(plan, planner)
        for name in sorted({r.storage_data.relative_path for r in fut.wait()}):
            self._upload(name)
        if not self.coordinator:
            shutil.rmtree(self.path, ignore_errors=True)  # nothing left to write here
        return fut

    def finish(self, metadata, results) -> None:
        super().finish(metadata, results)
        self._upload(METADATA)
        shutil.rmtree(self.path, ignore_errors=True)


class SafeReader(FileSystemReader):
    """DCP's file reader with the safe metadata rule; on an object store it downloads, to a temporary folder,
    the metadata and the files its rank's read plan needs (``close`` removes the folder)."""

    def __init__(self, dirs: StepDirs, name: str) -> None:
        self.dirs, self.name = dirs, name
        self._tmp = None if dirs.local else tempfile.mkdtemp(prefix="pointdit-dcp-")
        super().__init__(dirs.path(name) if dirs.local else self._tmp)

    def read_metadata(self, *args: Any, **kwargs: Any) -> Any:
        meta = self.dirs.metadata(self.name)
        if getattr(meta, "storage_meta", None) is None:
            meta.storage_meta = StorageMeta()
        meta.storage_meta.load_id = self.load_id
        return meta

    def read_data(self, plan, planner):
        if self._tmp is not None:
            for rel in sorted({self.storage_data[i.storage_index].relative_path for i in plan.items}):
                target = Path(self._tmp) / rel
                if not target.exists():
                    target.write_bytes(self.dirs.store.read_bytes(f"{self.name}/{rel}"))
        return super().read_data(plan, planner)

    def close(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> SafeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def writer_for(dirs: StepDirs, name: str, staging_root: str | None = None) -> FileSystemWriter:
    """A writer into step directory ``name``: DCP's own on a local disk, ``StoreWriter`` on an object store."""
    if dirs.local:
        return FileSystemWriter(dirs.path(name))
    staging = tempfile.mkdtemp(prefix=f"pointdit-dcp-{name}-", dir=staging_root)
    return StoreWriter(staging, dirs.store, name)


__all__ = [
    "METADATA",
    "POINTER",
    "SafeReader",
    "SafeUnpickler",
    "StepDirs",
    "StoreWriter",
    "load_metadata",
    "writer_for",
]
