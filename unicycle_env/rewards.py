"""The reward terms of every env, elementwise: the one copy, which the numpy world and the
compiled step (:mod:`unicycle_env.world.kernels`) both call."""

from __future__ import annotations

__all__ = ["REWARD_TERMS", "reward_terms"]

REWARD_TERMS = ("tracking", "effort", "safety", "contact")
"""Names of the reward terms, in the order :func:`reward_terms` returns them."""


def reward_terms(error, u1, u2, mu_bar, cost, contact, w_tracking, w_effort, w_safety,
                 w_contact):
    """The reward terms elementwise (the one copy): ``−w_tracking‖z − z^d‖``,
    ``−w_effort (‖u‖/mu_bar)²``, ``−w_safety·cost``, ``−w_contact·contact``."""
    return (-w_tracking * error, -w_effort * ((u1 * u1 + u2 * u2) / (mu_bar * mu_bar)),
            -w_safety * (1.0 * cost), -w_contact * (1.0 * contact))
