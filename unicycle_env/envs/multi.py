"""PettingZoo multi-agent env: N torque-limited unicycles, each with its own sensing and shield."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper

from unicycle_env.safety.base import NoFilter, SafetyFilter, ShieldSpec

from ..actions import check_action
from ..scenarios.base import ScenarioFamily
from ..world import RewardWeights, World, scenario_flags, who_shields
from ..world.columns import vehicle_infos, vehicle_steps
from ..world.observations import ObservationLayout
from ..world.shielding import Shielding
from ._checks import ResetNeeded, check_count, check_options, check_seed, reward_options
from .common import RenderingMixin, agent_mask, check_info_format, use_filter

if TYPE_CHECKING:
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

__all__ = ["MultiTrackingEnv", "CheckedParallelToAEC", "global_state", "parallel_env", "raw_env",
           "env"]


class MultiTrackingEnv(RenderingMixin, ParallelEnv):
    """N vehicles ``robot_0 … robot_{N-1}`` tracking their references among each other.

    Every agent has the observation, action, reward and info of
    :class:`unicycle_env.envs.single.TrackingEnv` (see its tables), computed from its own
    sensing. ``state()`` is the global state for centralised critics: all vehicles' states
    ``[x, y, φ, v, ω]`` [m, m, rad, m/s, rad/s], their tracking errors [m], the obstacle and mover
    centres [m] and the time [s].

    Episode end: when any body touches another, a front point leaves the arena, or a vehicle
    over-speeds, every agent terminates (the world ends); at ``max_steps`` (default: the
    scenario's duration / control_dt) every agent is truncated. After the end, before the first
    ``reset()`` and after ``close()``, ``step()`` raises
    :class:`~unicycle_env.envs._checks.ResetNeeded` (a ``gymnasium.error.ResetNeeded`` and a
    ``ValueError``) until ``reset()``.

    Reset: ``seed`` an int >= 0 or None (``TypeError`` for other types, ``ValueError`` if
    negative); ``options`` None or a dict (``TypeError`` otherwise). The env takes no option
    keys but ignores unknown ones: PettingZoo's own API tests pass ``{"options": 1}``.

    Arguments: ``scenario`` (name or object) with its options as keywords (for example
    ``parallel_env(scenario="crossing", n_agents=4, shield=True)``), ``shield`` (the safety
    filter, :func:`unicycle_env.safety.base.make_filter`: default ``False``/``"none"`` as in
    ``Tracking-v0``; ``True``/``"avoidance"`` is the paper's law; any registered name or a
    :class:`unicycle_env.safety.SafetyFilter` instance), ``shielded_agents`` (``None``: the
    scenario's shielding vehicles, :mod:`unicycle_env.world.shielding` — every agent of the
    generators, vehicle 1 alone in ``paper-experiment1``; one agent name or a set/list/tuple of
    names: the non-cooperative case), ``action_type``,
    ``n_neighbours``,
    ``control_dt`` [s], ``substeps``, ``rule``, ``reward_weights`` (a
    :class:`~unicycle_env.world.RewardWeights` or a dict of some of its names),
    ``constrained`` (as for ``TrackingEnv``), ``max_steps``,
    ``max_cycles`` (PettingZoo's name for ``max_steps``: every agent is truncated after that
    many parallel steps), ``render_mode``, ``info_format`` (``"flat"``, default, or
    ``"nested"``: see the Info section of ``TrackingEnv``). Unknown options raise
    :class:`~unicycle_env.errors.OptionError` (a ``TypeError`` and a ``ValueError``), invalid
    ones ``ValueError``, wrong types ``TypeError``.
    """

    metadata = {"name": "unicycle_multi_v0", "render_modes": ["human", "rgb_array"],
                "render_fps": 50, "is_parallelizable": True}

    def __init__(self, scenario: str | ScenarioFamily = "crossing", *,
                 action_type: str = "acceleration", n_neighbours: int = 4,
                 control_dt: float = 0.02, substeps: int = 4, rule: str = "most_urgent",
                 reward_weights: RewardWeights | Mapping[str, float] | None = None,
                 constrained: bool = False,
                 max_steps: int | None = None, max_cycles: int | None = None,
                 render_mode: str | None = None, shield: ShieldSpec = False,
                 shielded_agents: str | Iterable[str] | None = None,
                 info_format: str = "flat", **scenario_options: Any) -> None:
        self.info_format = check_info_format(info_format)
        self.scenario = self._check_options(action_type, render_mode, scenario,
                                            scenario_options)
        flags = scenario_flags(self.scenario)
        n = len(flags)
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        if isinstance(shield, (set, frozenset, list, tuple)) or (
                isinstance(shield, str) and shield in self.possible_agents):
            raise TypeError(f"shield={shield!r} names agents; the filter is shield=... and the "
                            f"agents that run it are shielded_agents={shield!r}")
        mask = (None if shielded_agents is None
                else agent_mask(shielded_agents, self.possible_agents))
        # Who shields: the rule of unicycle_env.world.shielding, as every entry point (the
        # scenario's shielding vehicles unless shielded_agents names others).
        shielding = who_shields(flags, shield, np.ones(n, bool), mask)
        self.world = World(self.scenario, 1, control_dt=control_dt, substeps=substeps,
                           shield=shielding.filter, shielded_agents=shielding.on, rule=rule,
                           **reward_options(constrained, reward_weights))
        self.action_type = action_type
        torque = np.full(n, action_type == "wheel_torque")
        torque.flags.writeable = False
        self._torque = torque
        self.layout = ObservationLayout(self.world, n_neighbours)
        self.observation_spaces = {
            a: gym.spaces.Box(self.layout.low[i], self.layout.high[i], dtype=np.float32)
            for i, a in enumerate(self.possible_agents)}
        self.action_spaces = {a: gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
                              for a in self.possible_agents}
        W = self.world.bounds["arena"]
        big = 1e3
        self.state_space = gym.spaces.Box(-big - 4 * W, big + 4 * W,
                                          (7 * n + 2 * (self.world.M + self.world.P) + 1,),
                                          dtype=np.float32)
        if max_cycles is not None:  # PettingZoo's name for it
            max_cycles = check_count("max_cycles", max_cycles)
            if max_steps is not None and check_count("max_steps", max_steps) != max_cycles:
                raise ValueError(f"max_cycles={max_cycles} and max_steps={max_steps} disagree; "
                                 "give one (max_cycles is PettingZoo's name for max_steps)")
            max_steps = max_cycles
        if max_steps is None:
            max_steps = int(round(self.world.template.duration / self.world.dt))
        self.max_steps = check_count("max_steps", max_steps)
        self.max_cycles = self.max_steps
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / control_dt))}
        self._renderer = None
        self._steps = 0
        self.agents: list[str] = []
        self._live: frozenset = frozenset()  # self.agents as a set (the action dict's check)
        self._rng = np.random.default_rng()
        self._stopped: str | None = "before reset()"  # why step() is refused (None: it is not)
        self._all = tuple(range(n))
        self._action_buffer = np.zeros((1, n, 2))
        self._use(shielding)

    def _use(self, shielding: Shielding) -> None:
        """Step with the shielding of :func:`~unicycle_env.world.who_shields` (switches made
        once)."""
        self._switches = self.world.switches(torque=self._torque,
                                             shielded=shielding.flags(shielding.learners_shield))
        self._shielding = shielding  # (after the switches: they may refuse)

    def set_safety_filter(self, shield: ShieldSpec,
                          shielded_agents: str | Iterable[str] | None = None) -> None:
        """Give the agents the filter ``shield`` (:func:`unicycle_env.safety.base.make_filter`):
        those of ``shielded_agents`` (names; None: the scenario's shielding vehicles), inside this
        env's own step (what :class:`~unicycle_env.envs.shield.ShieldParallelWrapper` does)."""
        mask = (None if shielded_agents is None
                else agent_mask(shielded_agents, self.possible_agents))
        shielding = who_shields(scenario_flags(self.scenario), shield,
                                np.ones(self.world.N, bool), mask)
        use_filter(self, shielding)

    @property
    def torque_mask(self) -> np.ndarray:
        """``(N,)`` the vehicles that act in wheel torques (read-only)."""
        return self._torque

    def observation_space(self, agent: str) -> gym.spaces.Box:
        """The observation space of ``agent`` (its own bounds)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gym.spaces.Box:
        """The action space of ``agent``: ``[-1, 1]²``."""
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None,
              ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode (every agent live): a new sample of the scenario from the env's
        generator (re-seeded by ``seed``); returns the observations and infos by agent."""
        seed = check_seed(seed)
        check_options(options, where="MultiTrackingEnv.reset()", check_keys=False)
        if seed is not None or not hasattr(self, "_seeded"):
            self._rng = np.random.default_rng(seed)
            self._seeded = True
        self.world.reset(self._rng)
        self.agents = list(self.possible_agents)
        self._live = frozenset(self.agents)
        self._steps = 0
        self._stopped = None
        if self._renderer is not None:
            self._renderer.reset()
        obs = self.layout.build()[0]
        infos = vehicle_infos(self.world.idle_output(), 0, self._all, self.info_format)
        return ({a: obs[i] for i, a in enumerate(self.agents)},
                dict(zip(self.agents, infos, strict=True)))

    def validate_actions(self, actions: dict, clip: bool = True) -> np.ndarray:
        """``(1, N, 2)`` float64 actions from a dict, clipped to ``[-1, 1]`` (``clip=False``:
        unclipped, for the world step, which clips: then possibly the env's own buffer,
        overwritten at the next call); ValueError for missing, extra or dead agents, a wrong
        shape, dtype or a non-finite value (naming the agent), and
        :class:`~unicycle_env.envs._checks.ResetNeeded` when no episode runs."""
        if self._stopped is not None:
            raise ResetNeeded(f"step() called {self._stopped}; call reset() to start an episode")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict of agent name -> action, got "
                             f"{type(actions).__name__}")
        if actions.keys() != self._live:
            missing = [a for a in self.agents if a not in actions]
            extra = [a for a in actions if a not in self.agents]
            raise ValueError(f"actions must have exactly the live agents {self.agents}; "
                             f"missing {missing}, unknown or dead {extra}")
        buf = self._action_buffer  # the common case: float arrays of shape (2,), all finite
        for i, a in enumerate(self.possible_agents):
            v = actions[a]
            if type(v) is not np.ndarray or v.shape != (2,) or v.dtype.kind != "f":
                break
            buf[0, i] = v
        else:
            if all(map(math.isfinite, buf.ravel().tolist())):
                return np.clip(buf, -1.0, 1.0) if clip else buf
        arr = np.zeros((1, self.world.N, 2))
        for i, a in enumerate(self.possible_agents):  # one by one, to name the bad one
            arr[0, i] = check_action(actions[a], (2,), name=f"actions[{a!r}]", clip=clip)
        return arr

    @property
    def shielded_agents(self) -> frozenset:
        """The agents whose actions pass through the world's safety filter in :meth:`step`."""
        sh = self._shielding
        on = sh.on if sh.learners_shield else np.zeros(self.world.N, dtype=bool)
        return frozenset(a for a, f in zip(self.possible_agents, on, strict=True) if f)

    @property
    def safety_filter(self) -> SafetyFilter:
        """The :class:`unicycle_env.safety.SafetyFilter` of the shielded agents (``NoFilter`` if
        none)."""
        return self.world.filter if self._shielding.learners_shield else NoFilter()

    def step(self, actions: dict[str, ArrayLike]) -> tuple[
            dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool],
            dict[str, dict[str, Any]]]:
        """One control period with every live agent's action in ``[-1, 1]²`` (clipped):
        observations, rewards, terminations, truncations and infos by agent."""
        w = self.world
        action = self.validate_actions(actions, clip=False)  # the world clips
        out = w.advance(action, self._rng, self._switches, self.layout)
        assert out.obs is not None  # (the step was given the layout)
        vehicle_rewards, terminal = vehicle_steps(out, 0, self._all)
        vehicle_info = vehicle_infos(out, 0, self._all, self.info_format)
        self._steps += 1
        done = any(terminal)
        trunc = self._steps >= self.max_steps
        names = self.agents
        observations = dict(zip(names, out.obs[0], strict=True))
        rewards = dict(zip(names, vehicle_rewards, strict=True))
        terminations = dict.fromkeys(names, done)
        truncations = dict.fromkeys(names, trunc and not done)
        infos = dict(zip(names, vehicle_info, strict=True))
        if done or trunc:
            self.agents = []
            self._live = frozenset()
            self._stopped = ("after the episode terminated" if done else
                             "after the episode was truncated (max_steps)")
        if self.render_mode == "human":
            self.render()
        elif self._renderer is not None:
            self._renderer.record()
        return observations, rewards, terminations, truncations, infos

    def close(self) -> None:
        """Release the renderer; ``step()`` is refused until the next ``reset()``."""
        super().close()
        self._stopped = "after close()"

    def state(self) -> np.ndarray:
        """The global state of the world (:func:`global_state`)."""
        return global_state(self.world)[0]



