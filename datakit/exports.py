"""Lazy package faces: a package names what the rest may use, and nothing is imported until it is used.

Every layer package (``datakit.store``, ``datakit.load``, ``pointdit.train``, ...) and the ``datakit`` face
itself declare ``public name -> (module, attribute)`` and get their module ``__getattr__`` / ``__dir__`` from
here, so that importing one small module of a layer (``datakit.store.keys``) costs no more than that module,
and a DataLoader worker forked early has imported nothing it does not need.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any


def lazy_exports(
    package: str, exports: dict[str, tuple[str, str]]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: each name resolves once, on first use, from its module."""

    def __getattr__(name: str) -> Any:
        try:
            module, attr = exports[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(importlib.import_module(module), attr)
        setattr(sys.modules[package], name, value)  # resolved once
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
