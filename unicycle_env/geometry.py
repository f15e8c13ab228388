"""Near pairs of many points on a uniform grid (cell lists), in O(n + pairs) numpy work.

What the scenarios use to check and sample thousands of bodies (no two overlapping, starts
and goals apart) without an all-pairs loop; the world's own neighbour search is its search
stage (:mod:`unicycle_env.world.stages`, :mod:`unicycle_env.world.kernels`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["close_pairs"]

_OFFSETS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)


def close_pairs(points: ArrayLike, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``i < j`` of ``points`` ``(n, 2)`` [m] closer than ``reach`` [m] (strictly),
    as two index arrays in increasing ``(i, j)`` order: cells of side ``reach`` hold the
    points, and each point meets those of its 3 × 3 cells only.

    Raises:
        ValueError: non-finite points, or a ``reach`` that is not a finite number > 0.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if not (np.isfinite(reach) and reach > 0):
        raise ValueError(f"reach must be a finite number > 0 [m], got {reach!r}")
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite")
    n = len(pts)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cell = np.floor((pts - pts.min(axis=0)) / reach).astype(np.int64)
    ny = int(cell[:, 1].max()) + 3  # (a margin: the offsets never wrap a row)
    key = (cell[:, 0] + 1) * ny + cell[:, 1] + 1
    order = np.argsort(key, kind="stable")
    skey = key[order]
    nbr = key[:, None] + (_OFFSETS[:, 0] * ny + _OFFSETS[:, 1])[None, :]   # (n, 9)
    start = np.searchsorted(skey, nbr, side="left")
    count = (np.searchsorted(skey, nbr, side="right") - start).ravel()
    rows = np.repeat(np.repeat(np.arange(n), 9), count)
    first = np.repeat(start.ravel(), count)
    j = order[first + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)]
    keep = rows < j
    i, j = rows[keep], j[keep]
    d = pts[i] - pts[j]
    close = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) < reach
    i, j = i[close], j[close]
    o = np.lexsort((j, i))
    return i[o], j[o]
