"""A safety filter over an env made without one: a Gymnasium and a PettingZoo wrapper.

``gymnasium.make(..., shield=...)`` and ``multi_v0.parallel_env(shield=...)`` put the filter
inside the env's own step; these wrappers are for an env made without one (or to change its
filter). Both are thin: they set the world's :class:`~safety.base.SafetyFilter` and switch it
on inside the wrapped env's world step (``shielded_step``); wrapped around other wrappers, they
call :meth:`unicycle_env.world.World.shield_actions` — the single implementation — on the env's
world and step the env with the shielded action. Per step, for either action type, the action
is mapped into the paper's u-space (through the exact inverses of (2) and (5) for wheel
torques), bounded to ‖u^o‖ <= mu_bar, filtered from the vehicle's sensed estimates only, and
mapped back. Where the filter does not act the action passes bit for bit.

The shield's info keys per step (flat, in the env's ``info_format``; nested under
``info["shield"]`` without the prefix with ``info_format="nested"``): ``shield_active``,
``shield_u_nominal`` and ``shield_u`` [m/s^2], ``shield_intervention`` ``‖u − u^o‖`` [m/s^2],
``shield_nearest_estimate`` (the nearest estimated distance ‖z − ẑ‖ [m], inf when nothing is
sensed) and ``shield_<name>`` per diagnostic of the filter (for the paper's law ``shield_V``, the
largest avoidance value (17) over sensed entities [m^2/s^2]).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from pettingzoo import AECEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from unicycle_env.actions import check_action
from unicycle_env.envs.common import agent_mask, put_shield_info, shield_arrays, vehicle_rows

from .base import is_no_filter, make_filter

__all__ = ["ShieldWrapper", "ShieldParallelWrapper", "shield_info"]


def _own_step(base) -> bool:
    """Whether ``base.step`` is its env class's own (``_plain_step``), not a subclass's
    override: then the shield runs inside the one world step (``shielded_step``)."""
    cls = type(base)
    return hasattr(base, "shielded_step") and getattr(cls, "step", None) is getattr(
        cls, "_plain_step", object())


def shield_info(diag: dict, b: int, i: int) -> dict:
    """The flat ``shield_`` info keys of vehicle ``i`` in world ``b`` from the diagnostics of
    :meth:`~unicycle_env.world.World.shield_actions`."""
    arrays = shield_arrays(diag["u"], diag["u_nominal"], diag["active"], diag["diagnostics"],
                           diag["nearest"])
    return vehicle_rows(arrays, b, (i,))[0]


class ShieldWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Gymnasium wrapper: a safety filter between the policy and the ego vehicle.

    Args:
        env: the env (see below).
        shield: the filter (:func:`safety.base.make_filter`; default the paper's law). It
            becomes the world's filter, so the scenario's other shielding vehicles use it too.

    Wraps :class:`unicycle_env.envs.single.TrackingEnv`, possibly under other wrappers that keep
    ``unwrapped`` and pass actions through unchanged (``TimeLimit``, ``OrderEnforcing``,
    observation and reward wrappers, …). A wrapper that transforms actions
    (``gymnasium.ActionWrapper``) between the shield and the env is refused with ``ValueError``:
    the shield would act on actions the env never sees (put the shield inside it). Over other
    wrappers the filter runs twice per step — for the ego here, then for the scenario's other
    shielding vehicles inside the env's step — each time on the inputs the env's own step
    would give it. An env that already has a filter is refused. Actions are
    validated like the env's own (NaN, inf or a wrong shape raise ``ValueError``; out-of-box
    values are clipped). ``info["saturated"]`` also reports a shield request beyond ±M.
    """

    def __init__(self, env: gym.Env, shield="avoidance"):
        # recorded, so that env.spec can make the wrapped env again (Gymnasium's check_env)
        gym.utils.RecordConstructorArgs.__init__(self, shield=shield)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not hasattr(base, "world") or not hasattr(base, "torque_mask"):
            raise ValueError(f"ShieldWrapper needs a unicycle_env TrackingEnv, got {base!r}")
        chosen = make_filter(shield)
        if is_no_filter(chosen):
            raise ValueError("ShieldWrapper needs a filter, got 'none' (do not wrap instead)")
        if getattr(base, "shielded", False) or getattr(base, "_wrapped_shield", False):
            raise ValueError(f"ShieldWrapper: the env already has a safety filter "
                             f"({base.world.filter.name!r}, made with shield=... or another "
                             "ShieldWrapper); make it with the filter you want instead")
        self._on = np.zeros(base.world.N, dtype=bool)
        self._on[0] = True
        layer = env
        while isinstance(layer, gym.Wrapper):
            if isinstance(layer, gym.ActionWrapper):
                raise ValueError(
                    f"ShieldWrapper cannot sit above {type(layer).__name__}, which changes "
                    "actions: the shield must see the env's own actions (wrap the env with "
                    "ShieldWrapper first, or use gym.make(..., shield=True))")
            layer = layer.env
        base.world.set_filter(chosen)
        base.world.check_shield_period(self._on)  # k·control_dt <= 1 (safety.design)
        # The shield inside the one world step, unless other wrappers or an overridden step
        # sit in between (then: shield the action on the world, and step the env with it).
        # Inside, the env's own step is shielded too (env.unwrapped.step cannot bypass it).
        self._inside = env is base and _own_step(base)
        if self._inside:
            base._ego_shield = True
        else:  # the fallback path: a second ShieldWrapper would filter twice
            base._wrapped_shield = True
            # The ego is filtered here and the others in the env's step: each call must count
            # the other side as shielding (a cooperative filter reads it).
            base.world.cooperating = self._on | base._shields[False]

    def step(self, action):
        base = self.env.unwrapped
        if self._inside:
            return base.shielded_step(action, shield=True)
        w = base.world
        a = check_action(action, (2,))
        # The other vehicles' actions as the env's step gives them (law (10)), so that the
        # filter sees the same inputs on both paths.
        full = np.zeros((1, w.N, 2))
        bg = getattr(base, "_background", None)
        if bg is not None and bg.any():
            full[0, bg] = w.tracking_actions()[0, bg]
        full[0, 0] = a
        shielded, diag = w.shield_actions(full, self._on, base.torque_mask)
        obs, reward, terminated, truncated, info = self.env.step(
            np.clip(shielded[0, 0], -1.0, 1.0))
        put_shield_info(info, shield_info(diag, 0, 0))
        _report_request(info, diag, w, 0, 0)
        return obs, reward, terminated, truncated, info


