"""The self-checking JSON of run folders: what ``unicycle`` writes and the agents read.

Every JSON file of the package carries ``"schema_version"`` and ``"sha256"``, the hash of a
canonical JSON of its other content; :func:`read_json` refuses a file whose content no longer
matches (edited by hand or damaged). :mod:`unicycle_env.train.io` writes them (atomically);
:func:`unicycle_env.agents.learned.load_policy` reads a trained run's ``run.json`` and
``normalization.json``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

__all__ = ["SCHEMA_VERSION", "content_hash", "read_json"]

SCHEMA_VERSION = 3
"""Version of every JSON file the package writes (the ``"schema_version"`` key). 2: every file
carries ``"sha256"``; run outputs and checkpoints record ``"command"`` and ``"args"``. 3: the
metrics come from the registry of :mod:`unicycle_env.train.metrics`: rows and summaries hold every
registered metric (``return`` and ``steps`` summarised too), and the summaries of eval,
compare and certify record their ``"metric_definitions"`` (name, key, kind, unit, label,
...)."""

def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def _plain(obj):
    """``obj`` as JSON gives it back (tuples become lists, keys strings)."""
    return json.loads(json.dumps(obj))


def content_hash(obj: dict) -> str:
    """sha256 of the canonical JSON of ``obj`` without its ``"sha256"`` key."""
    body = {k: v for k, v in _plain(obj).items() if k != "sha256"}
    return hashlib.sha256(_canonical(body).encode("ascii")).hexdigest()


def read_json(path: Path, what: str, required: tuple[str, ...] = ()) -> dict:
    """A JSON file of ours: ``ValueError`` if missing, corrupted, of another schema version,
    edited since it was written (its ``"sha256"`` does not match) or lacking ``required``
    keys."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} not found ({what})")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({what}): {exc}") from None
    except OSError as exc:
        raise ValueError(f"{path} cannot be read ({what}): {exc.strerror or exc}") from None
    if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
        found = data.get("schema_version") if isinstance(data, dict) else None
        raise ValueError(f"{path} has schema version {found!r}, expected {SCHEMA_VERSION} "
                         f"({what})")
    if "sha256" not in data:
        raise ValueError(f"{path} has no sha256 content hash ({what})")
    if data["sha256"] != content_hash(data):
        raise ValueError(f"{path} does not match its sha256: it was edited or damaged after it "
                         f"was written ({what})")
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path} lacks {missing} ({what})")
    return data
