"""Checkpoints: ``RUN/checkpoints/step_<8 digits>.pt`` plus ``last.pt``, written atomically, read safely.

Writing: a checkpoint goes to ``.tmp-<pid>-<uuid>-<name>`` in the same directory (``datakit.atomic_write``,
the one temporary-name scheme), is flushed to disk, then renamed into place, so a write killed at any moment leaves the previous checkpoint untouched and never a half file
under a real name. ``last.pt`` is a hard link to the newest step file (a copy where links are not supported).
A kill can still leave the temporary file behind (up to a checkpoint's size); ``remove_stale_temps`` deletes
those at the next start-up, and only those whose writer is gone.

Reading: a ``.pt`` file is a pickle, and a pickle can run any code while it is read. Every checkpoint is
therefore loaded with ``torch.load(weights_only=True)``, which only rebuilds tensors and plain containers and
refuses everything else (a file that tries is reported as unsafe, naming the file and the Python object it
asked for). Checkpoints hold nothing else: the RNG states are stored as tensors and lists
(``rng_state``) and the config as plain dicts. Checkpoints written before this format kept NumPy's RNG state
as an ``ndarray``; exactly the NumPy globals that rebuild a uint32 array are allow-listed for them (they
construct arrays, never call code), and the state is converted in memory (the next save writes the new form).
"""

from __future__ import annotations

import os
import pickle
import random
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datakit import atomic_write, parse_temp_name, pid_alive, temp_path
from datakit import process_start_time as start_time

STEP_RE = re.compile(r"^step_(\d{8})\.pt$")
REQUIRED_KEYS = ("model", "ema1", "ema2", "optimizer", "step", "loader", "rng", "config")
# What a pre-format-2 checkpoint needs beyond tensors: NumPy's RNG state, one uint32 ndarray (the dtype's
# class, numpy.dtypes.UInt32DType, is reached through numpy.dtype and allowed with it).
LEGACY_NUMPY_GLOBALS = ("numpy._core.multiarray._reconstruct", "numpy.ndarray", "numpy.dtype")


class UnsafeCheckpointError(RuntimeError):
    """The file asks the unpickler for Python objects a checkpoint never holds (possibly malicious)."""


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def save_checkpoint(run_dir: str | Path, state: dict[str, Any], keep: int = 3) -> Path:
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise KeyError(f"checkpoint state lacks {missing}")
    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"step_{int(state['step']):08d}.pt"
    atomic_write(path, lambda f: torch.save(state, f))
    last = d / "last.pt"
    tmp = temp_path(last)  # the same scheme, so remove_stale_temps knows a killed swap's leftover
    try:
        os.link(path, tmp)
    except OSError:
        shutil.copyfile(path, tmp)
    os.replace(tmp, last)
    if keep > 0:
        for old in list_checkpoints(run_dir)[:-keep]:
            old.unlink(missing_ok=True)
    return path


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    d = checkpoint_dir(run_dir)
    if not d.exists():
        return []
    return sorted(p for p in d.iterdir() if STEP_RE.match(p.name))


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    d = checkpoint_dir(run_dir)
    if (d / "last.pt").exists():
        return d / "last.pt"
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


# --- stale temporary files --------------------------------------------------------------------------------------


def _writer_alive(pid: int, written_at: float) -> bool:
    """Whether process ``pid`` may still be writing a file last modified at ``written_at``.

    A PID is reused once its process is gone, so a live PID only counts if that process started before the
    file was last written (Linux: /proc start times); without /proc a live PID is given the benefit."""
    if pid == os.getpid():
        return False  # this process is starting up, not saving: its own leftovers are stale
    if not pid_alive(pid):
        return False
    started = start_time(pid)
    return started is None or started <= written_at + 1.0  # 1 s of slack for clock-tick granularity


def _is_checkpoint_name(name: str) -> bool:
    return name == "last.pt" or STEP_RE.match(name) is not None


