"""Parameter design of the avoidance law (Section 4.3, Appendix C) and its certificate.

From a vehicle's physical parameters (:class:`~unicycle_env.params.VehicleParams`), its detection
radius R, the antitarget radius r*, the sensing error bound Δ (from a
:class:`~unicycle_env.sensing.SensingModel` and the other agent's centroid speed bound η_j^c),
and the design choices θ, ε, this module computes

* ``r_eps = r + ε``, ``r_bar = (1 + θ) r_eps`` (20), ``h = r_bar + Δ`` (17),
* ``Γ``, ``c`` and ``K_a = 4Γ(R² − r²)`` of Section 4.2,

and a :class:`Certificate` listing which hypotheses of Theorems 4.1 / 4.2 hold and by what
margin, together with Appendix C's sufficient conditions (30), (33) and the radius (34).

Reading of the theorems (notes §4): ``ω = −(η_i + η_j^c)/r_eps``, ``δ = θ r_eps/(η_i + η_j^c)``,
``k = mu_bar/η_i``; σ of (21) is ``1 + (η_j^c/η_i) e^{kδ}`` in the non-cooperative case
(Theorem 4.1) and ``1 + L_j e^{kδ}/r_eps`` in the cooperative case (Theorem 4.2), as printed.
With this reading Example 1 is certified and the other paper scenarios are not; the report says
so rather than hiding it.

Sampled data (``control_dt`` > 0). The theorems are in continuous time; the package's vehicles
are controlled at a period ``dt`` with the wheel torques held in between (zero-order hold). The
hold costs the guarantee three things, and the certificate charges the first three exactly:

1. *The held pre-compensation −k v.* Under held torques v̇ and ω̇ are constant over a period, so
   ``v_{n+1} = (1 − k dt) v_n + dt f_n`` (and likewise ω with τ). With ``|f_n| <= F`` this gives
   ``|v_{n+1}| <= |1 − k dt| F/k + dt F``, which is ``<= F/k`` exactly when ``k dt <= 1``; for
   ``1 < k dt < 2`` the bound of Lemma 2.1 is lost (``|v|`` can reach ``(2 dt − 1/k) F``) and for
   ``k dt >= 2`` the held damping is unstable. Between samples v and ω are linear in time, so the
   bound holds at every instant. Lemma 2.1 is what Theorem 5.1 (|τ| <= M) and every speed bound
   below rest on, so the certificate requires ``k·dt <= 1`` (:data:`HOLD_KDT_MAX`,
   :func:`max_control_dt`); the worlds refuse a shield beyond it.
2. *The front point's speed under the hold.* Write ``w = (v, Lω)``, the front-point velocity in
   the body frame (``ż = Rot(ψ) w``, so ``‖ż‖ = ‖w‖``). The linearisation (5) sets
   ``ẇ = Rot(ψ)ᵀu − k w − ω J w`` (J the rotation by π/2), and the hold freezes ẇ over a period:
   ``w_{n+1} = (1 − k dt) w_n − dt ω_n J w_n + dt Rot(ψ_n)ᵀ u_n``. ``J w ⟂ w`` gives
   ``‖w_{n+1}‖ <= ρ ‖w_n‖ + dt mu_bar`` with ``ρ = sqrt((1 − k dt)² + (Ω dt)²)`` and
   ``Ω = tau_max/k`` (|ω| under 1), so ``‖ż‖ <= η_s = dt mu_bar/(1 − ρ)`` is invariant (and
   holds between samples, where w is linear in time). It is at least ``η = mu_bar/k`` and tends
   to it as dt → 0; it is also at most ``η_z = ‖(F/k, L tau_max/k)‖`` (1 alone), so
   :func:`hold_front_speed` takes the smaller. Example 1 at ``k dt = 1``: η_s = 0.253 m/s where
   η = 0.190 m/s (a greedy attacker reaches 0.228 m/s there, a test): the continuous-time η of
   Lemma 2.2 is not a bound under the hold, and the sampled inequality below uses η_s.
3. *The law acts on inputs one period old.* During ``[t_n, t_n + dt)`` the law uses ``z_i(t_n)``
   and the estimate taken at ``t_n``, while the vehicles move on: the error between the law's
   ``ẑ_ij`` and the true ``z_ij(t)`` grows by at most ``Δ_hold = (η_z + η_j^c)·dt`` (η_z, the
   looser of the two speed bounds of item 2, keeps the designs made with it). The law's
   inner radius ``h = r̄ + Δ`` is fixed, so full repulsion is guaranteed only while the true
   distance is below ``r̄ − Δ_hold``: the hold is charged as a larger error ``Δ + Δ_hold``
   inside a smaller conflict radius ``r̄ − Δ_hold``, and ``eq21_sampled`` is (21) there, for
   the best split of that radius into ``(1 + θ')(r + ε')`` (the law depends on r, h and R only,
   so every split is a valid reading of the theorems; :func:`sampled_eq21`), with η_s as the
   speed bound of Lemma 4.1 (``ω = −(η_s + η_j^c)/r_ε``, ``δ = θ r_ε/(η_s + η_j^c)`` and
   ``σ = η_s/η + (η_j^c/η) e^{kδ}``: (19) solved for (21) without ``k = mu_bar/η_s``;
   :func:`eq21_lhs`'s ``speed``).
4. *The linearisation (6) holds only at the samples.* Between samples z̈ differs from
   ``u − kż`` by terms of order dt (the frozen damping and the rotation of the body frame); at
   the velocity level the difference is of order dt² per period. No inequality here covers it;
   ``unicycle certify`` samples the control period up to the bound and the cross-entropy
   adversary (:mod:`unicycle_env.train.adversary`) searches for action sequences and in-bound
   sensing errors that exploit it.

Units: lengths [m], speeds [m/s], θ [rad], mu_bar [m/s^2], k and ω [1/s], δ [s], Γ and c
[m^2/s^2], K_a [m^4/s^2] (the paper's tables label it 1/s^2); control_dt [s].
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.params import VehicleParams
from unicycle_env.sensing import SensingModel

from .avoidance import gamma_c

if TYPE_CHECKING:
    from unicycle_env.scenarios.base import AgentSpec, Scenario

__all__ = [
    "MODES",
    "HOLD_KDT_MAX",
    "hold_speed",
    "hold_front_speed",
    "hold_error",
    "max_control_dt",
    "check_control_period",
    "sampled_eq21",
    "Condition",
    "Certificate",
    "AvoidanceDesign",
    "theta_upper",
    "eq21_lhs",
    "eq30_rhs",
    "eq33_lhs",
    "eq34_radius",
    "design",
    "auto_design",
    "agent_designs",
    "body_antitarget",
    "scenario_designs",
]

MODES = ("noncooperative", "cooperative")

HOLD_KDT_MAX = 1.0
"""Largest ``k·control_dt`` [-] for which Lemma 2.1 holds under the held torques (module
docstring, item 1)."""


def hold_speed(vehicle: VehicleParams) -> float | np.ndarray:
    """``η_z = sqrt((F/k)² + (L·tau_max/k)²)`` [m/s]: the bound on the front-point speed
    ‖ż‖ = ‖(v, Lω)‖ that Lemma 2.1 alone gives under a zero-order hold with ``k·dt <= 1``
    (:func:`hold_front_speed` is the tighter bound the certificate uses)."""
    return np.hypot(vehicle.v_max, vehicle.L * vehicle.omega_max)


def hold_front_speed(vehicle: VehicleParams, control_dt: float | np.ndarray
                     ) -> float | np.ndarray:
    """``η_s`` [m/s]: the bound on the front-point speed ‖ż‖ under the torque hold at
    ``control_dt`` [s] with ``k·dt <= 1`` (module docstring, item 2): ``min(η_z, dt mu_bar/(1 −
    ρ))``, ``ρ = sqrt((1 − k dt)² + (tau_max dt/k)²)``; ``η = mu_bar/k`` at ``dt = 0``."""
    k, mu = np.asarray(vehicle.k, dtype=float), np.asarray(vehicle.mu_bar, dtype=float)
    dt = np.asarray(control_dt, dtype=float)
    rho = np.hypot(1.0 - k * dt, np.asarray(vehicle.omega_max, dtype=float) * dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        eta_s = np.where(rho < 1.0, dt * mu / np.where(rho < 1.0, 1.0 - rho, 1.0), np.inf)
    out = np.where(dt > 0, np.minimum(eta_s, hold_speed(vehicle)), mu / k)
    return float(out) if out.ndim == 0 else out


def hold_error(vehicle: VehicleParams, other_speed: float | np.ndarray,
               control_dt: float | np.ndarray) -> float | np.ndarray:
    """``Δ_hold = (η_z + η_j^c)·control_dt`` [m]: what the zero-order hold adds to the error of
    the law's inputs (module docstring, item 3; η_z of :func:`hold_speed`); 0 in continuous
    time."""
    return (float(hold_speed(vehicle)) + other_speed) * control_dt


def max_control_dt(vehicle: VehicleParams) -> float | np.ndarray:
    """Longest control period [s] for the guarantees: ``HOLD_KDT_MAX / k`` (module docstring)."""
    return HOLD_KDT_MAX / np.asarray(vehicle.k, dtype=float)


def check_control_period(vehicle: VehicleParams, control_dt: float, shielded: ArrayLike = True,
                         names: Sequence[object] | None = None) -> None:
    """``ValueError`` when a shielded vehicle's control period exceeds :func:`max_control_dt`.

    Args:
        vehicle: one vehicle or a stack of N; control_dt: the period [s].
        shielded: ``(N,)`` flags of the vehicles whose shield is on (default all).
        names: labels of the vehicles for the message (default ``vehicle i``).
    """
    limit = np.atleast_1d(max_control_dt(vehicle))
    on = np.broadcast_to(np.asarray(shielded, dtype=bool), limit.shape)
    bad = np.flatnonzero(on & (control_dt > limit * (1.0 + 1e-12)))
    if bad.size:
        i = int(bad[0])
        who = f"vehicle {i}" if names is None else str(names[i])
        k = float(np.atleast_1d(np.asarray(vehicle.k, dtype=float))[i % limit.size])
        raise ValueError(
            f"control_dt = {control_dt:.4g} s is beyond the shield's bound for {who}: "
            f"k·control_dt must be <= {HOLD_KDT_MAX:g} (Lemma 2.1 under the torque hold), i.e. "
            f"control_dt <= {float(limit[i]):.4g} s for k = {k:.4g} 1/s")


# --- the formulas, vectorised over arrays of candidate designs -------------------------------

def theta_upper(r_eps: ArrayLike, Delta: ArrayLike) -> np.ndarray:
    """Upper end of θ's range, ``asin(√(r_eps² − Δ²)/r_eps)`` [rad] (Lemma 4.1).

    NaN where ``Δ >= r_eps`` (the range is empty).
    """
    r_eps, Delta = np.asarray(r_eps, dtype=float), np.asarray(Delta, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.where(Delta < r_eps, np.arcsin(np.sqrt(r_eps**2 - Delta**2) / r_eps), np.nan)


def _sigma21(mode, k, delta, eta_i, eta_j, r_eps, other_L, speed):
    first = speed / eta_i  # 1 unless the speed bound differs from mu_bar/k (item 2)
    if mode == "noncooperative":
        return first + (eta_j / eta_i) * np.exp(k * delta)
    return first + other_L * np.exp(k * delta) / r_eps


def eq21_lhs(k: ArrayLike, eta_i: ArrayLike, eta_j: ArrayLike, r_eps: ArrayLike,
             Delta: ArrayLike, theta: ArrayLike, *, mode: str = "noncooperative",
             other_L: float | np.ndarray = 0.0, speed: ArrayLike | None = None,
             ) -> float | np.ndarray:
    """Left side of (21) [1/s]; the theorem needs it >= 0. Broadcasts over all arguments.

    ``eta_i = mu_bar/k`` [m/s]; ``speed`` [m/s] is the bound on ‖ż_i‖ that Lemma 4.1 uses for
    ω, δ and the initial velocity (default ``eta_i``, the paper's; under the torque hold
    :func:`hold_front_speed`, module docstring item 2), with ``σ = speed/η_i + (η_j^c/η_i)
    e^{kδ}`` (``speed/η_i + L_j e^{kδ}/r_eps`` cooperative)."""
    k, eta_i, eta_j = (np.asarray(a, dtype=float) for a in (k, eta_i, eta_j))
    speed = eta_i if speed is None else np.asarray(speed, dtype=float)
    r_eps, Delta, theta = (np.asarray(a, dtype=float) for a in (r_eps, Delta, theta))
    with np.errstate(invalid="ignore", over="ignore"):
        sq = np.sqrt(r_eps**2 - Delta**2)
        omega = -(speed + eta_j) / r_eps
        delta = theta * r_eps / (speed + eta_j)
        sigma = _sigma21(mode, k, delta, eta_i, eta_j, r_eps, other_L, speed)
        return ((k + omega * Delta / sq) * (np.exp(k * delta) - np.cos(theta))
                - (omega - k * Delta / sq) * np.sin(theta)
                - r_eps * (k**2 + omega**2) / (k * sq) * sigma)


def _alpha_sigma_c(mode, eta_i, eta_j, mu_bar, theta, R, Delta):
    alpha = eta_i * (eta_i + eta_j) / mu_bar
    if mode == "noncooperative":
        with np.errstate(over="ignore", invalid="ignore"):  # 0·inf for static, huge R: no σ
            sigma = 1.0 + (eta_j / eta_i) * np.exp(theta * (R - Delta) / alpha)
        sigma = np.where(np.asarray(eta_j) == 0, 1.0, sigma)
    else:
        sigma = np.ones_like(np.asarray(theta, dtype=float))
    return alpha, sigma


def eq34_radius(eta_i: float | np.ndarray, eta_j: float | np.ndarray, mu_bar: float | np.ndarray,
                theta: float | np.ndarray, eps: float | np.ndarray, R: float | np.ndarray,
                Delta: float | np.ndarray, r_star: float | np.ndarray, *,
                mode: str = "noncooperative") -> float | np.ndarray:
    """Avoidance radius (34) of Theorem C.1 [m]."""
    alpha, sigma = _alpha_sigma_c(mode, eta_i, eta_j, mu_bar, theta, R, Delta)
    inner = (alpha * sigma + Delta * (1.0 - np.cos(theta))) / np.sin(theta)
    return np.maximum(r_star, np.sqrt(inner**2 + Delta**2) - eps)


def eq30_rhs(eta_i: float | np.ndarray, eta_j: float | np.ndarray, mu_bar: float | np.ndarray,
             theta: float | np.ndarray, eps: float | np.ndarray, R: float | np.ndarray,
             Delta: float | np.ndarray, r_star: float | np.ndarray, *, mode: str = "noncooperative",
             ) -> float | np.ndarray:
    """Right side of (30) [m]: Theorem C.1 guarantees a design when ``R`` exceeds it."""
    r34 = eq34_radius(eta_i, eta_j, mu_bar, theta, eps, R, Delta, r_star, mode=mode)
    return Delta + (theta + 1.0) * r34


def eq33_lhs(eta_i: float | np.ndarray, eta_j: float | np.ndarray, mu_bar: float | np.ndarray,
             theta: float | np.ndarray, r_eps: float | np.ndarray, R: float | np.ndarray,
             Delta: float | np.ndarray, *, mode: str = "noncooperative") -> float | np.ndarray:
    """Left side of (33) [m], Appendix C's conservative substitute for (21) (needs >= 0)."""
    alpha, sigma = _alpha_sigma_c(mode, eta_i, eta_j, mu_bar, theta, R, Delta)
    with np.errstate(invalid="ignore"):
        return (np.sqrt(r_eps**2 - Delta**2) * np.sin(theta)
                + Delta * (np.cos(theta) - 1.0) - alpha * sigma)


