"""Confidence intervals over episodes: Wilson for rates, a seeded bootstrap for means."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["KINDS", "wilson", "bootstrap_mean", "summarise"]

Z95 = 1.959963984540054

KINDS = ("rate", "mean", "min", "max")
"""The aggregation kinds of :func:`summarise` (a metric's ``kind``,
:mod:`unicycle_env.train.metrics`)."""


def wilson(successes: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of a rate."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + Z95**2 / n
    centre = (p + Z95**2 / (2 * n)) / denom
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / denom
    # The ends are exactly 0 (1) when no (every) episode counts; rounding would leave ~1e-17.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def bootstrap_mean(values: Iterable[float], resamples: int = 2000,
                   seed: int = 0) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean (seeded, so reproducible)."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if v.size == 0:
        return (float("nan"), float("nan"))
    if v.size == 1:
        return (float(v[0]), float(v[0]))
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, (resamples, v.size))].mean(axis=1)
    return (float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975)))


def summarise(values: ArrayLike, kind: str) -> dict:
    """``{"value", "ci95", "n"}`` over episodes: a rate (``kind="rate"``, Wilson) or a mean
    (``"mean"``, bootstrap); ``"min"`` is the mean of per-episode minima with its bootstrap
    interval, plus ``"worst"``, the smallest of them; ``"max"`` the same of maxima, ``"worst"``
    the largest. NaN values are left out of means (``n`` counts the finite ones)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    v = np.asarray(values, dtype=float)
    n = int(v.size)
    if kind == "rate":
        k = int(np.sum(v))
        return {"value": k / n if n else float("nan"), "ci95": list(wilson(k, n)), "n": n}
    finite = v[np.isfinite(v)]
    out = {"value": float(finite.mean()) if finite.size else float("nan"),
           "ci95": list(bootstrap_mean(finite)), "n": int(finite.size)}
    if kind in ("min", "max"):
        worst = np.min if kind == "min" else np.max
        out["worst"] = float(worst(finite)) if finite.size else float("nan")
    return out
