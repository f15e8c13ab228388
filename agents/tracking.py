"""The analytic tracking agent: law (10) of :mod:`unicycle_env.tracking` from the observation.

``TrackingAgent`` reads the tracking error, the reference's velocity and acceleration and the
constants ``k, mu_bar, G, kappa`` from the observation rows (named indices of
:mod:`unicycle_env.world.observations`) and acts in accelerations or wheel torques.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.tracking import (  # noqa: F401 (the law's names, also reachable from here)
    G_FUNCTIONS,
    g_arctan,
    g_rational,
    g_saturated,
    law10_terms,
    tracking_law,
)
from unicycle_env.world.consts import OBS

if TYPE_CHECKING:
    from unicycle_env.params import VehicleParams

__all__ = ["observed_state", "check_action_type", "input_to_action", "action_to_input",
           "TrackingAgent", "tracking_law", "G_FUNCTIONS"]


def observed_state(obs: np.ndarray) -> np.ndarray:
    """``(..., 5)`` states ``[0, 0, φ, v, ω]`` from observation rows (heading and speeds; the
    position does not enter (2) or (5))."""
    obs = np.asarray(obs, dtype=float)
    phi = np.arctan2(obs[..., OBS["sin_phi"]], obs[..., OBS["cos_phi"]])
    zero = np.zeros_like(phi)
    return np.stack([zero, zero, phi, obs[..., OBS["v"]], obs[..., OBS["omega"]]], axis=-1)


def check_action_type(action_type: str, params: VehicleParams | None = None) -> None:
    """``ValueError`` unless ``action_type`` is one of
    :data:`~unicycle_env.actions.ACTION_TYPES`, with the vehicle's ``params`` for
    ``"wheel_torque"`` (what :func:`input_to_action` and :func:`action_to_input` need)."""
    from unicycle_env.actions import ACTION_TYPES

    if action_type not in ACTION_TYPES:
        raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")
    if action_type == "wheel_torque" and params is None:
        raise ValueError("params (the VehicleParams) are needed for wheel_torque actions")


def input_to_action(u: np.ndarray, obs: ArrayLike, action_type: str = "acceleration",
                    params: VehicleParams | None = None) -> np.ndarray:
    """The action in ``[-1, 1]²`` that asks for the linearised input u [m/s^2] ``(..., 2)``.

    ``"acceleration"``: :func:`~unicycle_env.actions.acceleration_action` with the observed
    mu_bar (u projected onto its disc). ``"wheel_torque"``: u through (5) and (2) at the
    observed heading and speeds of the vehicle ``params``, divided by M and clipped to ±1.
    """
    from unicycle_env import dynamics as dyn
    from unicycle_env.actions import acceleration_action

    obs = np.asarray(obs, dtype=float)
    if action_type == "acceleration":
        return acceleration_action(u, obs[..., OBS["mu_bar"]]).astype(np.float32)
    state = observed_state(obs)
    p = cast("VehicleParams", params)  # given for wheel torques (check_action_type)
    force, tau = dyn.linearising_input(state, u, p.L)
    torques = dyn.wheel_torques(state, force, tau, p)
    return np.clip(torques / p.M, -1.0, 1.0).astype(np.float32)


def action_to_input(action: ArrayLike, obs: ArrayLike, action_type: str = "acceleration",
                    params: VehicleParams | None = None) -> np.ndarray:
    """The linearised input u [m/s^2] ``(..., 2)`` an action in ``[-1, 1]²`` asks for: the
    inverse of :func:`input_to_action` (for wheel torques the exact inverses of (2) and (5); u
    may then lie outside ‖u‖ <= mu_bar)."""
    from unicycle_env import dynamics as dyn
    from unicycle_env.actions import square_to_disc

    obs = np.asarray(obs, dtype=float)
    a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    if action_type == "acceleration":
        return obs[..., OBS["mu_bar"], None] * square_to_disc(a)
    state = observed_state(obs)
    p = cast("VehicleParams", params)  # given for wheel torques (check_action_type)
    force, tau = dyn.force_torque(state, a * p.M, p)
    return dyn.linearised_input(state, force, tau, p.L)


class TrackingAgent:
    """The analytic tracking agent: law (10) from the observation alone.

    Reads the tracking error, the reference velocity and acceleration and the constants
    ``k, mu_bar, G, kappa`` from the observation rows (see :mod:`unicycle_env.world.observations`),
    computes u^o by (10) with ``g`` (default (23)), and returns the acceleration action
    ``acceleration_action(u^o, mu_bar)``. For ``action_type="wheel_torque"`` give the vehicle's
    ``params``: u^o then goes through (5) and (2) using the heading and speeds of the
    observation, and the torques are returned divided by M.
    """

    def __init__(self, action_type: str = "acceleration", g: str = "saturated",
                 params: VehicleParams | None = None) -> None:
        check_action_type(action_type, params)
        if g not in G_FUNCTIONS:
            raise ValueError(f"g must be one of {sorted(G_FUNCTIONS)}, got {g!r}")
        self.action_type, self.g, self.params = action_type, g, params

    def nominal_input(self, obs: np.ndarray) -> np.ndarray:
        """Law (10) from observation rows ``(..., D)``: u^o [m/s^2], ``(..., 2)``."""
        obs = np.asarray(obs, dtype=float)
        err, zd, zdd = (obs[..., OBS[k]:OBS[k] + 2] for k in ("err", "ref_v", "ref_a"))
        k, G, kappa = (obs[..., OBS[k]] for k in ("k", "G", "kappa"))
        return tracking_law(err, np.zeros_like(err), zd, zdd, k, G, kappa=kappa, g=self.g)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The action that asks for law (10)'s u^o, ``(..., 2)`` (always deterministic)."""
        return input_to_action(self.nominal_input(obs), obs, self.action_type, self.params)

    def predict(self, observation: ArrayLike | Mapping[str, ArrayLike], state: Any = None,
                episode_start: Any = None, deterministic: bool = True,
                ) -> tuple[np.ndarray | dict[str, np.ndarray], Any]:
        """SB3's ``predict`` (:meth:`unicycle_env.agents.base.ArrayPolicy.predict`)."""
        from .base import ArrayPolicy

        # (ArrayPolicy's predict needs only act(), which this class has)
        return ArrayPolicy.predict(self, observation, state,  # type: ignore[arg-type]
                                   episode_start, deterministic)
