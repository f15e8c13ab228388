"""Action maps between the declared action box ``[-1, 1]²`` and the paper's inputs.

* ``"acceleration"``: the square is mapped onto the disc ``‖u‖ <= mu_bar`` of the linearised
  input u of (6) by the radial map ``u = mu_bar · a ‖a‖_∞ / ‖a‖₂`` (a bijection of the square
  onto the disc that keeps directions; the rim of the square goes to the rim of the disc).
* ``"wheel_torque"``: ``[tau_L, tau_R] = a · M``.

Actions outside the box are clipped to it (the only clipping the package does); NaN or
infinite actions are rejected with ``ValueError``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["ACTION_TYPES", "square_to_disc", "disc_to_square", "square_to_disc_terms",
           "disc_to_square_terms", "disc_scale", "clip_to_disc", "acceleration_action",
           "check_action"]

ACTION_TYPES = ("acceleration", "wheel_torque")


_TINY = np.finfo(float).tiny
_DISC_TOL = 1e-14
_SCALE_TINY = 1e-300


def disc_scale(n: float | np.ndarray, radius: float | np.ndarray) -> float | np.ndarray:
    """Factor that projects a vector of norm ``n`` onto the disc of ``radius``: exactly 1
    within a relative ``1e-14`` of the rim or inside (so the projection is idempotent)."""
    outside = 1.0 * (n > radius * (1.0 + _DISC_TOL))
    # The denominator is at least the radius: the same quotient wherever the vector is outside,
    # and never 0·inf inside (a radius above ~1e8 over the bare 1e-300 overflowed to NaN).
    return outside * (radius / np.maximum(n, np.maximum(radius, _SCALE_TINY))) + (1.0 - outside)


def clip_to_disc(u: ArrayLike, radius: float | np.ndarray) -> np.ndarray:
    """Project u onto the disc ``‖u‖ <= radius``; exactly the identity inside it.

    Vectors within a relative ``1e-14`` of the rim are left as they are, so that the projection
    is idempotent in floating point (a projected vector's norm can round to just above radius).
    """
    u = np.asarray(u, dtype=float)
    n = np.sqrt(u[..., 0] * u[..., 0] + u[..., 1] * u[..., 1])
    # (n is a numpy scalar for one vector: np.asarray makes the factor a 0-d array either way)
    return u * np.asarray(disc_scale(n, np.asarray(radius, dtype=float)))[..., None]


def square_to_disc_terms(a1: float | np.ndarray, a2: float | np.ndarray,
                         ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """:func:`square_to_disc` elementwise on the two components (the one copy)."""
    n2 = np.sqrt(a1 * a1 + a2 * a2)
    f = np.maximum(np.abs(a1), np.abs(a2)) / np.maximum(n2, _TINY)
    return a1 * f, a2 * f


def disc_to_square_terms(u1: float | np.ndarray, u2: float | np.ndarray,
                         ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """:func:`disc_to_square` elementwise on the two components (the one copy)."""
    ninf = np.maximum(np.abs(u1), np.abs(u2))
    f = np.sqrt(u1 * u1 + u2 * u2) / np.maximum(ninf, _TINY)
    return u1 * f, u2 * f


def square_to_disc(a: ArrayLike) -> np.ndarray:
    """Radial map of the unit square onto the unit disc, ``a ‖a‖_∞/‖a‖₂`` (0 at 0)."""
    a = np.asarray(a, dtype=float)
    return np.stack(square_to_disc_terms(a[..., 0], a[..., 1]), axis=-1)


def disc_to_square(u: ArrayLike) -> np.ndarray:
    """Inverse of :func:`square_to_disc`: the unit disc onto the unit square."""
    u = np.asarray(u, dtype=float)
    return np.stack(disc_to_square_terms(u[..., 0], u[..., 1]), axis=-1)


def acceleration_action(u: ArrayLike, mu_bar: float | np.ndarray) -> np.ndarray:
    """The ``"acceleration"`` action in ``[-1, 1]²`` that asks for the input u [m/s^2].

    u is first projected onto ‖u‖ <= mu_bar (direction kept), then mapped by
    :func:`disc_to_square`; the final clip only removes rounding.
    """
    mu = np.asarray(mu_bar, dtype=float)[..., None]
    return np.clip(disc_to_square(clip_to_disc(u, mu[..., 0]) / mu), -1.0, 1.0)


def check_action(action: ArrayLike, shape: tuple[int, ...], name: str = "action",
                 clip: bool = True) -> np.ndarray:
    """Validate an action and clip it to ``[-1, 1]`` (``clip=False``: unclipped, for a caller
    whose world step clips it); ``ValueError`` on a wrong shape, a dtype that is not real
    numbers (strings, booleans, complex, objects) or NaN/inf. Returns float64 when clipped
    (unclipped: the float array as given)."""
    raw = action if type(action) is np.ndarray else np.asarray(action)
    if raw.dtype.kind == "f" and raw.shape == shape:  # the common case, checked quickly
        if not (all(map(math.isfinite, raw.tolist())) if raw.ndim == 1 and raw.itemsize <= 8
                else np.isfinite(raw).all()):  # (longdouble: beyond a Python float's range)
            raise ValueError(_not_finite(name, raw))
        return np.clip(raw, -1.0, 1.0).astype(float, copy=False) if clip else raw
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be real numbers (int or float) with shape {shape}, got "
                         f"dtype {raw.dtype} ({action!r})")
    arr = raw.astype(float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(_not_finite(name, arr))
    return np.clip(arr, -1.0, 1.0) if clip else arr


def _not_finite(name: str, arr: np.ndarray) -> str:
    """The message for a non-finite action: the whole action when small, else the first bad
    row and how many there are (a batch of thousands is not printed)."""
    if arr.size <= 8:
        return f"{name} must be finite (no NaN or inf), got {arr.tolist()}"
    bad = ~np.isfinite(arr).reshape(-1, arr.shape[-1]).all(axis=-1)
    first = int(np.argmax(bad))
    return (f"{name} must be finite (no NaN or inf): {int(bad.sum())} of {bad.size} rows are "
            f"not, the first is row {first}, {arr.reshape(-1, arr.shape[-1])[first].tolist()}")