# --- results ---------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Condition:
    """One checked hypothesis: whether it holds, its margin (>= 0 or > 0 when it holds), the
    paper's reference, and whether certification requires it (Appendix C's are sufficient only).
    """

    holds: bool
    margin: float
    reference: str
    required: bool = True

    def to_dict(self) -> dict:
        """The condition as a plain dict (``holds``, ``margin``, ``reference``, ``required``)."""
        return {"holds": self.holds, "margin": self.margin, "reference": self.reference,
                "required": self.required}


@dataclasses.dataclass(frozen=True)
class Certificate:
    """Which of the theorems' conditions hold for a design.

    Attributes:
        conditions: name -> :class:`Condition`.
        suggestions: parameter changes that would certify an uncertified design.
        theorem: ``"Theorem 4.1"`` (non-cooperative) or ``"Theorem 4.2"`` (cooperative).
    """

    conditions: dict
    suggestions: tuple = ()
    theorem: str = "Theorem 4.1"

    @property
    def certified(self) -> bool:
        """True when every required condition holds."""
        return all(c.holds for c in self.conditions.values() if c.required)

    @property
    def failed(self) -> list[str]:
        """Names of the required conditions that fail."""
        return [n for n, c in self.conditions.items() if c.required and not c.holds]

    def to_dict(self) -> dict:
        """The certificate as a plain dict: ``certified``, ``theorem``, every condition and the
        suggestions."""
        return {"certified": self.certified, "theorem": self.theorem,
                "conditions": {n: c.to_dict() for n, c in self.conditions.items()},
                "suggestions": list(self.suggestions)}


