"""Physical parameters of a torque-limited unicycle and the bounds the paper derives from them.

All symbols follow Rodríguez-Seda, Tang, Spong & Stipanović, *Trajectory Tracking with Collision
Avoidance for Nonholonomic Vehicles with Acceleration Constraints and Limited Sensing*
(``shared/paper``), Section 2, Remark 2.1 and Theorem 5.1. The paper writes ``T`` both for the
torque-input bound ``lM/(2Jρ)`` and for sensing delays; here the former is ``tau_max`` and the
latter is ``delay`` (see ``NOTES-ON-THE-PAPER.md`` §3).

A :class:`VehicleParams` holds one vehicle (float fields) or, through :meth:`VehicleParams.stack`,
a batch of vehicles (array fields of shape ``(N,)``). Every derived bound is a property computed
with numpy, so the same code serves both.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

__all__ = ["VehicleParams", "PRESETS", "preset"]

_FIELDS = ("m", "l", "rho", "J", "M", "k", "d")
_UNITS = {"m": "kg", "l": "m", "rho": "m", "J": "kg m^2", "M": "N m", "k": "1/s", "d": "m"}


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

    Raises:
        ValueError: a value that is not finite and positive, or ``k <= sqrt(tau_max)`` (then
            mu_bar <= 0 and no admissible input exists, Remark 2.1).
    """

    m: float
    l: float
    rho: float
    J: float
    M: float
    k: float
    d: float = 0.33

    def __post_init__(self) -> None:
        for name in _FIELDS:
            value = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(value)) or np.any(value <= 0.0):
                raise ValueError(
                    f"VehicleParams.{name} must be finite and > 0 [{_UNITS[name]}], "
                    f"got {getattr(self, name)!r}"
                )
        k_min = np.sqrt(self.tau_max)
        if np.any(np.asarray(self.k) <= k_min):
            raise ValueError(
                f"VehicleParams.k must exceed sqrt(tau_max) = {np.max(k_min):.6g} 1/s so that "
                f"mu_bar = F(1 - tau_max/k^2) > 0 (Remark 2.1), got k = {self.k!r}"
            )

    # --- derived bounds (Section 2, Remark 2.1, Theorem 5.1) -------------------------------
    @property
    def F(self):
        """Bound on the control force input, |f| <= F = M/(2mρ) (Lemma 2.1) [m/s^2]."""
        return self.M / (2.0 * self.m * self.rho)

    @property
    def tau_max(self):
        """Bound on the control torque input, |τ| <= lM/(2Jρ) (the paper's T) [1/s^2]."""
        return self.l * self.M / (2.0 * self.J * self.rho)

    @property
    def L(self):
        """Offset of the front point z from the centroid, L = F/tau_max (Remark 2.1) [m]."""
        return self.F / self.tau_max

    @property
    def mu_bar(self):
        """Bound on the linearised input, ‖u‖ <= mu_bar = F(1 - tau_max/k^2) (Remark 2.1) [m/s^2].

        The misprint ``F(1 - Tk^2)`` of Theorem 5.1 is read as ``F(1 - T/k^2)`` (notes §3).
        """
        return self.F * (1.0 - self.tau_max / self.k**2)

    @property
    def eta(self):
        """Bound on the front-point speed, ‖ż‖ <= eta = mu_bar/k (Lemma 2.2) [m/s]."""
        return self.mu_bar / self.k

    @property
    def v_max(self):
        """Bound on the linear (centroid) speed, |v| <= F/k (Lemma 2.1) [m/s]."""
        return self.F / self.k

    @property
    def omega_max(self):
        """Bound on the angular speed, |ω| <= tau_max/k (Lemma 2.1) [rad/s]."""
        return self.tau_max / self.k

    @property
    def centroid_speed_bound(self):
        """Bound on ‖ż^c‖ = |v| for a vehicle driven by the bounded law [m/s].

        ‖ż‖² = v² + L²ω² gives |v| <= ‖ż‖ <= eta (Lemma 2.2), and Lemma 2.1 gives |v| <= F/k;
        so |v| <= min(eta, F/k) = eta. The paper sizes Δ with larger, more conservative speeds
        (F/k in Example 2, 0.255 m/s in Experiment 1); scenarios state which they use.
        """
        return np.minimum(self.eta, self.v_max)

    @property
    def r_star(self):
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
        return cls(**{name: np.array([float(getattr(v, name)) for v in vehicles])
                      for name in _FIELDS})

    def __getitem__(self, index) -> VehicleParams:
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