def global_state(w: World) -> np.ndarray:
    """``(B, 7N + 2(M + P) + 1)`` float32 global state of each world: every vehicle's state
    ``[x, y, φ, v, ω]`` [m, m, rad, m/s, rad/s], their tracking errors z − z^d [m], the obstacle
    and mover centres [m] and the time [s] (``MultiTrackingEnv.state()``)."""
    B = w.B
    err = w.front_points() - w.references()[0]
    pos = w.entity_positions()[:, w.N:]
    return np.concatenate([w.state.reshape(B, -1), err.reshape(B, -1), pos.reshape(B, -1),
                           np.asarray(w.t, dtype=float).reshape(B, 1)], axis=1).astype(
                               np.float32)


class CheckedParallelToAEC(parallel_to_aec_wrapper):
    """PettingZoo's ``parallel_to_aec_wrapper`` that validates each action when its agent
    gives it (:func:`unicycle_env.actions.check_action`: ``ValueError`` naming the agent for NaN,
    inf, a wrong shape or dtype), not when the last agent's turn steps the parallel env."""

    def step(self, action: ArrayLike) -> None:
        """The action of the agent whose turn it is, validated now (if it is live)."""
        agent = getattr(self, "agent_selection", None)
        if agent is None:
            raise ResetNeeded("step() called before reset(); call reset() to start an episode")
        live = not (self.terminations.get(agent, True) or self.truncations.get(agent, True))
        if live:
            action = check_action(action, (2,), name=f"action of agent {agent!r}")
        super().step(action)


def parallel_env(**kwargs: Any) -> MultiTrackingEnv:
    """The parallel env :class:`MultiTrackingEnv` (see its arguments: ``shield`` is the
    safety filter, default ``"none"``, and ``shielded_agents`` the agents that run it)."""
    return MultiTrackingEnv(**kwargs)


def raw_env(**kwargs: Any) -> CheckedParallelToAEC:
    """The AEC form of :func:`parallel_env` without the order-enforcing wrapper (each action
    is validated at its agent's turn, :class:`CheckedParallelToAEC`)."""
    return CheckedParallelToAEC(parallel_env(**kwargs))


def env(**kwargs: Any) -> OrderEnforcingWrapper:
    """The AEC form of :func:`parallel_env`, order-enforced (agents act in turn, each action
    is validated at its agent's turn, the world steps when all have acted)."""
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

    return OrderEnforcingWrapper(raw_env(**kwargs))