@dataclasses.dataclass(frozen=True)
class AvoidanceDesign:
    """A complete design of the avoidance law (16)–(17) for one shielding vehicle.

    Attributes:
        vehicle: the shielding vehicle i.
        R: detection radius R_i [m]; r_star: antitarget radius r*_ij [m]; r: avoidance radius [m].
        Delta: sensing error bound Δ_ij [m]; theta: θ_i [rad]; eps: ε [m].
        other_speed: η_j^c, bound on the other agent's centroid speed [m/s] (0: static).
        other_L: L_j of the other vehicle [m] (cooperative σ); mode: one of :data:`MODES`.
        control_dt: the control period [s] the law runs at (0: continuous time, the paper's
            setting); > 0 adds the sampled-data conditions (module docstring).
        certificate: the verdict, see :func:`certify`.
    """

    vehicle: VehicleParams
    R: float
    r_star: float
    r: float
    Delta: float
    theta: float
    eps: float
    other_speed: float = 0.0
    other_L: float = 0.0
    mode: str = "noncooperative"
    control_dt: float = 0.0
    # Every design of design()/auto_design() has one (None only while design() builds it).
    certificate: Certificate = None  # type: ignore[assignment]

    @property
    def mu_bar(self) -> float:
        """The vehicle's input bound mu_bar = F(1 − tau_max/k²) (Remark 2.1) [m/s^2]."""
        return float(self.vehicle.mu_bar)

    @property
    def eta(self) -> float:
        """The vehicle's front-point speed bound η_i = mu_bar/k (Lemma 2.2) [m/s]."""
        return float(self.vehicle.eta)

    @property
    def r_eps(self) -> float:
        """``r + ε`` [m]."""
        return self.r + self.eps

    @property
    def r_bar(self) -> float:
        """Conflict radius ``(1 + θ)(r + ε)`` (20) [m]."""
        return (1.0 + self.theta) * self.r_eps

    @property
    def h(self) -> float:
        """Inner radius of (17), ``r̄ + Δ`` [m]."""
        return self.r_bar + self.Delta

    @property
    def Gamma(self) -> float:
        """Γ of (17) [m^2/s^2] (:func:`unicycle_env.safety.avoidance.gamma_c`)."""
        return float(gamma_c(self.r, self.R, self.h, self.mu_bar)[0])

    @property
    def c(self) -> float:
        """c of (17) [m^2/s^2]: the value of V^a at s = 0 is c, its maximum."""
        return float(gamma_c(self.r, self.R, self.h, self.mu_bar)[1])

    @property
    def K_a(self) -> float:
        """``K_a = 4Γ(R² − r²)`` of (18) [m^4/s^2]."""
        return 4.0 * self.Gamma * (self.R**2 - self.r**2)

    @property
    def delta(self) -> float:
        """``δ = θ r_eps/(η_i + η_j^c)`` [s] (Lemma 4.1)."""
        return self.theta * self.r_eps / (self.eta + self.other_speed)

    @property
    def omega(self) -> float:
        """``ω = −(η_i + η_j^c)/r_eps`` [1/s] (Lemma 4.1)."""
        return -(self.eta + self.other_speed) / self.r_eps

    @property
    def Delta_hold(self) -> float:
        """``(η_z + η_j^c)·control_dt`` [m]: what the zero-order hold adds to the error of the
        law's inputs (module docstring, item 3); 0 in continuous time."""
        return float(hold_error(self.vehicle, self.other_speed, self.control_dt))

    def gains(self) -> dict[str, float]:
        """The arrays the law needs: ``r, R, h, mu_bar, K_a`` (see
        :mod:`unicycle_env.safety.avoidance`)."""
        return {"r": self.r, "R": self.R, "h": self.h, "mu_bar": self.mu_bar, "K_a": self.K_a}

    def avoidance_dict(self) -> dict[str, float]:
        """The law's radii [m], θ [rad], ε [m], Γ and c [m^2/s^2], K_a [m^4/s^2], the control
        period [s] and the hold error [m] as a plain dict."""
        return {"r": self.r, "r_eps": self.r_eps, "r_bar": self.r_bar, "h": self.h, "R": self.R,
                "Delta": self.Delta, "theta": self.theta, "eps": self.eps,
                "Gamma": self.Gamma, "c": self.c, "K_a": self.K_a,
                "control_dt": self.control_dt, "Delta_hold": self.Delta_hold}

    def to_dict(self) -> dict:
        """The design as a plain dict: the vehicle's bounds, :meth:`avoidance_dict`, the
        certificate and the assumptions (mode, r*, η_j^c, L_j, the physical parameters)."""
        return {"vehicle": self.vehicle.derived(), "avoidance": self.avoidance_dict(),
                "certificate": self.certificate.to_dict() if self.certificate else None,
                "assumptions": {"mode": self.mode, "r_star": self.r_star,
                                "other_speed": self.other_speed, "other_L": self.other_L,
                                "physical": self.vehicle.as_dict()}}


