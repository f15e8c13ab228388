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
    with np.errstate(over="ignore", invalid="ignore"):
        scaled = np.floor(pts / reach)
    far = ~(np.abs(scaled) < 2.0**50).all(axis=1)  # cells beyond int64's exact range
    ii, jj = [], []
    if far.any():  # each far point against every point (there are few, if any)
        for a in np.flatnonzero(far):
            others = np.arange(n) != a
            with np.errstate(over="ignore", invalid="ignore"):
                d = np.hypot(*(pts[others] - pts[a]).T)
            b = np.arange(n)[others][d < reach]
            ii.append(np.minimum(a, b))
            jj.append(np.maximum(a, b))
    near = np.flatnonzero(~far)
    if len(near) > 1:
        cell = (scaled[near] - scaled[near].min(axis=0)).astype(np.int64)
        ny = int(cell[:, 1].max()) + 3  # (a margin: the offsets never wrap a row)
        key = (cell[:, 0] + 1) * ny + cell[:, 1] + 1
        order = np.argsort(key, kind="stable")
        skey = key[order]
        nbr = key[:, None] + (_OFFSETS[:, 0] * ny + _OFFSETS[:, 1])[None, :]   # (m, 9)
        start = np.searchsorted(skey, nbr, side="left")
        count = (np.searchsorted(skey, nbr, side="right") - start).ravel()
        rows = np.repeat(np.repeat(np.arange(len(near)), 9), count)
        first = np.repeat(start.ravel(), count)
        j = order[first + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)]
        keep = rows < j
        i, j = near[rows[keep]], near[j[keep]]
        d = pts[i] - pts[j]
        close = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) < reach
        ii.append(i[close])
        jj.append(j[close])
    if not ii:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i, j = np.concatenate(ii), np.concatenate(jj)
    pairs = np.unique(np.stack([i, j], axis=1), axis=0)  # (a far point's pairs twice at most)
    return pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