def _report_request(info: dict, diag: dict, w, b: int, i: int) -> None:
    """Put the shield's torque request of vehicle ``i`` in world ``b`` into ``info``
    (``requested_torques``, and ``saturated`` when beyond ±M): the clipped action the env is
    stepped with hides it."""
    req = diag.get("requested_torques")
    if req is None or np.isnan(req[b, i]).any():
        return
    info["requested_torques"] = req[b, i].copy()
    if np.any(np.abs(req[b, i]) > float(np.atleast_1d(w.params.M)[i])):
        info["saturated"] = np.array(True)  # the type of every flag (envs.common.vehicle_rows)


class ShieldParallelWrapper(BaseParallelWrapper):
    """PettingZoo parallel wrapper: a safety filter for a chosen set of agents.

    Args:
        env: a :class:`unicycle_env.envs.multi.MultiTrackingEnv`.
        shield: the filter (:func:`safety.base.make_filter`; default the paper's law).
        shielded_agents: the agents that shield: ``None`` (all, the default), one agent name
            (``"robot_0"``) or a set, frozenset, list or tuple of names (a subset is the
            non-cooperative case). Other types raise ``TypeError``, unknown names
            ``ValueError`` listing the agents.
    """

    def __init__(self, env, shield="avoidance", shielded_agents=None):
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "world") or not hasattr(base, "possible_agents") or isinstance(
                env, AECEnv):
            raise ValueError(f"ShieldParallelWrapper needs a parallel MultiTrackingEnv (not the "
                             f"AEC form), got {env!r}")
        names = list(base.possible_agents)
        chosen = make_filter(shield)
        if is_no_filter(chosen):
            raise ValueError("ShieldParallelWrapper needs a filter, got 'none' (do not wrap "
                             "instead)")
        if (getattr(base, "_shield_on", None) is not None
                or getattr(base, "_wrapped_shield", False)):
            raise ValueError(f"ShieldParallelWrapper: the env already has a safety filter "
                             f"({base.world.filter.name!r}, made with shield=... or another "
                             "ShieldParallelWrapper); make it with the filter and "
                             "shielded_agents you want instead")
        self._on = agent_mask(shielded_agents, names)
        self.shielded_agents = frozenset(n for n, on in zip(names, self._on, strict=True) if on)
        base.world.set_filter(chosen)
        base.world.check_shield_period(self._on)  # k·control_dt <= 1 (safety.design)
        self._inside = env is base and _own_step(base)
        if self._inside:  # the env's own step shields these agents too
            base._shield_on = self._on
        else:
            base._wrapped_shield = True
        self.metadata = base.metadata
        self.possible_agents = names
        self.observation_spaces = base.observation_spaces
        self.action_spaces = base.action_spaces

    @property
    def agents(self):
        return self.env.agents

    @property
    def render_mode(self):
        return self.env.render_mode

    def step(self, actions):
        base = self.env.unwrapped
        if self._inside:  # the shield inside the one world step (see ShieldWrapper)
            return base.shielded_step(actions, self._on)
        arr = base.validate_actions(actions)
        shielded, diag = base.world.shield_actions(arr, self._on, base.torque_mask)
        shielded = np.clip(shielded, -1.0, 1.0)
        names = list(base.agents)
        obs, rewards, terms, truncs, infos = self.env.step(
            {a: shielded[0, base.possible_agents.index(a)] for a in names})
        for a in names:
            i = base.possible_agents.index(a)
            put_shield_info(infos[a], shield_info(diag, 0, i))
            _report_request(infos[a], diag, base.world, 0, i)
        return obs, rewards, terms, truncs, infos