# --- building and checking a design -----------------------------------------------------------

DESIGN_INPUT_MAX = 1e6
"""Largest length [m], speed [m/s] or angle [rad] a design takes (R, r*, r, θ, ε, Δ, η_j^c,
L_j): far beyond any vehicle (the paper's R is 0.75 m), and small enough that the design's
squares and products (R², K_a = 4Γ(R² − r²), ...) stay finite (``R = 1e300`` overflowed)."""


def _check_number(name: str, value: Any, *, positive: bool = True, unit: str = "m") -> float:
    """``value`` as a float; ``ValueError`` naming ``name`` unless it is a real number (not a
    bool or a str), finite, ``> 0`` (``>= 0`` when not ``positive``) and at most
    :data:`DESIGN_INPUT_MAX`."""
    bound = "> 0" if positive else ">= 0"
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise ValueError(f"{name} must be a number [{unit}], got {value!r}")
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number [{unit}], got {value!r}") from None
    if (not math.isfinite(value) or value < 0 or (positive and value == 0)
            or value > DESIGN_INPUT_MAX):
        raise ValueError(f"{name} must be finite, {bound} and <= {DESIGN_INPUT_MAX:g} [{unit}] "
                         f"(DESIGN_INPUT_MAX), got {value!r}")
    return value


def _resolve_delta(Delta: float | None, sensing: SensingModel | None,
                   other_speed: float) -> float:
    if (Delta is None) == (sensing is None):
        raise ValueError(
            "give exactly one of Delta (the error bound, m) or sensing (a SensingModel)"
        )
    if sensing is not None:
        Delta = sensing.error_bound(other_speed)
    return _check_number("Delta", Delta, positive=False)