def remove_stale_temps(run_dir: str | Path) -> list[tuple[Path, int]]:
    """Delete the ``.tmp-<pid>-[<uuid>-]step_*.pt`` / ``...-last.pt`` files that killed saves left in this run's
    checkpoint directory (never elsewhere, never a file a live writer may still be writing). Returns the
    removed paths and their sizes, so the caller can say what it freed."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    removed = []
    for p in sorted(d.iterdir()):
        temp = parse_temp_name(p.name)
        if temp is None or not _is_checkpoint_name(temp[1]) or p.is_symlink() or not p.is_file():
            continue
        try:
            st = p.stat()
        except FileNotFoundError:
            continue  # its writer finished (renamed it) meanwhile
        if _writer_alive(temp[0], st.st_mtime):
            continue
        p.unlink(missing_ok=True)
        removed.append((p, st.st_size))
    return removed


# --- RNG states as plain data -------------------------------------------------------------------------------------


def rng_state() -> dict[str, Any]:
    """torch / NumPy / Python RNG states as tensors, ints, floats and lists (what weights_only can read)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": [int(version), [int(v) for v in internal], gauss_next],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what ``rng_state`` stored (an empty dict restores nothing)."""
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "numpy" in state:
        n = state["numpy"]
        keys = np.asarray(n["keys"].numpy() if isinstance(n["keys"], torch.Tensor) else n["keys"], np.uint32)
        np.random.set_state(
            (n["kind"], keys, int(n["pos"]), int(n["has_gauss"]), float(n["cached_gaussian"]))
        )
    if "python" in state:
        version, internal, gauss_next = state["python"]
        random.setstate((int(version), tuple(int(v) for v in internal), gauss_next))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _convert_legacy_rng(path: Path, state: dict[str, Any]) -> None:
    """A pre-format-2 ``rng`` entry (NumPy's state as a tuple holding an ndarray) -> the plain form."""
    rng = state.get("rng")
    legacy = rng.get("numpy") if isinstance(rng, dict) else None
    ok = (
        isinstance(legacy, tuple)
        and len(legacy) == 5
        and isinstance(legacy[1], np.ndarray)
        and legacy[1].dtype == np.uint32
        and legacy[1].shape == (624,)
    )
    if not ok:
        raise UnsafeCheckpointError(
            f"{path}: holds NumPy arrays outside the one place an older trainer stored them (rng.numpy); "
            "refused: a checkpoint holds only tensors and plain data"
        )
    kind, keys, pos, has_gauss, cached = legacy
    rng["numpy"] = {
        "kind": str(kind),
        "keys": torch.from_numpy(keys.astype(np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached),
    }
    if isinstance(rng.get("python"), tuple):
        version, internal, gauss_next = rng["python"]
        rng["python"] = [int(version), [int(v) for v in internal], gauss_next]


# --- loading ------------------------------------------------------------------------------------------------------


def _refusal(path: Path, exc: Exception, unsafe: list[str] | None) -> UnsafeCheckpointError:
    text = str(exc)
    names = unsafe or re.findall(r"GLOBAL ([\w.]+)|but got <class '([\w.]+)'>", text)
    names = [n if isinstance(n, str) else next(x for x in n if x) for n in names]
    lines = [
        ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith(("Weights only", "Check"))
    ]
    safe_only = "only tensors and plain data are read (torch.load weights_only=True)"
    if names:
        return UnsafeCheckpointError(
            f"{path}: refused to load: the file asks for Python objects a checkpoint never holds "
            f"({', '.join(sorted(set(names)))}) and may run code when unpickled; {safe_only}"
        )
    detail = lines[-1] if lines else type(exc).__name__
    return UnsafeCheckpointError(
        f"{path}: refused to load: not a pickle the safe loader reads ({detail}); {safe_only}"
    )


def _unsafe_globals(path: Path) -> list[str] | None:
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # noqa: BLE001 - not a zip checkpoint: fall back to the unpickler's message
        return None


def _load_safely(path: Path, map_location: str | torch.device) -> Any:
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        unsafe = _unsafe_globals(path)
        if not unsafe or not set(unsafe) <= set(LEGACY_NUMPY_GLOBALS):
            raise _refusal(path, exc, unsafe) from None
    import numpy._core.multiarray as multiarray  # the exact callables, not names a file could redirect

    allowed = [multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]
    try:
        with torch.serialization.safe_globals(allowed):
            state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise _refusal(path, exc, None) from None
    if isinstance(state, dict):
        _convert_legacy_rng(path, state)
    return state


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint file (or a run directory's newest one) without running any code from it."""
    p = Path(path)
    if p.is_dir():
        found = latest_checkpoint(p)
        if found is None:
            raise FileNotFoundError(f"no checkpoint under {p}/checkpoints")
        p = found
    if not p.exists():
        raise FileNotFoundError(f"no checkpoint at {p}")
    try:
        state = _load_safely(p, map_location)
    except UnsafeCheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise RuntimeError(f"{p}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, dict):
        raise RuntimeError(f"{p}: not a checkpoint (a {type(state).__name__}, not a dict)")
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise RuntimeError(f"{p}: checkpoint lacks {missing}")
    for key in ("model", "ema1", "ema2"):
        bad = [k for k, v in (state[key] or {}).items() if not isinstance(v, torch.Tensor)]
        if not isinstance(state[key], dict) or bad:
            raise RuntimeError(f"{p}: checkpoint entry {key!r} is not a mapping of tensors")
    if isinstance(state["step"], bool) or not isinstance(state["step"], int) or state["step"] < 0:
        raise RuntimeError(f"{p}: checkpoint step {state['step']!r} is not a non-negative integer")
    return state


__all__ = [
    "UnsafeCheckpointError",
    "checkpoint_dir",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "remove_stale_temps",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]
