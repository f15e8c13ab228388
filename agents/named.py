"""The policies known by name, built from a name alone (no trained model): the one place
that makes them, for :func:`unicycle_env.agents.registry.make_policy` and for the base of a
residual run (:func:`unicycle_env.agents.learned.load_policy`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from unicycle_env.params import VehicleParams
    from unicycle_env.scenarios.base import ScenarioFamily

    from .base import Policy

__all__ = ["NAMED_POLICIES", "RESOLVED_POLICIES", "shared_params", "make_named"]

NAMED_POLICIES = ("tracking", "tracking-resolve", "tracking-detour", "tracking-navigate",
                  "zero", "random")
"""The policies ``--policy`` knows by name (anything else is a path to a trained model)."""


RESOLVED_POLICIES = {"tracking-resolve": "tangent", "tracking-detour": "detour",
                     "tracking-navigate": "navigate"}
"""The named policies that are law (10) under a rule of :mod:`unicycle_env.agents.resolve`:
name -> rule."""


def shared_params(scenario: ScenarioFamily) -> VehicleParams:
    """The physical parameters every vehicle of ``scenario`` shares (``ValueError`` if they
    differ): what law (10) and the resolution need to act in wheel torques."""
    agents = scenario.sample(np.random.default_rng(0)).agents
    if len({tuple(a.params.as_dict().items()) for a in agents}) > 1:
        raise ValueError("the tracking agent and the resolution act in wheel torques only when "
                         "all vehicles share their physical parameters")
    return agents[0].params


def make_named(name: str, scenario: ScenarioFamily, action_type: str = "acceleration",
               seed: int = 0, control_dt: float = 0.02) -> Policy:
    """The policy of a name of :data:`NAMED_POLICIES`: ``tracking`` (law (10)),
    ``tracking-resolve`` / ``tracking-detour`` / ``tracking-navigate`` (law (10) with the
    tangential / detour / navigation rule of :mod:`unicycle_env.agents.resolve`, called every
    ``control_dt`` [s]; the navigation rule plans on the static map it is given by
    ``on_reset``, :mod:`unicycle_env.agents.navigate`), ``zero``, ``random`` (seeded with
    ``seed``)."""
    from .base import RandomPolicy, ZeroPolicy
    from .resolve import ResolvingPolicy
    from .tracking import TrackingAgent

    if name not in NAMED_POLICIES:
        raise ValueError(f"policy must be one of {', '.join(NAMED_POLICIES)}, got {name!r}")
    params = shared_params(scenario) if action_type == "wheel_torque" else None
    if name in RESOLVED_POLICIES:
        policy = ResolvingPolicy(None, action_type=action_type, params=params,
                                 control_dt=control_dt, rule=RESOLVED_POLICIES[name])
        policy.n_neighbours = policy.agents = policy.team_size = None  # law (10)'s: any
        return policy
    if name == "tracking":
        return TrackingAgent(action_type, params=params)
    if name == "zero":
        return ZeroPolicy()
    return RandomPolicy(seed)