def design(vehicle: VehicleParams, *, R: float, r_star: float, theta: float, eps: float,
           Delta: float | None = None, sensing: SensingModel | None = None,
           other_speed: float = 0.0, other_L: float = 0.0, r: float | None = None,
           mode: str = "noncooperative", control_dt: float = 0.0,
           suggest: bool = True) -> AvoidanceDesign:
    """Build the avoidance design for given θ and ε and certify it.

    Args:
        vehicle: the shielding vehicle.
        R: detection radius [m]. r_star: antitarget radius [m].
        theta: θ [rad], in ``(0, theta_upper(r + ε, Δ))``. eps: ε [m] (> 0).
        Delta: the error bound [m], or ``sensing`` to derive it with ``other_speed``.
        other_speed: η_j^c [m/s] (0 for static obstacles). other_L: L_j [m] (cooperative).
        r: avoidance radius [m] (default ``r_star``; must be >= r_star).
        mode: ``"noncooperative"`` (Theorem 4.1) or ``"cooperative"`` (Theorem 4.2).
        control_dt: the control period [s] (0: continuous time, as the paper); > 0 adds the
            sampled-data conditions ``hold_stability``, ``theta_sampled``, ``eq21_sampled``.
        suggest: compute suggestions when the design is not certified.

    Raises:
        ValueError: invalid numbers, or a law that cannot be built: ``Δ >= r + ε`` (θ's range is
            empty) or ``h = r̄ + Δ >= R`` (Γ of (17) is undefined).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    R = _check_number("R", R)
    r_star = _check_number("r_star", r_star)
    theta = _check_number("theta", theta, unit="rad")
    eps = _check_number("eps", eps)
    other_speed = _check_number("other_speed", other_speed, positive=False, unit="m/s")
    other_L = _check_number("other_L", other_L, positive=False)
    control_dt = _check_number("control_dt", control_dt, positive=False, unit="s")
    Delta = _resolve_delta(Delta, sensing, other_speed)
    r = r_star if r is None else _check_number("r", r)
    if mode == "cooperative" and other_L == 0.0:
        raise ValueError("other_L (the other vehicle's L, m) must be > 0 in the cooperative mode")
    d = AvoidanceDesign(vehicle, R, r_star, r, Delta, theta, eps, other_speed, other_L, mode,
                        control_dt)
    if not Delta < d.r_eps:
        raise ValueError(
            f"infeasible design: Delta = {Delta:.4g} m must be < r + eps = {d.r_eps:.4g} m "
            "(Lemma 4.1); enlarge r or reduce the sensing error"
        )
    if not d.h < R:
        raise ValueError(
            f"infeasible design: h = r_bar + Delta = {d.h:.4g} m must be < R = {R:.4g} m "
            "(Gamma of (17) and (20)); enlarge R, or reduce theta, eps, r or Delta"
        )
    cert = certify(d)
    if suggest and not cert.certified:
        cert = dataclasses.replace(cert, suggestions=tuple(suggestions(d, cert)))
    return dataclasses.replace(d, certificate=cert)


def certify(d: AvoidanceDesign) -> Certificate:
    """Check the hypotheses of Theorem 4.1 (non-cooperative) or 4.2 (cooperative) for ``d``."""
    v = d.vehicle
    k, eta_i, eta_j, mu = float(v.k), d.eta, d.other_speed, d.mu_bar
    th_up = float(theta_upper(d.r_eps, d.Delta))
    cond: dict[str, Condition] = {}
    cond["r_ge_r_star"] = Condition(d.r >= d.r_star, d.r - d.r_star, "Section 4.1: r_ij >= r*_ij")
    cond["r_gt_Delta"] = Condition(d.r > d.Delta, d.r - d.Delta, "Lemma 4.1: r_ij > Delta_ij")
    cond["theta_range"] = Condition(
        0 < d.theta < th_up, min(d.theta, th_up - d.theta),
        "Lemma 4.1: 0 < theta < asin(sqrt(r_eps^2 - Delta^2)/r_eps)")
    cond["eq20"] = Condition(d.r_bar < d.R - d.Delta, d.R - d.Delta - d.r_bar,
                             "(20): r_bar = (1 + theta)(r + eps) < R - Delta")
    if d.mode == "noncooperative":
        cond["eta_i_gt_eta_j"] = Condition(eta_i > eta_j, eta_i - eta_j,
                                           "Theorem 4.1: eta_i > eta_j^c (k_i < mu_bar/eta_j^c)")
    lhs21 = float(eq21_lhs(k, eta_i, eta_j, d.r_eps, d.Delta, d.theta, mode=d.mode,
                           other_L=d.other_L))
    sig = "1 + (eta_j/eta_i) e^(k delta)" if d.mode == "noncooperative" else \
        "1 + L_j e^(k delta)/r_eps"
    cond["eq21"] = Condition(bool(lhs21 >= 0), lhs21, f"(21) with sigma = {sig}")
    lhs33 = float(eq33_lhs(eta_i, eta_j, mu, d.theta, d.r_eps, d.R, d.Delta, mode=d.mode))
    cond["eq33"] = Condition(bool(lhs33 >= 0), lhs33, "Appendix C (33): sufficient for (21)",
                             required=False)
    rhs30 = float(eq30_rhs(eta_i, eta_j, mu, d.theta, d.eps, d.R, d.Delta, d.r_star, mode=d.mode))
    cond["eq30"] = Condition(bool(d.R > rhs30), d.R - rhs30,
                             "Theorem C.1 (30): R > Delta + (1 + theta) r(34)",
                             required=False)
    if d.control_dt > 0:
        cond.update(_sampled_conditions(d))
    theorem = "Theorem 4.1" if d.mode == "noncooperative" else "Theorem 4.2"
    return Certificate(cond, (), theorem)


_N_SPLIT = 24


def sampled_eq21(vehicle: VehicleParams, r: ArrayLike, r_bar: ArrayLike, Delta: ArrayLike,
                 other_speed: float, control_dt: float, *, mode: str = "noncooperative",
                 other_L: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sampled-data (21) [1/s] of the law with avoidance radius ``r`` and inner radius
    ``h = r_bar + Δ``, at ``control_dt`` [s] (module docstring, items 2 and 3).

    The held law is at full strength while the true distance is below ``r̄_sd = r̄ − Δ_hold``
    with errors up to ``Δ_sd = Δ + Δ_hold``, at the hold's speed bound η_s
    (:func:`hold_front_speed`). The law depends on (r, h, R) only, so any split
    ``r̄_sd = (1 + θ')(r + ε')`` with ε' > 0 is a valid reading of Theorems 4.1/4.2: this returns
    ``(lhs, r_eps', theta')`` for the split that maximises the left side of (21) (searched on
    :data:`_N_SPLIT` values of ``r_eps'`` in ``(r, r̄_sd)``, with θ' inside its range), ``-inf``
    where no split exists. Broadcasts over r, r_bar, Delta.
    """
    k, eta_i = float(vehicle.k), float(vehicle.eta)
    hold = hold_error(vehicle, other_speed, control_dt)
    r, r_bar, Delta = (np.asarray(a, dtype=float)[..., None] for a in (r, r_bar, Delta))
    r_bar_sd, Delta_sd = r_bar - hold, Delta + hold
    frac = (np.arange(1, _N_SPLIT + 1) / (_N_SPLIT + 1))
    r_eps = r + frac * (r_bar_sd - r)
    with np.errstate(invalid="ignore", divide="ignore"):
        theta = r_bar_sd / r_eps - 1.0
        up = theta_upper(r_eps, Delta_sd)
        ok = (r_bar_sd > r) & (theta > 0) & (theta < np.where(np.isfinite(up), up, -np.inf))
        lhs = np.where(ok, eq21_lhs(k, eta_i, other_speed, r_eps, Delta_sd,
                                    np.where(ok, theta, 0.1), mode=mode, other_L=other_L,
                                    speed=hold_front_speed(vehicle, control_dt)),
                       -np.inf)
    lhs = np.where(np.isfinite(lhs), lhs, -np.inf)
    best = np.argmax(lhs, axis=-1)[..., None]
    return (np.take_along_axis(lhs, best, -1)[..., 0],
            np.take_along_axis(np.broadcast_to(r_eps, lhs.shape), best, -1)[..., 0],
            np.take_along_axis(np.broadcast_to(theta, lhs.shape), best, -1)[..., 0])


