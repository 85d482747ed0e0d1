"""Hashes a run folder records: of configurations (its cache keys) and of file contents."""

from __future__ import annotations

import hashlib
import json
from typing import Any

__all__ = ["content_hash", "stable_hash"]


def stable_hash(obj: Any) -> str:
    """A short hash of a JSON-serialisable object, stable across processes and runs."""
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def content_hash(data: bytes) -> str:
    """The SHA-256 of ``data``, as 64 hexadecimal digits (what run folders record)."""
    return hashlib.sha256(data).hexdigest()
