"""What every store shares, whichever backend serves it: the error type and the rule for keys.

A key is a relative, ``/``-separated path inside a store's root; one that would leave the root (``..``, an
absolute path, a backslash, a drive letter, a URL) is refused here, once, for every caller and backend. Kept
apart from ``datakit.store.core`` so that a backend (``datakit.store.s3``) can use it without importing the module
that picks backends (which imports the backends in turn).
"""

from __future__ import annotations

import os
import posixpath


class StoreError(OSError):
    """A storage operation failed; the message names the store and the key."""


def is_url(path: str | os.PathLike) -> bool:
    return "://" in str(path)


def check_key(key: str) -> str:
    """Return ``key`` normalised, or raise if it would escape the store's root."""
    if not isinstance(key, str) or not key:
        raise ValueError(f"empty or non-string key {key!r}")
    if "\\" in key or key.startswith("/") or "://" in key or (len(key) > 1 and key[1] == ":"):
        raise ValueError(f"key {key!r} is not a relative path inside the store")
    norm = posixpath.normpath(key)
    if norm == ".." or norm.startswith("../") or norm == ".":
        raise ValueError(f"key {key!r} escapes the store's root")
    return norm
