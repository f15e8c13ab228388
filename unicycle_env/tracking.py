"""The bounded tracking law (10) and the g functions of Remark 3.1, as pure batched functions.

The math below the world: the world's law (10) for its scripted vehicles, the compiled stages
and the analytic agent (:class:`unicycle_env.agents.tracking.TrackingAgent`) all call these.

``u^o = z̈^d + k ż^d − g(z̃)`` with ``z̃ = z − z^d`` (10). Each g satisfies P1–P4 with
``‖g‖ <= G`` and ``G <= mu_bar``; Theorem 3.1 then gives ``‖u^o‖ <= mu_bar`` for a feasible
reference (:func:`unicycle_env.trajectories.feasibility`). All arrays carry any leading batch
axes and a last axis of size 2; gains broadcast against the batch axes.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["g_saturated", "g_saturated_terms", "g_rational", "g_arctan", "G_FUNCTIONS",
           "law10_terms", "tracking_law"]


_TINY = np.finfo(float).tiny


def _norm(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x, axis=-1, keepdims=True)


def g_saturated(x: ArrayLike, kappa: ArrayLike, G: ArrayLike) -> np.ndarray:
    """Remark 3.1 (a) = (23): ``κx`` for ``‖x‖ <= G/κ``, ``G x/‖x‖`` otherwise.

    Args:
        x: tracking error z̃ [m], ``(..., 2)``.
        kappa: gain κ [1/s^2] (> 0).
        G: bound [m/s^2], ``0 < G <= mu_bar``.

    Returns:
        g(x) [m/s^2], ``(..., 2)``; ``‖g‖ <= G``, linear near 0 as Theorem 3.2 needs.
    """
    x = np.asarray(x, dtype=float)
    return np.stack(g_saturated_terms(x[..., 0], x[..., 1], np.asarray(kappa, dtype=float),
                                      np.asarray(G, dtype=float)), axis=-1)


def g_saturated_terms(x1: float | np.ndarray, x2: float | np.ndarray, kappa: float | np.ndarray,
                      G: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
    """(23) elementwise on the two components of z̃ (the one copy): ``min(κ, G/‖x‖)·x``,
    written so that x = 0 never divides by zero."""
    scale = np.minimum(kappa, G / np.maximum(np.sqrt(x1 * x1 + x2 * x2), _TINY))
    return scale * x1, scale * x2


def law10_terms(zdd_d: float | np.ndarray, zd_d: float | np.ndarray, k: float | np.ndarray,
                g: float | np.ndarray) -> float | np.ndarray:
    """(10) elementwise: ``u^o = z̈^d + k ż^d − g`` [m/s^2] (the one copy)."""
    return zdd_d + k * zd_d - g


def g_rational(x: ArrayLike, G: ArrayLike, p: int = 1, scale: ArrayLike = 1.0) -> np.ndarray:
    """Remark 3.1 (b): ``G ‖y‖^(2p−2) y / (1 + ‖y‖^(2p−1))`` with ``y = scale·x``.

    The printed ``x^(2p−1)`` is read radially (``‖x‖^(2p−2) x``): the element-wise power has a
    non-symmetric Jacobian for p >= 2 and would break P4; the radial form is the gradient of a
    convex radial function, so P1–P4 hold and ``‖g‖ < G``.

    Args:
        x: tracking error [m]; G: bound [m/s^2]; p: positive integer; scale: 1/length [1/m].
    """
    if int(p) != p or p < 1:
        raise ValueError(f"p must be a positive integer, got {p!r}")
    y = np.asarray(scale, dtype=float)[..., None] * np.asarray(x, dtype=float)
    n = _norm(y)
    G = np.asarray(G, dtype=float)[..., None]
    return G * n ** (2 * p - 2) * y / (1.0 + n ** (2 * p - 1))


def g_arctan(x: ArrayLike, G: ArrayLike, scale: ArrayLike = 1.0) -> np.ndarray:
    """Remark 3.1 (c): ``(√2 G/π) [arctan(y₁), arctan(y₂)]`` with ``y = scale·x``.

    As printed, ``2Gπ⁻¹ arctan`` bounds each component by G, so ‖g‖ can reach √2·G and P2
    fails; the factor 1/√2 restores ``‖g‖ < G``.

    Args:
        x: tracking error [m]; G: bound [m/s^2]; scale: 1/length [1/m].
    """
    y = np.asarray(scale, dtype=float)[..., None] * np.asarray(x, dtype=float)
    G = np.asarray(G, dtype=float)[..., None]
    return (np.sqrt(2.0) * G / np.pi) * np.arctan(y)


G_FUNCTIONS = {"saturated": g_saturated, "rational": g_rational, "arctan": g_arctan}
"""The g functions by name: ``saturated`` = (a)/(23), ``rational`` = (b), ``arctan`` = (c)."""


def tracking_law(z: ArrayLike, z_d: ArrayLike, zd_d: ArrayLike, zdd_d: ArrayLike,
                 k: ArrayLike, G: ArrayLike, *, kappa: ArrayLike = 3.0, g: str = "saturated",
                 p: int = 1, scale: ArrayLike = 1.0) -> np.ndarray:
    """Bounded tracking law (10): ``u^o = z̈^d + k ż^d − g(z − z^d)`` [m/s^2].

    Args:
        z: front point [m], ``(..., 2)``.
        z_d, zd_d, zdd_d: reference position [m], velocity [m/s], acceleration [m/s^2].
        k: damping gain [1/s] of the vehicle.
        G: bound of g [m/s^2] (``0 < G <= mu_bar``).
        kappa: gain κ [1/s^2] of (23), used by ``g="saturated"``.
        g: ``"saturated"`` (23), ``"rational"`` (b) or ``"arctan"`` (c).
        p, scale: parameters of (b) and (c).

    Returns:
        ``(..., 2)`` nominal input u^o. ``‖u^o‖ <= mu_bar`` when the reference is feasible.
    """
    err = np.asarray(z, dtype=float) - np.asarray(z_d, dtype=float)
    if g == "saturated":
        gx = g_saturated(err, kappa, G)
    elif g == "rational":
        gx = g_rational(err, G, p, scale)
    elif g == "arctan":
        gx = g_arctan(err, G, scale)
    else:
        raise ValueError(f"g must be one of {sorted(G_FUNCTIONS)}, got {g!r}")
    k = np.asarray(k, dtype=float)[..., None]
    # an array: g(z̃) has the last axis (a cast, no conversion)
    return cast(np.ndarray, law10_terms(np.asarray(zdd_d, dtype=float),
                                        np.asarray(zd_d, dtype=float), k, gx))
