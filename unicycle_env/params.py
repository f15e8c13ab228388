"""Physical parameters of a torque-limited unicycle and the bounds the paper derives from them.

All symbols follow Rodríguez-Seda, Tang, Spong & Stipanović, *Trajectory Tracking with Collision
Avoidance for Nonholonomic Vehicles with Acceleration Constraints and Limited Sensing*
Section 2, Remark 2.1 and Theorem 5.1. The paper writes ``T`` both for the torque-input bound
``lM/(2Jρ)`` and for sensing delays; here the former is ``tau_max`` and the latter is ``delay``
(the errata page of the docs, ``docs/errata.md``).

A :class:`VehicleParams` holds one vehicle (float fields) or, through :meth:`VehicleParams.stack`,
a batch of vehicles (array fields of shape ``(N,)``). Every derived bound is a property computed
with numpy, so the same code serves both.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["VehicleParams", "PRESETS", "preset", "PARAM_RANGE"]

_FIELDS = ("m", "l", "rho", "J", "M", "k", "d")
_UNITS = {"m": "kg", "l": "m", "rho": "m", "J": "kg m^2", "M": "N m", "k": "1/s", "d": "m"}

PARAM_RANGE = (1e-6, 1e6)
"""Allowed range ``[low, high]`` of every field of :class:`VehicleParams`, in the field's SI
unit. Far wider than any real vehicle (the paper's are 0.03 m to 8 1/s), and narrow enough that
every derived bound (F, tau_max, L, mu_bar, eta and the design's products of them) stays finite
and non-zero in double precision (beyond it, ``unicycle design --m 1e300`` divided by zero)."""


def _describe(value: object) -> str:
    """A one-line description of a rejected value (arrays by dtype and shape)."""
    if isinstance(value, np.ndarray) and value.ndim > 0:
        return f"an array of dtype {value.dtype} and shape {value.shape}"
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _first(value: Any, bad: Any) -> str:
    """The value, or for arrays the first entry where ``bad`` holds, as one line."""
    if np.ndim(value) == 0:
        return repr(value)
    i = int(np.flatnonzero(np.ravel(bad))[0]) if np.any(bad) else 0
    return f"{float(np.ravel(value)[i])!r} (entry {i})"


@dataclasses.dataclass(frozen=True, eq=False)
class VehicleParams:
    """Physical parameters of a differential-drive vehicle, dynamics (1).

    Attributes:
        m: mass [kg].
        l: distance between the two wheels [m].
        rho: wheel radius [m].
        J: moment of inertia about the vertical axis [kg m^2].
        M: wheel torque bound, |τ_L|, |τ_R| <= M [N m].
        k: damping gain of the pre-compensation (2) [1/s]; must exceed sqrt(tau_max).
        d: body diameter (the largest dimension of the vehicle) [m]; not part of the paper's
            dynamics, used for physical contact and for the antitarget radius r* = d + L.
            Defaults to the paper's 0.33 m (iRobot Create).

    Every field is a real number (``int``, ``float`` or a numpy integer/float scalar; not a
    ``bool`` or a ``str``) in :data:`PARAM_RANGE`, or — for a stack of vehicles — a 1-D numpy
    array of them, all fields of one stack having the same shape.

    Raises:
        TypeError: a field of another type (naming the field and what is allowed).
        ValueError: a value that is not finite, not in :data:`PARAM_RANGE` (in particular
            <= 0), arrays that are not 1-D or of different shapes, or ``k <= sqrt(tau_max)``
            (then mu_bar <= 0 and no admissible input exists, Remark 2.1).
    """

    m: float | np.ndarray
    l: float | np.ndarray
    rho: float | np.ndarray
    J: float | np.ndarray
    M: float | np.ndarray
    k: float | np.ndarray
    d: float | np.ndarray = 0.33

    def __post_init__(self) -> None:
        lo, hi = PARAM_RANGE
        shapes = {}
        for name in _FIELDS:
            raw = getattr(self, name)
            is_array = isinstance(raw, np.ndarray)
            if (is_array and raw.dtype.kind not in "iuf") or (not is_array and (
                    isinstance(raw, bool) or not isinstance(raw, numbers.Real))):
                raise TypeError(
                    f"VehicleParams.{name} must be a real number (int or float, not bool or "
                    f"str) or a 1-D numpy array of them [{_UNITS[name]}], got {_describe(raw)}")
            if is_array and raw.ndim > 1:
                raise ValueError(f"VehicleParams.{name} must be a number or a 1-D array, got an "
                                 f"array of shape {raw.shape}")
            value = np.asarray(raw, dtype=float)
            bad = ~np.isfinite(value) | (value < lo) | (value > hi)
            if np.any(bad):
                raise ValueError(
                    f"VehicleParams.{name} must be finite and in [{lo:g}, {hi:g}] "
                    f"[{_UNITS[name]}] (PARAM_RANGE), got {_first(raw, bad)}")
            shapes[name] = value.shape
        if len(set(shapes.values())) > 1:
            raise ValueError("VehicleParams fields must all be numbers or all 1-D arrays of one "
                             f"shape (a stack), got shapes {shapes}")
        k_min = np.sqrt(self.tau_max)
        low_k = np.asarray(self.k) <= k_min
        if np.any(low_k):
            raise ValueError(
                f"VehicleParams.k must exceed sqrt(tau_max) = {np.max(k_min):.6g} 1/s so that "
                f"mu_bar = F(1 - tau_max/k^2) > 0 (Remark 2.1), got k = {_first(self.k, low_k)}"
            )

    # --- derived bounds (Section 2, Remark 2.1, Theorem 5.1) -------------------------------
    @property
    def F(self) -> float | np.ndarray:
        """Bound on the control force input, |f| <= F = M/(2mρ) (Lemma 2.1) [m/s^2]."""
        return self.M / (2.0 * self.m * self.rho)

    @property
    def tau_max(self) -> float | np.ndarray:
        """Bound on the control torque input, |τ| <= lM/(2Jρ) (the paper's T) [1/s^2]."""
        return self.l * self.M / (2.0 * self.J * self.rho)

    @property
    def L(self) -> float | np.ndarray:
        """Offset of the front point z from the centroid, L = F/tau_max (Remark 2.1) [m]."""
        return self.F / self.tau_max

    @property
    def mu_bar(self) -> float | np.ndarray:
        """Bound on the linearised input, ‖u‖ <= mu_bar = F(1 - tau_max/k^2) (Remark 2.1) [m/s^2].

        The misprint ``F(1 - Tk^2)`` of Theorem 5.1 is read as ``F(1 - T/k^2)`` (notes §3).
        """
        return self.F * (1.0 - self.tau_max / self.k**2)

    @property
    def eta(self) -> float | np.ndarray:
        """Bound on the front-point speed, ‖ż‖ <= eta = mu_bar/k (Lemma 2.2) [m/s]."""
        return self.mu_bar / self.k

    @property
    def v_max(self) -> float | np.ndarray:
        """Bound on the linear (centroid) speed, |v| <= F/k (Lemma 2.1) [m/s]."""
        return self.F / self.k

    @property
    def omega_max(self) -> float | np.ndarray:
        """Bound on the angular speed, |ω| <= tau_max/k (Lemma 2.1) [rad/s]."""
        return self.tau_max / self.k

    @property
    def centroid_speed_bound(self) -> float | np.ndarray:
        """Bound on ‖ż^c‖ = |v| for a vehicle driven by the bounded law [m/s].

        ‖ż‖² = v² + L²ω² gives |v| <= ‖ż‖ <= eta (Lemma 2.2), and Lemma 2.1 gives |v| <= F/k;
        so |v| <= min(eta, F/k) = eta. The paper sizes Δ with larger, more conservative speeds
        (F/k in Example 2, 0.255 m/s in Experiment 1); scenarios state which they use.
        """
        return np.minimum(self.eta, self.v_max)

    @property
    def r_star(self) -> float | np.ndarray:
        """Antitarget radius against an equal body, r* = d + L (Example 1) [m].

        Example 1 prints ``r* = d + L = 0.443`` m with d = 0.33 m and L = 0.123 m, whose sum is
        0.453 m; Example 2's 0.407 = 0.33 + 0.077 is consistent. The paper scenarios keep the
        printed 0.443 m (so their bodies may come within 0.32 m < d centre to centre).
        """
        return self.d + self.L

    def derived(self) -> dict[str, float]:
        """The derived bounds as a plain dict (units as in the properties)."""
        return {
            "F": float(self.F),
            "tau_max": float(self.tau_max),
            "L": float(self.L),
            "mu_bar": float(self.mu_bar),
            "eta": float(self.eta),
            "v_max": float(self.v_max),
            "omega_max": float(self.omega_max),
        }

    def as_dict(self) -> dict[str, float]:
        """The raw physical parameters as a plain dict."""
        return {name: float(getattr(self, name)) for name in _FIELDS}

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Shape of the parameter arrays: ``()`` for one vehicle, ``(N,)`` for a stack."""
        return np.shape(self.m)

    @classmethod
    def stack(cls, vehicles: Sequence[VehicleParams]) -> VehicleParams:
        """Stack single vehicles into one batch whose fields are arrays of shape ``(N,)``."""
        if len(vehicles) == 0:
            raise ValueError("VehicleParams.stack needs at least one vehicle, got none")
        for i, v in enumerate(vehicles):
            if not isinstance(v, VehicleParams) or v.batch_shape != ():
                raise TypeError(f"VehicleParams.stack needs single VehicleParams, got "
                                f"{_describe(v)} at index {i}")
        return cls(**{name: np.array([float(getattr(v, name)) for v in vehicles])
                      for name in _FIELDS})

    def __getitem__(self, index: int | slice | Sequence[int] | np.ndarray) -> VehicleParams:
        """Select vehicles of a stacked batch (numpy indexing)."""
        return type(self)(**{name: np.asarray(getattr(self, name))[index] for name in _FIELDS})


PRESETS: dict[str, VehicleParams] = {
    # Table 1, Example 1 and Table 2 (Experiments 1-3): iRobot Create, M = 1/3 N m.
    "paper-example1": VehicleParams(m=2.5, l=0.26, rho=0.032, J=0.08, M=1.0 / 3.0, k=8.23),
    "irobot-create": VehicleParams(m=2.5, l=0.26, rho=0.032, J=0.08, M=1.0 / 3.0, k=8.23),
    # Table 1, Example 2: lighter inertia and weaker motors.
    "paper-example2": VehicleParams(m=2.5, l=0.26, rho=0.032, J=0.05, M=0.2, k=8.06),
}
"""Vehicles of Table 1 and Table 2 of the paper. Table 2's experiments use the iRobot Create."""


def preset(name: str) -> VehicleParams:
    """Return a preset vehicle by name; raises ``ValueError`` listing the known names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(
            f"unknown vehicle preset {name!r}; allowed: {', '.join(sorted(PRESETS))}"
        ) from None
