"""Who shields: the one rule every entry point follows.

The scenario says which vehicles run a safety filter (:attr:`AgentSpec.shield
<unicycle_env.scenarios.AgentSpec>`: in ``paper-experiment1`` only vehicle 1 avoids);
``shielded_agents`` names others instead. ``shield`` is the filter those vehicles run
(:func:`unicycle_env.safety.base.make_filter`). The vehicles split into *learners* — those a
caller's policy drives: the ego of ``Tracking-v0``, every agent of ``multi_v0``, the sub-envs of the
vector env, the policy's vehicles in ``unicycle eval`` — and the *scripted* vehicles, which follow
law (10) in the background. ``shield="none"`` switches the learners' filters off; the scripted
vehicles keep the scenario's shields, with the paper's law when the learners have none (so the
scenario's traffic is the same whichever filter a learner tries).

``Tracking-v0``, ``multi_v0`` (parallel and AEC), the vector env, TorchRL's and BenchMARL's
envs and :func:`unicycle_env.train.rollout.run_episodes` all call :func:`who_shields`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.safety.base import SafetyFilter, ShieldSpec, is_no_filter, make_filter

from ..scenarios.base import ScenarioFamily

__all__ = ["Shielding", "who_shields", "scenario_flags"]


@dataclasses.dataclass(frozen=True)
class Shielding:
    """The outcome of :func:`who_shields` for a world of N vehicles.

    Attributes:
        filter: the world's filter (the chosen one, or the paper's law for the scripted
            vehicles when the learners have none; :class:`~unicycle_env.safety.base.NoFilter` when
            nobody shields).
        chosen: the filter the caller asked for (``NoFilter`` for ``"none"``).
        on: ``(N,)`` the vehicles that run ``filter`` when the learners' shields are on.
        off: ``(N,)`` those that run it when the learners' shields are off (the scripted
            vehicles' own).
        learners: ``(N,)`` the vehicles a policy drives.
    """

    filter: SafetyFilter
    chosen: SafetyFilter
    on: np.ndarray
    off: np.ndarray
    learners: np.ndarray

    @property
    def learners_shield(self) -> bool:
        """Whether the learners run a filter (the chosen one is not ``"none"``)."""
        return not is_no_filter(self.chosen)

    def flags(self, shield_on: bool) -> np.ndarray:
        """``(N,)`` the vehicles that run the filter with the learners' shields on or off."""
        return self.on if shield_on else self.off


def who_shields(scenario_flags: ArrayLike, shield: ShieldSpec, learners: ArrayLike,
                shielded_agents: ArrayLike | None = None) -> Shielding:
    """The rule of the module docstring.

    Args:
        scenario_flags: ``(N,)`` the scenario's shielding vehicles (``AgentSpec.shield``).
        shield: the filter spec (:func:`unicycle_env.safety.base.make_filter`).
        learners: ``(N,)`` booleans, the vehicles a policy drives.
        shielded_agents: ``(N,)`` booleans replacing ``scenario_flags``, or None.

    Raises:
        ValueError: a filter is given but no learner runs it (the scenario's vehicles that
            the caller drives do not shield and ``shielded_agents`` names none of them), or
            ``shielded_agents`` is given with no filter.
    """
    chosen = make_filter(shield)
    none = is_no_filter(chosen)
    flags = np.array(scenario_flags if shielded_agents is None else shielded_agents, bool)
    learners = np.array(learners, bool)
    if shielded_agents is not None and none:
        raise ValueError("shielded_agents is given with shield='none' (no filter): give the "
                         "filter as well, e.g. shield=True")
    scripted = flags & ~learners
    if none:
        on = off = scripted
        world_filter = make_filter("avoidance") if scripted.any() else chosen
    else:
        if not (flags & learners).any():
            which = np.flatnonzero(learners).tolist()
            raise ValueError(
                f"shield={getattr(chosen, 'name', chosen)!r} is given, but none of the "
                f"vehicles it is for ({which}) shields: the scenario does not make them "
                "(AgentSpec.shield=False)" + ("" if shielded_agents is None else
                                              " and shielded_agents names none of them")
                + "; give the scenario's vehicles a shield (AgentSpec.shield=True), or name "
                "them in shielded_agents where the entry point takes it (multi_v0, World)")
        on, off, world_filter = flags, scripted, chosen
    for a in (on, off, learners):
        a.flags.writeable = False
    return Shielding(filter=world_filter, chosen=chosen, on=on, off=off, learners=learners)


def scenario_flags(scenario: ScenarioFamily) -> np.ndarray:
    """``(N,)`` the shield flags a scenario gives its vehicles (:attr:`AgentSpec.shield
    <unicycle_env.scenarios.AgentSpec>`; its structure is fixed, so the episode a World samples
    for it, from ``default_rng(0)``, tells)."""
    return np.array([a.shield for a in scenario.sample(np.random.default_rng(0)).agents],
                    dtype=bool)
