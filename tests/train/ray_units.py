"""Module-level unit functions for the Ray tests (a worker imports them by name)."""

from __future__ import annotations

import os
from pathlib import Path


def square(x: int) -> int:
    return x * x


def die_once(x: int, marker: str) -> int:
    """Kill the worker process on the first call for ``x`` (a worker crash, not an exception);
    the retry finds the marker and returns."""
    path = Path(marker) / f"{x}.died"
    if not path.exists():
        path.write_text(str(os.getpid()))
        os._exit(1)
    return x * x