def _sampled_conditions(d: AvoidanceDesign) -> dict[str, Condition]:
    """The sampled-data conditions at ``d.control_dt`` (module docstring, items 1 to 3)."""
    k = float(d.vehicle.k)
    kdt = k * d.control_dt
    cond = {"hold_stability": Condition(
        kdt <= HOLD_KDT_MAX, HOLD_KDT_MAX - kdt,
        f"sampled data: k·control_dt <= {HOLD_KDT_MAX:g} (Lemma 2.1 under the torque hold; "
        f"control_dt <= {float(max_control_dt(d.vehicle)):.4g} s)")}
    lhs, r_eps, theta = (float(a) for a in sampled_eq21(
        d.vehicle, d.r, d.r_bar, d.Delta, d.other_speed, d.control_dt, mode=d.mode,
        other_L=d.other_L))
    where = (f"r_eps' = {r_eps:.4g} m, theta' = {theta:.4g} rad" if math.isfinite(lhs)
             else f"no split of r_bar - Delta_hold = {d.r_bar - d.Delta_hold:.4g} m exists")
    cond["eq21_sampled"] = Condition(
        bool(lhs >= 0), lhs,
        f"sampled data: (21) with Delta + Delta_hold = {d.Delta + d.Delta_hold:.4g} m inside "
        f"r_bar - Delta_hold, best split {where}")
    return cond


# --- automatic design and suggestions ---------------------------------------------------------

_N_THETA = 400
_EPS_GRID = np.geomspace(1e-4, 0.2, 60)


def _grid(vehicle, R, r_star, r, Delta, other_speed, other_L, mode, control_dt=0.0,
          eps_grid=_EPS_GRID):
    """Evaluate every (ε, θ) on a grid: returns eps, theta, h, lhs21 and the certified mask
    (with ``control_dt`` > 0, lhs21 is the sampled-data (21), see :func:`_sampled_conditions`).
    """
    k, eta_i = float(vehicle.k), float(vehicle.eta)
    eps = np.asarray(eps_grid, dtype=float)[:, None]
    r_eps = r + eps
    up = theta_upper(r_eps, Delta)
    frac = (np.arange(1, _N_THETA + 1) / (_N_THETA + 1))[None, :]
    theta = np.where(np.isfinite(up), up, 0.0) * frac
    r_bar = (1 + theta) * r_eps
    h = r_bar + Delta
    lhs = eq21_lhs(k, eta_i, other_speed, r_eps, Delta, theta, mode=mode, other_L=other_L)
    buildable = np.isfinite(up) & (h < R) & (theta > 0)
    ok = buildable & (lhs >= 0) & (r >= r_star) & (r > Delta)
    if control_dt > 0:  # the sampled (21), evaluated where everything else holds
        ok &= k * control_dt <= HOLD_KDT_MAX
        lhs_sd = np.full(theta.shape, -np.inf)
        if ok.any():
            lhs_sd[ok] = sampled_eq21(vehicle, r, r_bar[ok], Delta, other_speed, control_dt,
                                      mode=mode, other_L=other_L)[0]
        ok &= lhs_sd >= 0
        lhs = np.where(ok, lhs_sd, lhs)
    if mode == "noncooperative":
        ok &= eta_i > other_speed
    eps_b = np.broadcast_to(eps, theta.shape)
    return eps_b, theta, h, np.where(np.isfinite(lhs), lhs, -np.inf), buildable, ok


