"""The bounded tracking law (10) and the g functions of Remark 3.1, as pure batched functions.

``u^o = z̈^d + k ż^d − g(z̃)`` with ``z̃ = z − z^d`` (10). Each g satisfies P1–P4 with
``‖g‖ <= G`` and ``G <= mu_bar``; Theorem 3.1 then gives ``‖u^o‖ <= mu_bar`` for a feasible
reference (:func:`unicycle_env.trajectories.feasibility`). All arrays carry any leading batch
axes and a last axis of size 2; gains broadcast against the batch axes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["g_saturated", "g_saturated_terms", "g_rational", "g_arctan", "G_FUNCTIONS",
           "law10_terms", "tracking_law", "observed_state", "check_action_type", "input_to_action",
           "action_to_input", "TrackingAgent"]


_TINY = np.finfo(float).tiny


def _norm(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x, axis=-1, keepdims=True)


def g_saturated(x: np.ndarray, kappa, G) -> np.ndarray:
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


def g_saturated_terms(x1, x2, kappa, G):
    """(23) elementwise on the two components of z̃ (the one copy): ``min(κ, G/‖x‖)·x``,
    written so that x = 0 never divides by zero."""
    scale = np.minimum(kappa, G / np.maximum(np.sqrt(x1 * x1 + x2 * x2), _TINY))
    return scale * x1, scale * x2


def law10_terms(zdd_d, zd_d, k, g):
    """(10) elementwise: ``u^o = z̈^d + k ż^d − g`` [m/s^2] (the one copy)."""
    return zdd_d + k * zd_d - g


def g_rational(x: np.ndarray, G, p: int = 1, scale=1.0) -> np.ndarray:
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


def g_arctan(x: np.ndarray, G, scale=1.0) -> np.ndarray:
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


def tracking_law(z: np.ndarray, z_d: np.ndarray, zd_d: np.ndarray, zdd_d: np.ndarray, k,
                 G, *, kappa=3.0, g: str = "saturated", p: int = 1, scale=1.0) -> np.ndarray:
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
    return law10_terms(np.asarray(zdd_d, dtype=float), np.asarray(zd_d, dtype=float), k, gx)


def observed_state(obs: np.ndarray) -> np.ndarray:
    """``(..., 5)`` states ``[0, 0, φ, v, ω]`` from observation rows (heading and speeds; the
    position does not enter (2) or (5))."""
    obs = np.asarray(obs, dtype=float)
    phi = np.arctan2(obs[..., 9], obs[..., 8])
    zero = np.zeros_like(phi)
    return np.stack([zero, zero, phi, obs[..., 10], obs[..., 11]], axis=-1)


def check_action_type(action_type: str, params=None) -> None:
    """``ValueError`` unless ``action_type`` is one of
    :data:`~unicycle_env.actions.ACTION_TYPES`, with the vehicle's ``params`` for
    ``"wheel_torque"`` (what :func:`input_to_action` and :func:`action_to_input` need)."""
    from unicycle_env.actions import ACTION_TYPES

    if action_type not in ACTION_TYPES:
        raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")
    if action_type == "wheel_torque" and params is None:
        raise ValueError("params (the VehicleParams) are needed for wheel_torque actions")


def input_to_action(u: np.ndarray, obs: np.ndarray, action_type: str = "acceleration",
                    params=None) -> np.ndarray:
    """The action in ``[-1, 1]²`` that asks for the linearised input u [m/s^2] ``(..., 2)``.

    ``"acceleration"``: :func:`~unicycle_env.actions.acceleration_action` with the observed
    mu_bar (u projected onto its disc). ``"wheel_torque"``: u through (5) and (2) at the
    observed heading and speeds of the vehicle ``params``, divided by M and clipped to ±1.
    """
    from unicycle_env import dynamics as dyn
    from unicycle_env.actions import acceleration_action

    obs = np.asarray(obs, dtype=float)
    if action_type == "acceleration":
        return acceleration_action(u, obs[..., 13]).astype(np.float32)
    state = observed_state(obs)
    force, tau = dyn.linearising_input(state, u, params.L)
    torques = dyn.wheel_torques(state, force, tau, params)
    return np.clip(torques / params.M, -1.0, 1.0).astype(np.float32)


def action_to_input(action: np.ndarray, obs: np.ndarray, action_type: str = "acceleration",
                    params=None) -> np.ndarray:
    """The linearised input u [m/s^2] ``(..., 2)`` an action in ``[-1, 1]²`` asks for: the
    inverse of :func:`input_to_action` (for wheel torques the exact inverses of (2) and (5); u
    may then lie outside ‖u‖ <= mu_bar)."""
    from unicycle_env import dynamics as dyn
    from unicycle_env.actions import square_to_disc

    obs = np.asarray(obs, dtype=float)
    a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    if action_type == "acceleration":
        return obs[..., 13:14] * square_to_disc(a)
    state = observed_state(obs)
    force, tau = dyn.force_torque(state, a * params.M, params)
    return dyn.linearised_input(state, force, tau, params.L)


class TrackingAgent:
    """The analytic tracking agent: law (10) from the observation alone.

    Reads the tracking error, the reference velocity and acceleration and the constants
    ``k, mu_bar, G, kappa`` from the observation rows (see :mod:`unicycle_env.observations`),
    computes u^o by (10) with ``g`` (default (23)), and returns the acceleration action
    ``acceleration_action(u^o, mu_bar)``. For ``action_type="wheel_torque"`` give the vehicle's
    ``params``: u^o then goes through (5) and (2) using the heading and speeds of the
    observation, and the torques are returned divided by M.
    """

    def __init__(self, action_type: str = "acceleration", g: str = "saturated", params=None):
        check_action_type(action_type, params)
        if g not in G_FUNCTIONS:
            raise ValueError(f"g must be one of {sorted(G_FUNCTIONS)}, got {g!r}")
        self.action_type, self.g, self.params = action_type, g, params

    def nominal_input(self, obs: np.ndarray) -> np.ndarray:
        """Law (10) from observation rows ``(..., D)``: u^o [m/s^2], ``(..., 2)``."""
        obs = np.asarray(obs, dtype=float)
        err, zd, zdd = obs[..., 0:2], obs[..., 2:4], obs[..., 4:6]
        k, G, kappa = obs[..., 12], obs[..., 14], obs[..., 15]
        return tracking_law(err, np.zeros_like(err), zd, zdd, k, G, kappa=kappa, g=self.g)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return input_to_action(self.nominal_input(obs), obs, self.action_type, self.params)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        from .base import ArrayPolicy

        return ArrayPolicy.predict(self, observation, state, episode_start, deterministic)
