"""Action maps between the declared action box ``[-1, 1]²`` and the paper's inputs.

* ``"acceleration"``: the square is mapped onto the disc ``‖u‖ <= mu_bar`` of the linearised
  input u of (6) by the radial map ``u = mu_bar · a ‖a‖_∞ / ‖a‖₂`` (a bijection of the square
  onto the disc that keeps directions; the rim of the square goes to the rim of the disc).
* ``"wheel_torque"``: ``[tau_L, tau_R] = a · M``.

Actions outside the box are clipped to it (the only clipping the package does); NaN or
infinite actions are rejected with ``ValueError``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ACTION_TYPES", "square_to_disc", "disc_to_square", "acceleration_action",
           "check_action"]

ACTION_TYPES = ("acceleration", "wheel_torque")


def square_to_disc(a: np.ndarray) -> np.ndarray:
    """Radial map of the unit square onto the unit disc, ``a ‖a‖_∞/‖a‖₂`` (0 at 0)."""
    a = np.asarray(a, dtype=float)
    n2 = np.linalg.norm(a, axis=-1, keepdims=True)
    ninf = np.max(np.abs(a), axis=-1, keepdims=True)
    return np.where(n2 > 0, a * (ninf / np.where(n2 > 0, n2, 1.0)), 0.0)


def disc_to_square(u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`square_to_disc`: the unit disc onto the unit square."""
    u = np.asarray(u, dtype=float)
    n2 = np.linalg.norm(u, axis=-1, keepdims=True)
    ninf = np.max(np.abs(u), axis=-1, keepdims=True)
    return np.where(ninf > 0, u * (n2 / np.where(ninf > 0, ninf, 1.0)), 0.0)


def acceleration_action(u: np.ndarray, mu_bar) -> np.ndarray:
    """The ``"acceleration"`` action in ``[-1, 1]²`` that asks for the input u [m/s^2].

    u is first projected onto ‖u‖ <= mu_bar (direction kept), then mapped by
    :func:`disc_to_square`; the final clip only removes rounding.
    """
    from safety.avoidance import clip_to_disc

    mu = np.asarray(mu_bar, dtype=float)[..., None]
    return np.clip(disc_to_square(clip_to_disc(u, mu[..., 0]) / mu), -1.0, 1.0)


def check_action(action, shape: tuple[int, ...], name: str = "action") -> np.ndarray:
    """Validate and clip an action to ``[-1, 1]``; ``ValueError`` on a wrong shape, a dtype
    that is not real numbers (strings, booleans, complex, objects) or NaN/inf."""
    raw = np.asarray(action)
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be real numbers (int or float) with shape {shape}, got "
                         f"dtype {raw.dtype} ({action!r})")
    arr = raw.astype(float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf), got {arr.tolist()}")
    return np.clip(arr, -1.0, 1.0)
