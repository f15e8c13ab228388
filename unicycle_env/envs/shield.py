"""A safety filter over an env made without one: a Gymnasium and a PettingZoo wrapper.

``gymnasium.make(..., shield=...)`` and ``multi_v0.parallel_env(shield=...)`` put the filter
inside the env's own step; these wrappers are for an env made without one. Both are thin: they
give the env's world the filter and switch it on inside the env's own world step
(``set_safety_filter``), wherever they sit in a wrapper stack, so the filter acts on the action
the env receives — after any wrapper beneath — and its infos are the env's own: per step, for
either action type, the action is mapped into the paper's u-space (through the exact inverses of
(2) and (5) for wheel torques), bounded to ‖u^o‖ <= mu_bar, filtered from the vehicle's sensed
estimates only, and mapped back. Where the filter does not act the action passes bit for bit.

The shield's info keys per step (flat, in the env's ``info_format``; nested under
``info["shield"]`` without the prefix with ``info_format="nested"``): ``shield_active``,
``shield_u_nominal`` and ``shield_u`` [m/s^2], ``shield_intervention`` ``‖u − u^o‖`` [m/s^2],
``shield_nearest_estimate`` (the nearest estimated distance ‖z − ẑ‖ [m], inf when nothing is
sensed) and ``shield_<name>`` per diagnostic of the filter (for the paper's law ``shield_V``, the
largest avoidance value (17) over sensed entities [m^2/s^2]).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from unicycle_env.safety.base import ShieldSpec, is_no_filter, make_filter

if TYPE_CHECKING:
    from .single import TrackingEnv

__all__ = ["ShieldWrapper", "ShieldParallelWrapper"]


class ShieldWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Gymnasium wrapper: a safety filter between the policy and the ego vehicle.

    Args:
        env: a :class:`unicycle_env.envs.single.TrackingEnv` made without a filter, possibly
            under other wrappers (``TimeLimit``, ``OrderEnforcing``, observation, reward and
            action wrappers, …).
        shield: the filter (:func:`unicycle_env.safety.base.make_filter`; default the paper's law).
            It becomes the world's filter, so the scenario's other shielding vehicles use it too.

    The filter runs inside the env's own world step (``env.unwrapped.step`` is shielded from
    then on), on the action the env receives: a wrapper beneath that transforms actions is
    filtered after it. An env that already has a filter is refused (``ValueError``).
    """

    def __init__(self, env: gym.Env, shield: ShieldSpec = "avoidance") -> None:
        # recorded, so that env.spec can make the wrapped env again (Gymnasium's check_env)
        gym.utils.RecordConstructorArgs.__init__(self, shield=shield)
        gym.Wrapper.__init__(self, env)
        base = cast("TrackingEnv", env.unwrapped)  # (checked just below)
        if not hasattr(base, "world") or not hasattr(base, "set_safety_filter"):
            raise ValueError(f"ShieldWrapper needs a unicycle_env TrackingEnv, got {base!r}")
        chosen = make_filter(shield)
        if is_no_filter(chosen):
            raise ValueError("ShieldWrapper needs a filter, got 'none' (do not wrap instead)")
        if base.shielded:
            raise ValueError(f"ShieldWrapper: the env already has a safety filter "
                             f"({base.world.filter.name!r}, made with shield=... or another "
                             "ShieldWrapper); make it with the filter you want instead")
        base.set_safety_filter(chosen)


class ShieldParallelWrapper(BaseParallelWrapper):
    """PettingZoo parallel wrapper: a safety filter for a chosen set of agents.

    Args:
        env: a :class:`unicycle_env.envs.multi.MultiTrackingEnv` made without a filter.
        shield: the filter (:func:`unicycle_env.safety.base.make_filter`; default the paper's law).
        shielded_agents: the agents that shield: ``None`` (the scenario's shielding vehicles,
            :mod:`unicycle_env.world.shielding`), one agent name (``"robot_0"``) or a set,
            frozenset, list or tuple of names (a subset is the non-cooperative case). Other
            types raise ``TypeError``, unknown names ``ValueError`` listing the agents.
    """

    def __init__(self, env: ParallelEnv, shield: ShieldSpec = "avoidance",
                 shielded_agents: str | Iterable[str] | None = None) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "world") or not hasattr(base, "possible_agents") or isinstance(
                env, AECEnv):
            raise ValueError(f"ShieldParallelWrapper needs a parallel MultiTrackingEnv (not the "
                             f"AEC form), got {env!r}")
        chosen = make_filter(shield)
        if is_no_filter(chosen):
            raise ValueError("ShieldParallelWrapper needs a filter, got 'none' (do not wrap "
                             "instead)")
        if base.shielded_agents:
            raise ValueError(f"ShieldParallelWrapper: the env already has a safety filter "
                             f"({base.world.filter.name!r}, made with shield=... or another "
                             "ShieldParallelWrapper); make it with the filter and "
                             "shielded_agents you want instead")
        base.set_safety_filter(chosen, shielded_agents)
        self.shielded_agents = base.shielded_agents
        self.metadata = base.metadata
        self.possible_agents = list(base.possible_agents)
        self.observation_spaces = base.observation_spaces
        self.action_spaces = base.action_spaces

    @property
    def agents(self) -> list[Any]:
        """The live agents of the wrapped env."""
        return self.env.agents

    @property
    def render_mode(self) -> str | None:
        """The wrapped env's render mode."""
        return self.env.render_mode
