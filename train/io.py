"""Atomic output files: write to a temporary file in the same folder, then rename."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

__all__ = ["SCHEMA_VERSION", "atomic_write_bytes", "atomic_write_text", "atomic_write_json",
           "read_json"]

SCHEMA_VERSION = 1
"""Version of every JSON file the package writes (the ``"schema_version"`` key)."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (a reader sees the old file or the new, never half)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: dict) -> Path:
    """Write a JSON object atomically, adding ``"schema_version"``."""
    payload = {"schema_version": SCHEMA_VERSION, **obj}
    return atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=False) + "\n")


def read_json(path: Path, what: str, required: tuple[str, ...] = ()) -> dict:
    """A JSON file of ours: ``ValueError`` if missing, corrupted, of another schema version or
    lacking ``required`` keys."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} not found ({what})")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({what}): {exc}") from None
    if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
        found = data.get("schema_version") if isinstance(data, dict) else None
        raise ValueError(f"{path} has schema version {found!r}, expected {SCHEMA_VERSION} "
                         f"({what})")
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path} lacks {missing} ({what})")
    return data
