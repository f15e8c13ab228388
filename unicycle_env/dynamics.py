"""The vehicle model of the paper as pure, batched functions: the only copy of the physics.

State layout (last axis, size 5): ``[x, y, phi, v, omega]`` — centroid position [m], heading
[rad], linear speed [m/s], angular speed [rad/s]. Wheel torques (last axis, size 2):
``[tau_L, tau_R]`` [N m]. Every function accepts arrays with any leading batch axes; vehicle
parameters come from :class:`~unicycle_env.params.VehicleParams` whose fields broadcast against
those axes (floats for one vehicle, ``(N,)`` arrays for N vehicles).

Reading of (1). As printed, (1) gives ``ω̇ = (τ_R − τ_L)/(ρJ)``; with the pre-compensation (2)
that yields ``ω̇ = (τ − kω)/l``, contradicting (3), the bound ``|τ − kω| <= lM/(Jρ)`` of
Lemma 2.1, ``T = lM/(2Jρ)`` in Table 1 and Theorem 5.1. The only form consistent with (2), (3),
the tables and the torque bound is ``ω̇ = l(τ_R − τ_L)/(ρJ)``, used here; the linear channel
``v̇ = (τ_R + τ_L)/(ρm)`` is as printed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "rhs",
    "rhs_terms",
    "rhs_linearised",
    "wheel_torques",
    "wheel_terms",
    "force_torque",
    "force_torque_terms",
    "front_terms",
    "front_cs_terms",
    "front_velocity_terms",
    "front_velocity_cs_terms",
    "linearising_terms",
    "linearising_cs_terms",
    "linearised_terms",
    "linearised_cs_terms",
    "front_point",
    "front_velocity",
    "linearising_input",
    "linearised_input",
    "saturate",
    "rk4",
    "step_torque_hold",
    "step_input_hold",
    "VehicleLike",
]


class VehicleLike(Protocol):
    """The vehicle parameters the functions below read: a
    :class:`~unicycle_env.params.VehicleParams` (one vehicle's numbers, or ``(N,)`` arrays of a
    stack), or any object with these attributes (the numpy stages' packed table)."""

    @property
    def rho(self) -> float | np.ndarray:
        """Wheel radius ρ [m]."""
        ...

    @property
    def m(self) -> float | np.ndarray:
        """Mass [kg]."""
        ...

    @property
    def l(self) -> float | np.ndarray:
        """Distance between the wheels [m]."""
        ...

    @property
    def J(self) -> float | np.ndarray:
        """Moment of inertia [kg m^2]."""
        ...

    @property
    def M(self) -> float | np.ndarray:
        """Wheel torque bound [N m]."""
        ...

    @property
    def k(self) -> float | np.ndarray:
        """Damping gain of the pre-compensation (2) [1/s]."""
        ...

    @property
    def L(self) -> float | np.ndarray:
        """Offset of the front point, L = F/tau_max [m]."""
        ...


def _split(state: ArrayLike,
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    state = np.asarray(state, dtype=float)
    return state[..., 0], state[..., 1], state[..., 2], state[..., 3], state[..., 4]


def rhs(state: np.ndarray, torques: np.ndarray, p: VehicleLike) -> np.ndarray:
    """Right-hand side of the dynamics (1) driven by wheel torques.

    Args:
        state: ``(..., 5)`` state ``[x, y, phi, v, omega]``.
        torques: ``(..., 2)`` wheel torques ``[tau_L, tau_R]`` [N m].
        p: vehicle parameters broadcasting against the batch axes.

    Returns:
        ``(..., 5)`` time derivative of the state (units of the state per second).
    """
    _, _, phi, v, omega = _split(state)
    torques = np.asarray(torques, dtype=float)
    out = np.empty(np.broadcast_shapes(np.shape(state), torques.shape[:-1] + (5,)))
    (out[..., 0], out[..., 1], out[..., 2], out[..., 3],
     out[..., 4]) = rhs_terms(phi, v, omega, torques[..., 0], torques[..., 1], p.rho, p.m, p.l,
                              p.J)
    return out


def rhs_terms(phi: float | np.ndarray, v: float | np.ndarray, omega: float | np.ndarray,
              tau_l: float | np.ndarray, tau_r: float | np.ndarray, rho: float | np.ndarray,
              m: float | np.ndarray, l: float | np.ndarray, J: float | np.ndarray,
              ) -> tuple[float | np.ndarray, float | np.ndarray, float | np.ndarray,
                         float | np.ndarray, float | np.ndarray]:
    """The five components of (1) — ẋ, ẏ, φ̇, v̇, ω̇ — elementwise on scalars or arrays.

    The one copy of (1): :func:`rhs` applies it to state arrays and the compiled integrator
    of :mod:`unicycle_env.world.kernels` to scalars.
    """
    return (v * np.cos(phi), v * np.sin(phi), omega, (tau_r + tau_l) / (rho * m),
            l * (tau_r - tau_l) / (rho * J))


def rhs_linearised(state: np.ndarray, f: float | np.ndarray, tau: float | np.ndarray,
                   k: float | np.ndarray) -> np.ndarray:
    """Right-hand side of the pre-compensated dynamics (3) with inputs f [m/s^2], τ [rad/s^2]."""
    _, _, phi, v, omega = _split(state)
    return np.stack(
        [v * np.cos(phi), v * np.sin(phi), omega, f - k * v, tau - k * omega], axis=-1
    )


def wheel_torques(state: np.ndarray, f: float | np.ndarray, tau: float | np.ndarray,
                  p: VehicleLike) -> np.ndarray:
    """Wheel torques (2) from the new inputs f [m/s^2] and τ [rad/s^2]; returns ``(..., 2)`` [N m].

    ``τ_R = ρm/2 (f − kv) + ρJ/(2l) (τ − kω)``, ``τ_L = ρm/2 (f − kv) − ρJ/(2l) (τ − kω)``.
    """
    _, _, _, v, omega = _split(state)
    tl, tr = wheel_terms(v, omega, f, tau, p.rho, p.m, p.J, p.l, p.k)
    out = np.empty(np.broadcast_shapes(np.shape(tl), np.shape(tr)) + (2,))
    out[..., 0], out[..., 1] = tl, tr
    return out


def wheel_terms(v: float | np.ndarray, omega: float | np.ndarray, f: float | np.ndarray,
                tau: float | np.ndarray, rho: float | np.ndarray, m: float | np.ndarray,
                J: float | np.ndarray, l: float | np.ndarray, k: float | np.ndarray,
                ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """(2) elementwise: ``(τ_L, τ_R)`` [N m] from f [m/s^2], τ [rad/s^2] (the one copy)."""
    linear = 0.5 * rho * m * (f - k * v)
    angular = 0.5 * rho * J / l * (tau - k * omega)
    return linear - angular, linear + angular


def force_torque(state: np.ndarray, torques: np.ndarray,
                 p: VehicleLike) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Exact inverse of (2): ``(f, τ)`` [m/s^2, rad/s^2] from wheel torques ``(..., 2)`` [N m]."""
    _, _, _, v, omega = _split(state)
    torques = np.asarray(torques, dtype=float)
    return force_torque_terms(v, omega, torques[..., 0], torques[..., 1], p.rho, p.m, p.J, p.l,
                              p.k)


def force_torque_terms(v: float | np.ndarray, omega: float | np.ndarray, tau_l: float | np.ndarray,
                       tau_r: float | np.ndarray, rho: float | np.ndarray, m: float | np.ndarray,
                       J: float | np.ndarray, l: float | np.ndarray, k: float | np.ndarray,
                       ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Inverse of (2) elementwise: ``(f, τ)`` from wheel torques (the one copy)."""
    f = (tau_r + tau_l) / (rho * m) + k * v
    tau = l * (tau_r - tau_l) / (rho * J) + k * omega
    return f, tau


def front_point(state: np.ndarray, L: float | np.ndarray) -> np.ndarray:
    """Front point (4), ``z = [x + L cos φ, y + L sin φ]`` [m]; returns ``(..., 2)``."""
    x, y, phi, _, _ = _split(state)
    out = np.empty(np.shape(x) + (2,))
    out[..., 0], out[..., 1] = front_terms(x, y, phi, L)
    return out


def front_cs_terms(x: float | np.ndarray, y: float | np.ndarray, c: float | np.ndarray,
                   s: float | np.ndarray, L: float | np.ndarray,
                   ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """(4) elementwise from the heading's cosine ``c`` and sine ``s``: the front point
    ``(z_1, z_2)`` [m] (the one copy; the compiled stages compute ``cos φ, sin φ`` once a
    vehicle and state)."""
    return x + L * c, y + L * s


def front_terms(x: float | np.ndarray, y: float | np.ndarray, phi: float | np.ndarray,
                L: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
    """(4) elementwise: the front point ``(z_1, z_2)`` [m] of heading φ [rad]
    (:func:`front_cs_terms`)."""
    return front_cs_terms(x, y, np.cos(phi), np.sin(phi), L)


def front_velocity_terms(phi: float | np.ndarray, v: float | np.ndarray, omega: float | np.ndarray,
                         L: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Elementwise ``ż = (v cos φ − Lω sin φ, v sin φ + Lω cos φ)`` [m/s]
    (:func:`front_velocity_cs_terms`)."""
    return front_velocity_cs_terms(np.cos(phi), np.sin(phi), v, omega, L)


def front_velocity_cs_terms(c: float | np.ndarray, s: float | np.ndarray,
                            v: float | np.ndarray, omega: float | np.ndarray,
                            L: float | np.ndarray,
                            ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Elementwise ``ż = (v c − Lω s, v s + Lω c)`` [m/s], ``c, s = cos φ, sin φ``
    (the one copy)."""
    return v * c - L * omega * s, v * s + L * omega * c


def front_velocity(state: np.ndarray, L: float | np.ndarray) -> np.ndarray:
    """Velocity of the front point, ``ż = [v cos φ − Lω sin φ, v sin φ + Lω cos φ]`` [m/s]."""
    _, _, phi, v, omega = _split(state)
    out = np.empty(np.broadcast_shapes(np.shape(v), np.shape(L)) + (2,))
    out[..., 0], out[..., 1] = front_velocity_terms(phi, v, omega, L)
    return out


def linearising_input(state: np.ndarray, u: np.ndarray,
                      L: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
    """The input–output linearising map (5): ``(f, τ)`` from the linearised input u [m/s^2].

    ``f = u₁ cos φ + u₂ sin φ + Lω²`` and ``Lτ = −u₁ sin φ + u₂ cos φ − vω`` (the closed form of
    (5) used in the proof of Theorem 5.1). Applied through (2) it makes ``z̈ = u − kż`` (6).
    """
    _, _, phi, v, omega = _split(state)
    u = np.asarray(u, dtype=float)
    return linearising_terms(phi, v, omega, u[..., 0], u[..., 1], L)


def linearising_terms(phi: float | np.ndarray, v: float | np.ndarray, omega: float | np.ndarray,
                      u1: float | np.ndarray, u2: float | np.ndarray, L: float | np.ndarray,
                      ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """(5) elementwise: ``(f, τ)`` from u (:func:`linearising_cs_terms`)."""
    return linearising_cs_terms(np.cos(phi), np.sin(phi), v, omega, u1, u2, L)


def linearising_cs_terms(c: float | np.ndarray, s: float | np.ndarray, v: float | np.ndarray,
                         omega: float | np.ndarray, u1: float | np.ndarray,
                         u2: float | np.ndarray, L: float | np.ndarray,
                         ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """(5) elementwise from ``c, s = cos φ, sin φ``: ``(f, τ)`` from u (the one copy)."""
    f = u1 * c + u2 * s + L * omega * omega
    tau = (-u1 * s + u2 * c - v * omega) / L
    return f, tau


def linearised_terms(phi: float | np.ndarray, v: float | np.ndarray, omega: float | np.ndarray,
                     f: float | np.ndarray, tau: float | np.ndarray, L: float | np.ndarray,
                     ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Inverse of (5) elementwise: u from ``(f, τ)`` (:func:`linearised_cs_terms`)."""
    return linearised_cs_terms(np.cos(phi), np.sin(phi), v, omega, f, tau, L)


def linearised_cs_terms(c: float | np.ndarray, s: float | np.ndarray, v: float | np.ndarray,
                        omega: float | np.ndarray, f: float | np.ndarray,
                        tau: float | np.ndarray, L: float | np.ndarray,
                        ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Inverse of (5) elementwise from ``c, s = cos φ, sin φ``: u from ``(f, τ)`` (the one
    copy)."""
    a = f - L * omega * omega
    b = L * tau + v * omega
    return a * c - b * s, a * s + b * c


def linearised_input(state: np.ndarray, f: float | np.ndarray, tau: float | np.ndarray,
                     L: float | np.ndarray) -> np.ndarray:
    """Exact inverse of (5): the linearised input u [m/s^2], ``(..., 2)``, realised by (f, τ)."""
    _, _, phi, v, omega = _split(state)
    return np.stack(linearised_terms(phi, v, omega, f, tau, L), axis=-1)


def saturate(torques: ArrayLike, M: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Actuator saturation: clip wheel torques to ``[-M, M]`` [N m].

    Returns:
        ``(clipped, saturated)`` where ``saturated`` (``(...,)`` bool) flags a batch element in
        which either wheel was clipped.
    """
    torques = np.asarray(torques, dtype=float)
    M = np.asarray(M, dtype=float)[..., None]
    clipped = np.clip(torques, -M, M)
    return clipped, np.any(clipped != torques, axis=-1)


def rk4(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, dt: float,
        substeps: int = 1) -> np.ndarray:
    """Classical fourth-order Runge–Kutta for the autonomous ``ẋ = f(x)`` over ``dt`` [s].

    The one integrator of the package. Inputs are held by ``f`` (a zero-order hold over the
    whole interval); ``substeps`` equal RK4 steps of ``dt/substeps`` each are taken.
    """
    if substeps < 1 or int(substeps) != substeps:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    h = dt / substeps
    for _ in range(int(substeps)):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def step_torque_hold(state: ArrayLike, torques: ArrayLike, p: VehicleLike, dt: float,
                     substeps: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance (1) by ``dt`` [s] with wheel torques held constant (zero-order hold).

    The torques are saturated at ±M first. Returns ``(next_state, applied_torques, saturated)``.
    Pure numpy, the specification; the compiled integrator of :mod:`unicycle_env.world.kernels`
    (:func:`~unicycle_env.world.kernels.rk4_torque_hold`, inside the fused world step) evaluates the
    same :func:`rhs_terms` and agrees to 1e-12 (tested). This module knows no backend.
    """
    applied, saturated = saturate(torques, p.M)
    nxt = rk4(lambda x: rhs(x, applied, p), np.asarray(state, dtype=float), dt, substeps)
    return nxt, applied, saturated


def step_input_hold(state: ArrayLike, u: ArrayLike, p: VehicleLike, dt: float,
                    substeps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Advance (1) by ``dt`` [s] holding the linearised input u, with (5) and (2) re-evaluated
    at every RK4 stage (an inner loop at the physics rate) and torques saturated at ±M there.

    Returns ``(next_state, saturated)`` where ``saturated`` flags any stage that clipped.
    """
    u = np.asarray(u, dtype=float)
    flags: list[np.ndarray] = []

    def f(x: np.ndarray) -> np.ndarray:
        force, tau = linearising_input(x, u, p.L)
        applied, sat = saturate(wheel_torques(x, force, tau, p), p.M)
        flags.append(sat)
        return rhs(x, applied, p)

    nxt = rk4(f, np.asarray(state, dtype=float), dt, substeps)
    return nxt, np.any(np.stack(flags), axis=0)
