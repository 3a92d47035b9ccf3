"""Host reads of device tensors, counted on any device (``HostReadCounter``, also around the real trainer:
``trainer_read_counter``), and CUDA's own synchronising calls (``cuda_sync_counter``)."""

from __future__ import annotations

import os
import traceback
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves
from torch.utils.weak import WeakIdKeyDictionary

_PACKAGE_DIR = os.path.dirname(__file__)  # frames of the check's own parts are not a read's site
_READ_OPS = {torch.ops.aten._local_scalar_dense.default}  # item(), float(), int(), bool() of a tensor


class HostReadCounter(TorchDispatchMode):
    """Counts Python-side reads of device tensors: ``item()`` / ``float()`` / ``int()`` / ``bool()`` (aten's
    ``_local_scalar_dense``), ``.cpu()`` / ``.tolist()`` / ``.numpy()`` / ``.to("cpu")``, and copies from a device
    tensor into a host one. Each is a host sync on CUDA. "Device tensors" are the ones ``track`` marks (the
    model's parameters, the batch after ``to_device``) and everything computed from them, so the same count
    works on a CPU-only machine; host-side tensors that stay on the CPU under CUDA too (the loader's counters,
    Adam's step count) are not counted. ``reads`` lists (step, what, where) for each read."""

    def __init__(self) -> None:
        super().__init__()
        self.marked: WeakIdKeyDictionary = WeakIdKeyDictionary()
        self.reads: list[tuple[int, str, str]] = []
        self.step = 0
        self._saved: dict[str, Any] = {}

    def track(self, *objs: Any) -> None:
        for obj in objs:
            if isinstance(obj, torch.nn.Module):
                for t in (*obj.parameters(), *obj.buffers()):
                    self.marked[t] = True
            else:
                for t in tree_leaves(obj):
                    if isinstance(t, torch.Tensor):
                        self.marked[t] = True

    def is_device(self, t: Any) -> bool:
        return isinstance(t, torch.Tensor) and (t.device.type != "cpu" or t in self.marked)

    def _record(self, what: str) -> None:
        stack = [f for f in traceback.extract_stack()[:-2] if os.path.dirname(f.filename) != _PACKAGE_DIR]
        ours = [f for f in stack if "/torch/" not in f.filename]
        sites = [f for f in (ours[-1:] + [f for f in stack if "/torch/" in f.filename][-1:])]
        where = " <- ".join(f"{Path(f.filename).name}:{f.lineno} ({f.name})" for f in reversed(sites)) or "?"
        self.reads.append((self.step, what, where))

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        inputs = [t for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor)]
        device_in = any(self.is_device(t) for t in inputs)
        if device_in and func in _READ_OPS:
            self._record("scalar read (item, float, int, bool)")
        if func is torch.ops.aten.copy_.default and not self.is_device(args[0]) and self.is_device(args[1]):
            self._record("copy to a host tensor")
        if func is torch.ops.aten._to_copy.default and device_in and _device_kw(kwargs) == "cpu":
            if args[0].device.type != "cpu":
                self._record("copy to the host")
        out = func(*args, **kwargs)
        if device_in and func is not torch.ops.aten.copy_.default:
            for t in tree_leaves(out):
                if isinstance(t, torch.Tensor):
                    self.marked[t] = True
        return out

    # .cpu() / .tolist() / .numpy() of a CPU tensor never reach the dispatcher: wrapped while counting
    def __enter__(self):
        counter = self

        def wrap(name: str) -> None:
            orig = getattr(torch.Tensor, name)
            self._saved[name] = orig

            def method(t, *a, **k):
                if counter.is_device(t):
                    counter._record(f".{name}()")
                return orig(t, *a, **k)

            setattr(torch.Tensor, name, method)

        # not .to(): on a CPU-only machine .to(x.device) and .to("cpu") are the same call (on CUDA the
        # dispatcher sees .to("cpu") of a device tensor as a copy to the host, counted above)
        for name in ("cpu", "tolist", "numpy"):
            wrap(name)
        return super().__enter__()

    def __exit__(self, *exc):
        for name, orig in self._saved.items():
            setattr(torch.Tensor, name, orig)
        self._saved.clear()
        return super().__exit__(*exc)


def _device_kw(kwargs: dict) -> str | None:
    dev = kwargs.get("device")
    return None if dev is None else torch.device(dev).type


@contextmanager
def trainer_read_counter() -> Iterator[HostReadCounter]:
    """A ``HostReadCounter`` over ``pointdit.train.trainer.train`` calls made inside the block: the model, each batch
    after ``to_device`` and each step's noise are tracked as device tensors, and ``counter.step`` is the
    trainer's step (1-based: it advances as each batch reaches the device)."""
    import pointdit.train.trainer as train_mod

    counter = HostReadCounter()
    orig = train_mod.to_device, train_mod.draw_time_and_noise, train_mod.build_model_from_config

    def to_device(batch, device):
        out = orig[0](batch, device)
        counter.step += 1
        counter.track({k: out[k] for k in ("image", "points", "valid", "sky")})
        return out

    def noise(*a, **k):
        out = orig[1](*a, **k)
        counter.track(out)
        return out

    def build_model_from_config(*a, **k):
        model = orig[2](*a, **k)
        counter.track(model)
        return model

    train_mod.to_device, train_mod.draw_time_and_noise = to_device, noise
    train_mod.build_model_from_config = build_model_from_config
    try:
        with counter:
            yield counter
    finally:
        train_mod.to_device, train_mod.draw_time_and_noise, train_mod.build_model_from_config = orig


@contextmanager
def cuda_sync_counter(step_of: Callable[[], int] = lambda: 0) -> Iterator[list[tuple[int, str]]]:
    """On CUDA: (step, message) of each synchronising call made inside the block (``set_sync_debug_mode("warn")``
    turns each into a warning; ``step_of`` says which step it fell in); nothing without CUDA."""
    found: list[tuple[int, str]] = []
    if not torch.cuda.is_available():
        yield found
        return
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        shown = warnings.showwarning

        def record(message, category, filename, lineno, file=None, line=None) -> None:
            text = str(message)
            if "synchroniz" in text.lower():
                found.append((step_of(), f"{text.splitlines()[0][:80]} at {Path(filename).name}:{lineno}"))
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = record
        torch.cuda.set_sync_debug_mode("warn")
        try:
            yield found
        finally:
            torch.cuda.set_sync_debug_mode("default")
            torch.cuda.synchronize()
