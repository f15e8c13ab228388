"""The reward terms of every env, elementwise: the one copy, which the numpy world and the
compiled step (:mod:`unicycle_env.world.kernels`) both call."""

from __future__ import annotations

import numpy as np

__all__ = ["REWARD_TERMS", "reward_terms"]

REWARD_TERMS = ("tracking", "effort", "safety", "contact")
"""Names of the reward terms, in the order :func:`reward_terms` returns them."""


def reward_terms(error: float | np.ndarray, u1: float | np.ndarray, u2: float | np.ndarray,
                 mu_bar: float | np.ndarray, cost: float | np.ndarray, contact: float | np.ndarray,
                 w_tracking: float, w_effort: float, w_safety: float, w_contact: float,
                 ) -> tuple[float | np.ndarray, float | np.ndarray,
                            float | np.ndarray, float | np.ndarray]:
    """The reward terms elementwise (the one copy): ``−w_tracking‖z − z^d‖``,
    ``−w_effort (‖u‖/mu_bar)²``, ``−w_safety·cost``, ``−w_contact·contact``."""
    return (-w_tracking * error, -w_effort * ((u1 * u1 + u2 * u2) / (mu_bar * mu_bar)),
            -w_safety * (1.0 * cost), -w_contact * (1.0 * contact))