def auto_design(vehicle: VehicleParams, *, R: float, r_star: float, Delta: float | None = None,
                sensing: SensingModel | None = None, other_speed: float = 0.0,
                other_L: float = 0.0, r: float | None = None, mode: str = "noncooperative",
                objective: str = "min-conflict", control_dt: float = 0.0,
                suggest: bool = True) -> AvoidanceDesign:
    """Search θ and ε for a certified design.

    A grid of ε in [1e-4, 0.2] m (geometric) × θ across its admissible range is evaluated at
    once. Among certified points, ``objective="min-conflict"`` takes the smallest h (the least
    intrusive shield), ``"max-margin"`` the largest left side of (21). When none is certified,
    the buildable point with the largest left side of (21) is returned, with suggestions.
    With ``control_dt`` > 0 the sampled-data conditions must hold too (see :func:`design`).

    Raises:
        ValueError: invalid input, or no (θ, ε) gives a law that can be built.
    """
    if objective not in ("min-conflict", "max-margin"):
        raise ValueError(f"objective must be 'min-conflict' or 'max-margin', got {objective!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    R = _check_number("R", R)
    r_star = _check_number("r_star", r_star)
    other_speed = _check_number("other_speed", other_speed, positive=False, unit="m/s")
    control_dt = _check_number("control_dt", control_dt, positive=False, unit="s")
    Delta = _resolve_delta(Delta, sensing, other_speed)
    r = r_star if r is None else _check_number("r", r)
    eps, theta, h, lhs, buildable, ok = _grid(vehicle, R, r_star, r, Delta, other_speed,
                                              other_L, mode, control_dt)
    if ok.any():
        score = np.where(ok, -h if objective == "min-conflict" else lhs, -np.inf)
    elif buildable.any():
        score = np.where(buildable, lhs, -np.inf)
    else:
        raise ValueError(
            "infeasible design: no theta, eps gives h = (1 + theta)(r + eps) + Delta < "
            f"R = {R:.4g} m "
            f"with r = {r:.4g} m and Delta = {Delta:.4g} m; enlarge R or reduce r or Delta"
        )
    i = np.unravel_index(int(np.argmax(score)), score.shape)
    return design(vehicle, R=R, r_star=r_star, theta=float(theta[i]), eps=float(eps[i]),
                  Delta=Delta, other_speed=other_speed, other_L=other_L, r=r, mode=mode,
                  control_dt=control_dt, suggest=suggest)


def _eq21_margin(cert: Certificate) -> float:
    """The binding (21): the sampled-data one when present."""
    c = cert.conditions
    return c["eq21_sampled"].margin if "eq21_sampled" in c else c["eq21"].margin


def _certifiable(d: AvoidanceDesign, *, R: float | None = None, Delta: float | None = None,
                 r: float | None = None) -> bool:
    R = d.R if R is None else R
    Delta = d.Delta if Delta is None else Delta
    r = d.r if r is None else r
    *_, ok = _grid(d.vehicle, R, d.r_star, r, Delta, d.other_speed, d.other_L, d.mode,
                   d.control_dt)
    return bool(ok.any())


def suggestions(d: AvoidanceDesign, cert: Certificate) -> list[str]:
    """Parameter changes that would certify ``d`` (each found by a search, not guessed)."""
    out: list[str] = []
    v = d.vehicle
    if d.mode == "noncooperative" and d.eta <= d.other_speed:
        k_best = math.sqrt(3.0 * float(v.tau_max))
        eta_best = float(v.F) * (1.0 / k_best - float(v.tau_max) / k_best**3)
        if eta_best > d.other_speed:
            out.append(f"eta_i = mu_bar/k = {d.eta:.4g} m/s must exceed the other agent's speed "
                       f"bound {d.other_speed:.4g} m/s: choose k near {k_best:.4g} 1/s "
                       f"(eta_i up to {eta_best:.4g} m/s)")
        else:
            out.append(f"eta_i = {d.eta:.4g} m/s cannot exceed the other agent's speed bound "
                       f"{d.other_speed:.4g} m/s for any k (at most {eta_best:.4g} m/s at "
                       f"k = {k_best:.4g} 1/s): lower that bound below {eta_best:.4g} m/s, "
                       "raise the torque bound M, or design cooperatively")
        return out
    if d.control_dt > 0 and float(v.k) * d.control_dt > HOLD_KDT_MAX:
        out.append(f"control_dt <= {float(max_control_dt(v)):.4g} s (now {d.control_dt:.4g} s): "
                   f"k·control_dt must be <= {HOLD_KDT_MAX:g} (Lemma 2.1 under the torque hold)")
        return out
    if _certifiable(d):
        best = auto_design(v, R=d.R, r_star=d.r_star, Delta=d.Delta, other_speed=d.other_speed,
                           other_L=d.other_L, r=d.r, mode=d.mode, control_dt=d.control_dt,
                           suggest=False)
        out.append(f"theta = {best.theta:.4g} rad, eps = {best.eps:.4g} m would certify with "
                   f"R, r and Delta unchanged (h = {best.h:.4g} m, (21) margin "
                   f"{_eq21_margin(best.certificate):.4g})")
        return out
    # Smallest R: (21) does not involve R, so the best is the smallest h among points where
    # every other condition holds, found on the grid with R unbounded.
    eps, theta, h, lhs, _, ok = _grid(v, np.inf, d.r_star, d.r, d.Delta, d.other_speed,
                                      d.other_L, d.mode, d.control_dt)
    if ok.any():
        i = np.unravel_index(int(np.argmin(np.where(ok, h, np.inf))), h.shape)
        if h[i] >= d.R:
            out.append(f"R > {h[i]:.4g} m (now {d.R:.4g} m) would certify with "
                       f"theta = {theta[i]:.4g} rad, eps = {eps[i]:.4g} m")
    else:
        out.append(f"(21) fails for every theta, eps at r = {d.r:.4g} m and "
                   f"Delta = {d.Delta:.4g} m; no detection radius R helps")
    # Largest Delta that certifies at this R (bisection; a smaller error never hurts (21)).
    if d.Delta > 0 and _certifiable(d, Delta=0.0):
        lo, hi = 0.0, d.Delta
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _certifiable(d, Delta=mid) else (lo, mid)
        out.append(f"Delta <= {lo:.4g} m (now {d.Delta:.4g} m) would certify at R = {d.R:.4g} m")
    # Smallest larger r that certifies at this R.
    for r_try in np.linspace(d.r, d.R, 200)[1:]:
        if _certifiable(d, r=float(r_try)):
            out.append(f"r = {r_try:.4g} m (now {d.r:.4g} m) would certify at R = {d.R:.4g} m")
            break
    # Appendix C, Theorem C.1 at this theta and eps.
    rhs30 = float(eq30_rhs(d.eta, d.other_speed, d.mu_bar, d.theta, d.eps, d.R, d.Delta,
                           d.r_star, mode=d.mode))
    r34 = float(eq34_radius(d.eta, d.other_speed, d.mu_bar, d.theta, d.eps, d.R, d.Delta,
                            d.r_star, mode=d.mode))
    if math.isfinite(rhs30):
        out.append(f"Theorem C.1: R > {rhs30:.4g} m with r = {r34:.4g} m (34) suffices at "
                   f"theta = {d.theta:.4g} rad (a sufficient condition only)")
    return out


def _max_but(values: Sequence[float]) -> list[float]:
    """For each i, the largest of ``values`` without entry i (0 when there is none), in
    O(n): the largest and the second largest."""
    order = sorted(range(len(values)), key=lambda j: -values[j])[:2]
    top = values[order[0]] if order else 0.0
    second = values[order[1]] if len(order) > 1 else 0.0
    return [second if order and j == order[0] else top for j in range(len(values))]


def body_antitarget(spec: AgentSpec, diameter: float = 0.0) -> float:
    """The antitarget radius r* [m] of a vehicle against entities of body ``diameter`` [m]:
    the spec's :attr:`~unicycle_env.scenarios.base.AgentSpec.antitarget`, raised to
    ``L + (d + diameter)/2`` when the other body is larger than the vehicle's (d its body
    diameter, L its front-point offset). The distance from the front point to the other's
    centre is at most L more than the distance between the centres, so outside this r* the
    bodies cannot touch (Section 4.1; ``d + L`` for an equal body, Example 1)."""
    body = float(spec.params.L) + 0.5 * (float(spec.params.d) + diameter)
    return spec.antitarget if diameter <= float(spec.params.d) else max(spec.antitarget, body)


def agent_designs(scenario: Scenario,
                  control_dt: float = 0.0) -> list[dict[str, AvoidanceDesign]]:
    """For every vehicle of a scenario, its designs by kind of the other agent.

    ``"static"`` (η_j^c = 0) against obstacles, ``"moving"`` against the other vehicles and the
    scripted movers. The moving design uses the spec's ``other_speed``, or else the largest of
    the other vehicles' Lemma 2.1 bounds F/k and the movers' speed bounds (conservative: a
    vehicle under the bounded law moves at most η <= F/k). The antitarget radius r* of a kind
    covers its largest body (:func:`body_antitarget`). Non-shielding vehicles get designs
    too, for their avoidance radius r in the metrics. θ and ε are the spec's when given, else
    found by :func:`auto_design` (which raises ``ValueError`` when no law can be built). Δ
    comes from the spec's ``assumed_sensing`` when set, else from its ``sensing``.
    ``control_dt`` [s] > 0 certifies the sampled-data law (see :func:`design`).
    """
    out = []
    agents = scenario.agents
    movers = tuple(getattr(scenario, "movers", ()))
    # Per vehicle, the largest of the other vehicles' speed bounds and offsets (O(N) for all).
    speeds = _max_but([float(a.params.v_max) for a in agents])
    lengths = _max_but([float(a.params.L) for a in agents])
    mover_speed = max((m.speed_bound for m in movers), default=0.0)
    obstacle_diameter = max((o.diameter for o in scenario.obstacles), default=0.0)
    mover_diameter = max((m.diameter for m in movers), default=0.0)
    cache: dict[str, AvoidanceDesign] = {}  # identical vehicles share their designs
    for i, spec in enumerate(agents):
        has_others = len(agents) > 1
        other_L = lengths[i] if has_others else 0.0
        base: dict[str, Any] = dict(R=spec.R,
                                    sensing=spec.design_sensing, r=spec.r, control_dt=control_dt)
        kinds: dict[str, dict[str, Any]] = {}
        if scenario.obstacles or not (has_others or movers):
            kinds["static"] = dict(other_speed=0.0, other_L=0.0, mode="noncooperative",
                                   r_star=body_antitarget(spec, obstacle_diameter))
        if has_others or movers:
            other_speed = (spec.other_speed if spec.other_speed > 0
                           else max(speeds[i] if has_others else 0.0, mover_speed))
            kinds["moving"] = dict(other_speed=other_speed, other_L=other_L,
                                   mode=spec.mode if not movers else "noncooperative",
                                   r_star=body_antitarget(spec, mover_diameter))
        designs = {}
        for kind, kw in kinds.items():
            if kw["mode"] == "cooperative" and kw["other_L"] == 0.0:
                kw["other_L"] = float(spec.params.L)
            key = repr((spec.params, spec.theta, spec.eps, sorted(base.items()),
                        sorted(kw.items())))
            if key not in cache:
                try:
                    if spec.theta is not None and spec.eps is not None:
                        cache[key] = design(spec.params, theta=spec.theta, eps=spec.eps,
                                            **base, **kw)
                    else:
                        cache[key] = auto_design(spec.params, **base, **kw)
                except ValueError as e:
                    if kw["r_star"] == spec.antitarget:
                        raise
                    body = obstacle_diameter if kind == "static" else mover_diameter
                    raise ValueError(
                        f"vehicle {i}: {e} (against {kind} bodies of diameter {body:.4g} m the "
                        f"antitarget radius is L + (d + D)/2 = {kw['r_star']:.4g} m, so that no "
                        "bodies touch outside r; use smaller obstacles or a larger detection "
                        "radius R)") from e
            designs[kind] = cache[key]
        out.append(designs)
    return out


def scenario_designs(scenario: Scenario,
                     control_dt: float = 0.0) -> list[tuple[str, AvoidanceDesign]]:
    """One labelled design per shielding vehicle and kind of other agent of a scenario.

    A vehicle among other vehicles is designed against the fastest of them; a vehicle alone
    among static obstacles uses η_j^c = 0 (see :func:`agent_designs`, also for ``control_dt``).
    """
    out = []
    n = len(scenario.agents)
    for i, designs in enumerate(agent_designs(scenario, control_dt)):
        if not scenario.agents[i].shield:
            continue
        for kind, d in designs.items():
            if kind == "static":
                against = "static obstacles"
            elif n == 2 and not getattr(scenario, "movers", ()):
                against = f"vehicle {2 - i}"
            else:
                against = "the moving agents"
            out.append((f"{scenario.name}: vehicle {i + 1} against {against}", d))
    return out
