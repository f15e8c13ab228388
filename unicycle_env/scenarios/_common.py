"""What the built-in generators share: the vehicle, the option check, the feasible angular rate
of a circle and the constants their ``sample()`` and ``bounds()`` both read.

Each constant is written here once; a generator's ``sample()`` and ``bounds()`` read the same
name (or the same method of the generator), so the observation bounds cannot drift from what
is sampled.
"""

from __future__ import annotations

import math

from ..params import PRESETS, VehicleParams

__all__ = ["OPTION_MAX", "feasible_omega", "TRACKING_G", "TRACKING_KAPPA", "SPEED_FRACTION",
           "DETECTION_RADIUS", "ARENA_MARGIN"]

_IROBOT = PRESETS["irobot-create"]
"""The vehicle of every built-in generator: the paper's iRobot Create (Table 2)."""

OPTION_MAX = 1e6
"""Largest value of any generator option in its unit (m, s, 1/s², …) unless it has a tighter
bound: far beyond any sensible scene, and it keeps every derived quantity finite."""

TRACKING_G = 0.7
"""Tracking bound G [m/s^2] of the tracking vehicles (``circle``'s default, ``clutter``,
``intruder``)."""

TRACKING_KAPPA = 3.0
"""Gain κ of (23) [1/s^2] of the tracking vehicles (``circle``'s default, ``clutter``,
``intruder``)."""

SPEED_FRACTION = 0.8
"""Share [-] of Theorem 3.1's budget ``mu_bar − G`` a circle reference uses (``circle``'s
default, ``clutter``, ``intruder``)."""

DETECTION_RADIUS = 0.75
"""Detection radius R [m] of the shielding vehicles (``crossing``'s default, ``clutter``,
``intruder``)."""

ARENA_MARGIN = 1.5
"""Arena half-width beyond the scene's largest circle [m] (``circle``, ``crossing``,
``clutter``)."""


def _positive(name, value, *, integer=False, minimum=None, maximum=None, limit_name=None):
    """``ValueError`` naming ``name`` unless ``value`` is a finite number (an integer with
    ``integer``) > 0, or >= ``minimum``, and <= ``maximum`` (default :data:`OPTION_MAX`)."""
    if maximum is None:
        maximum, limit_name = OPTION_MAX, "OPTION_MAX"
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and (isinstance(value, int) or math.isfinite(value)))
    if integer:
        ok = ok and int(value) == value
    lo = 0 if minimum is None else minimum
    if (not ok or value < lo or (minimum is None and value <= 0)
            or (maximum is not None and value > maximum)):
        kind = "an integer" if integer else "a number"
        bound = f">= {minimum}" if minimum is not None else "> 0"
        if maximum is not None:
            bound += f" and <= {maximum} ({limit_name})"
        raise ValueError(f"{name} must be {kind} {bound}, got {value!r}")


def feasible_omega(radius: float, p: VehicleParams, G: float, fraction: float) -> float:
    """Angular rate [rad/s] whose circle uses ``fraction`` of Theorem 3.1's budget mu_bar − G."""
    budget = fraction * (float(p.mu_bar) - G)
    k = float(p.k)
    # radius·ω·sqrt(ω² + k²) = budget, solved for ω² (a quadratic in ω²).
    a = (budget / radius) ** 2
    w2 = 0.5 * (-k**2 + math.sqrt(k**4 + 4 * a))
    return math.sqrt(w2)
