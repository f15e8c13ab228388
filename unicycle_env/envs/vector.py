"""Native Gymnasium vector env: B tracking tasks stepped as one batched world.

``gymnasium.make_vec("unicycle_env/Tracking-v0", num_envs=B,
vectorization_mode="vector_entry_point")`` returns a :class:`TrackingVectorEnv`: the same task
as :class:`~unicycle_env.envs.single.TrackingEnv` (ego = vehicle 0 of each world, the other
vehicles run law (10) with their scenario shields), the same observation and reward, but all
B worlds live in one :class:`~unicycle_env.world.World`, so a step is one set of array
operations. With ``shield=True`` the ego's shield is :meth:`World.shield_actions`, the function
behind :class:`unicycle_env.envs.shield.ShieldWrapper`.

Parameter sharing. With ``agents="all"`` every vehicle of every world is a sub-env
(``num_envs`` worlds give ``num_envs × N`` sub-envs, world-major: sub-env ``b·N + i`` is
vehicle i of world b), each with the observation, reward and shield of the PettingZoo env
:class:`~unicycle_env.envs.multi.MultiTrackingEnv`; a world ends for all its vehicles at once
(contact, arena, over-speed, or the time limit), as in the PettingZoo env. This is the form
that multi-agent training with one shared policy uses (``unicycle_env.train.sb3``).

Autoreset (``autoreset_mode``, Gymnasium 1.x's :class:`~gymnasium.vector.AutoresetMode`, the
enum or its name or value; also ``env.autoreset_mode`` and ``metadata["autoreset_mode"]``):

* ``NEXT_STEP`` (default): when a sub-env ends (terminated or truncated) at step t, the step
  t + 1 ignores its action, resets it and returns its first observation with reward 0 and both
  flags False.
* ``SAME_STEP``: the step that ends it resets it and returns the new episode's first
  observation; the last one is ``infos["final_obs"]`` (an object array, ``None`` for the others,
  mask ``infos["_final_obs"]``) and its infos ``infos["final_info"]`` (with ``_key`` masks;
  mask ``infos["_final_info"]``).
* ``DISABLED``: nothing resets by itself; stepping while a sub-env has ended raises
  ``ValueError`` until ``reset(options={"reset_mask": mask})`` (a bool array of ``num_envs``)
  resets the worlds it names (with ``agents="all"`` every vehicle of a world or none).

The three play the same episodes (tested). The time limit (``max_episode_steps``, from the
registration) truncates inside the vector env. ``render()`` (``render_mode="rgb_array"``) draws
world 0 as the single env does.

Seeding, as Gymnasium's ``SyncVectorEnv``: every world has its own generator, and
``reset(seed=s)`` seeds world b with ``s + b`` (a list seeds world b with the seed of its first
sub-env, ``seed[b·n_learners]``), so world b of a vector env equals
``gym.make("unicycle_env/Tracking-v0", ...)`` reset with seed ``s + b`` — step for step, across
autoresets (tested). The world of an ended sub-env is stepped once more inside the batch at the
autoreset step; its generator is restored before it is reset, so the extra step changes
nothing.

Reset arguments. ``seed``: None, an int >= 0, or — Gymnasium's per-sub-env form (as
``SyncVectorEnv`` takes it) — a list or tuple of ``num_envs`` ints >= 0; ``TypeError`` for other
types, ``ValueError`` for negative seeds or another length. ``options``: None or a dict
(``TypeError`` otherwise) whose only key may be ``reset_mask`` (``ValueError`` for others):
only the worlds it names are reset (and seeded, when a seed is given).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from numpy.typing import ArrayLike

from unicycle_env.safety.base import ShieldSpec

from ..actions import ACTION_TYPES, check_action
from ..scenarios import make_scenario
from ..scenarios.base import ScenarioFamily
from ..world import RewardWeights, World, scenario_flags, who_shields
from ..world.columns import StepOutput, info_arrays
from ..world.observations import ObservationLayout
from ._checks import check_count, check_options, check_seed, reward_options
from .common import RenderingMixin

__all__ = ["TrackingVectorEnv", "AGENT_MODES"]

AGENT_MODES = ("ego", "all")


class TrackingVectorEnv(VectorEnv):
    """B copies of ``Tracking-v0`` (or of the multi-agent task) in one batched world (see the
    module docstring).

    Args:
        num_envs: the number of worlds B.
        agents: ``"ego"`` (vehicle 0 learns, the others run law (10); ``num_envs`` sub-envs) or
            ``"all"`` (every vehicle is a sub-env; ``num_envs × N`` sub-envs).
        shield: the learning vehicles' safety filter (:func:`unicycle_env.safety.base.make_filter`;
            default ``False``/``"none"``, as the single and multi envs); the scenario's other
            vehicles shield with it too, or with the paper's law when it is ``"none"``.

        termination_penalty: a training option (default False: the rewards of the single
            and multi envs). When True, a sub-env whose episode *terminates* (contact, arena,
            over-speed; not the time limit) also gets ``−w_tracking·‖z − z^d‖·S`` with S the
            steps left to ``max_episode_steps`` discounted by ``termination_discount`` γ
            (``S = Σ_{k<left} γ^k``; γ = 1, the default, counts them): ending an episode early
            cannot shorten the tracking penalty — without it a policy learns to leave the
            arena. Give the learner's discount as γ for the same incentive at a tenth of the
            size (long episodes). Needs ``max_episode_steps``.

    The other arguments are those of :class:`~unicycle_env.envs.single.TrackingEnv`
    (``constrained`` included).
    Infos are dicts of arrays with Gymnasium's ``_key`` masks, the keys of
    :func:`~unicycle_env.world.columns.info_arrays` (those of the single env's infos: ``cost``,
    ``min_distance`` [m], ``tracking_error`` [m], ``shield_active``, ``wheel_torques`` [N m],
    one ``reward_<term>`` per named reward term, one ``shield_<name>`` per diagnostic of the
    filter, ...), the same at reset and at every step.
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}
    single_observation_space: gym.spaces.Box
    single_action_space: gym.spaces.Box

    def __init__(self, num_envs: int = 1, scenario: str | ScenarioFamily = "paper-example1", *,
                 agents: str = "ego", shield: ShieldSpec = False,
                 action_type: str = "acceleration", n_neighbours: int = 4,
                 control_dt: float = 0.02, substeps: int = 4, rule: str = "most_urgent",
                 reward_weights: RewardWeights | Mapping[str, float] | None = None,
                 constrained: bool = False,
                 max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 render_mode: str | None = None, termination_penalty: bool = False,
                 termination_discount: float = 1.0, info_format: str = "flat",
                 **scenario_options: Any) -> None:
        if info_format != "flat":
            raise ValueError(f"info_format must be 'flat' for the vector env (its infos are "
                             f"arrays per key), got {info_format!r}")
        num_envs = check_count("num_envs", num_envs)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode,
                         "render_fps": int(round(1.0 / control_dt))}
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        self.render_mode = render_mode
        self._renderer = None
        if agents not in AGENT_MODES:
            raise ValueError(f"agents must be one of {AGENT_MODES}, got {agents!r}")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")
        if max_episode_steps is not None:
            max_episode_steps = check_count("max_episode_steps", max_episode_steps)
        self.scenario = make_scenario(scenario, **scenario_options)
        self.n_worlds = int(num_envs)
        flags = scenario_flags(self.scenario)
        learners = np.arange(len(flags)) if agents == "all" else np.array([0])
        is_learner = np.isin(np.arange(len(flags)), learners)
        # Who shields: the rule of unicycle_env.world.shielding, as every entry point.
        shielding = who_shields(flags, shield, is_learner)
        self.world = World(self.scenario, self.n_worlds, control_dt=control_dt,
                           substeps=substeps, shield=shielding.filter,
                           shielded_agents=shielding.on, rule=rule,
                           **reward_options(constrained, reward_weights))
        N = self.world.N
        self.agents = agents
        self.learners = learners
        self.n_learners = len(self.learners)
        self.num_envs = self.n_worlds * self.n_learners
        self.shield = shielding.learners_shield
        self.safety_filter = shielding.chosen
        self.action_type = action_type
        self.layout = ObservationLayout(self.world, n_neighbours)
        low = self.layout.low[self.learners].min(axis=0)
        high = self.layout.high[self.learners].max(axis=0)
        self.single_observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space,
                                                         self.num_envs)
        torque = is_learner & (action_type == "wheel_torque")
        torque.flags.writeable = False
        self.torque_mask = torque
        """``(N,)`` the vehicles that act in wheel torques (read-only)."""
        self._switches = self.world.switches(torque=torque,
                                             shielded=shielding.flags(self.shield),
                                             background=~is_learner)
        # The learners as a slice when they are consecutive (views instead of copies).
        lo = int(self.learners[0])
        self._L = (slice(lo, lo + self.n_learners)
                   if np.array_equal(self.learners, np.arange(lo, lo + self.n_learners))
                   else self.learners)
        self.max_episode_steps = max_episode_steps
        self.set_termination_penalty(termination_penalty, termination_discount)
        self._steps = np.zeros(self.n_worlds, dtype=np.int64)
        self._autoreset = np.zeros(self.n_worlds, dtype=bool)
        self._ended = np.zeros(self.n_worlds, dtype=bool)  # DISABLED: ended, not yet reset
        self._rng = [np.random.default_rng() for _ in range(self.n_worlds)]
        self._actions = np.zeros((self.n_worlds, N, 2))

    # --- the core, without autoreset (also used by unicycle_env.train.sb3) -----------------
    def observe(self) -> np.ndarray:
        """``(num_envs, D)`` observations of the learning vehicles now."""
        obs = self.layout.build()[:, self._L]
        return obs.reshape(self.num_envs, -1)

    def per_env(self, world_values: ArrayLike) -> np.ndarray:
        """Repeat per-world values ``(B,)`` for every sub-env ``(num_envs,)``."""
        return np.repeat(world_values, self.n_learners)

    @property
    def rng_state(self) -> list[Mapping[str, Any]]:
        """The worlds' generator states (``bit_generator.state``, one per world): what a
        checkpoint saves to resume the same episodes."""
        return [g.bit_generator.state for g in self._rng]

    @rng_state.setter
    def rng_state(self, states: Sequence[Mapping[str, Any]]) -> None:
        if not isinstance(states, (list, tuple)) or len(states) != self.n_worlds:
            raise ValueError(f"rng_state must be a list of n_worlds = {self.n_worlds} generator "
                             f"states, got {type(states).__name__}")
        for g, st in zip(self._rng, states, strict=True):
            g.bit_generator.state = st

    def reset_worlds(self, idx: np.ndarray | Sequence[int]) -> None:
        """Start new episodes in worlds ``idx``, each from its own generator."""
        self.world.reset(self._rng, idx)
        self._steps[idx] = 0

    def set_elapsed_steps(self, steps: ArrayLike) -> None:
        """Set the control periods each world's current episode has run ``(n_worlds,)`` ints in
        ``[0, max_episode_steps)``: what the time limit and the termination penalty count. A
        trainer staggers its first episodes with it, so that its rollouts, which otherwise see
        every world in the same phase of an episode, see all phases at once
        (:class:`unicycle_env.train.sb3.SB3VecEnv`)."""
        steps = np.asarray(steps)
        limit = self.max_episode_steps
        if steps.shape != (self.n_worlds,) or steps.dtype.kind not in "iu" or (
                steps < 0).any() or (limit is not None and (steps >= limit).any()):
            raise ValueError(f"steps must be {self.n_worlds} ints in [0, max_episode_steps = "
                             f"{limit}), got {steps!r}")
        self._steps[:] = steps

    def advance(self, actions: ArrayLike, info_keys: Iterable[str] | None = None,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Step every world once, no autoreset: ``(obs, reward, terminated, truncated,
        infos)`` per sub-env, infos a dict of arrays (no masks; only ``info_keys`` when
        given)."""
        a = check_action(actions, (self.num_envs, 2), name="actions", clip=False)
        w = self.world
        self._actions[:, self._L] = a.reshape(self.n_worlds, self.n_learners, 2)
        out = w.advance(self._actions, self._rng, self._switches, self.layout)  # + observe
        L = self._L
        reward = out.reward[:, L].reshape(-1)
        flags = out.terminated
        ended = flags.any(axis=1) if self.agents == "all" else flags[:, 0]
        self._steps += 1
        if self.termination_penalty and ended.any():
            assert self.max_episode_steps is not None  # (the penalty needs it: checked when set)
            left = np.where(ended, self.max_episode_steps - self._steps, 0)[:, None]
            g = self.termination_discount
            steps = left if g == 1.0 else (1.0 - g ** left) / (1.0 - g)
            reward = reward - (w.weights.tracking * steps * out["tracking_error"][:, L]).reshape(-1)
        truncated = np.zeros(self.n_worlds, dtype=bool)
        if self.max_episode_steps is not None:
            truncated = (self._steps >= self.max_episode_steps) & ~ended
        assert out.obs is not None  # (the step was given the layout)
        return (out.obs[:, L].reshape(self.num_envs, -1), reward.astype(np.float64),
                self.per_env(ended),
                self.per_env(truncated), self.sub_env_infos(out, info_keys))

    def set_termination_penalty(self, on: bool, discount: float = 1.0) -> None:
        """Switch the training reward ``termination_penalty`` (see the class docstring) with
        its discount γ in (0, 1]; ``TypeError``/``ValueError`` naming the argument."""
        if not isinstance(on, bool):
            raise TypeError(f"termination_penalty must be a bool, got {on!r}")
        if isinstance(discount, bool) or not isinstance(discount, (int, float)) or not (
                0.0 < discount <= 1.0):
            raise ValueError(f"termination_discount must be a number in (0, 1], got "
                             f"{discount!r}")
        if on and self.max_episode_steps is None:
            raise ValueError("termination_penalty=True needs max_episode_steps (the steps left "
                             "are counted to it)")
        self.termination_penalty, self.termination_discount = on, float(discount)

    def sub_env_infos(self, out: StepOutput,
                      keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """The flat infos of :func:`~unicycle_env.world.columns.info_arrays` per sub-env:
        ``(num_envs,)`` arrays, ``(num_envs, 2)`` for the 2-vectors (no masks; only ``keys``
        when given)."""
        L = self._L
        arrays = info_arrays(out, keys)
        return {key: val[:, L].reshape(self.num_envs, *val.shape[2:])
                for key, val in arrays.items()}

    def _reset_infos(self) -> dict[str, np.ndarray]:
        """:meth:`sub_env_infos` at the current state (the start of an episode)."""
        return self.sub_env_infos(self.world.idle_output())

    def _with_reset_infos(self, infos: dict[str, np.ndarray],
                          slots: np.ndarray) -> dict[str, np.ndarray]:
        """``infos`` with the sub-envs ``slots`` (just reset) reporting their reset infos, as
        Gymnasium's vector envs do after an autoreset."""
        start = self._reset_infos()
        return {key: np.where(_column(slots, val), start[key], val) for key, val in infos.items()}

    # --- Gymnasium's VectorEnv -------------------------------------------------------------
    def _check_seed(self, seed: object) -> int | list[int] | None:
        """``seed`` as None, an int or a list of ints (see the module docstring)."""
        allowed = f"None, an int >= 0 or a list of num_envs = {self.num_envs} ints >= 0"
        if not isinstance(seed, (list, tuple)):
            try:
                return check_seed(seed)
            except (TypeError, ValueError) as exc:
                raise type(exc)(f"seed must be {allowed}, got {seed!r} "
                                f"({type(seed).__name__})") from None
        if len(seed) != self.num_envs:
            raise ValueError(f"seed must be {allowed}, got a {type(seed).__name__} of "
                             f"{len(seed)}")
        # The list is combined into one seed sequence, so every entry must be an int.
        return cast("list[int]", [check_seed(s, name=f"seed[{i}]", allow_none=False)  # (ints)
                                  for i, s in enumerate(seed)])

    def reset(self, *, seed: int | Sequence[int] | None = None,
              options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every world (or those of ``options["reset_mask"]``), seeded by ``seed`` (an
        int for all, world b then ``seed + b``, or one int per sub-env); returns the
        observations and the masked infos."""
        seed = self._check_seed(seed)
        options = check_options(options, ("reset_mask",), where="TrackingVectorEnv.reset()")
        worlds = (self._reset_worlds_of(options["reset_mask"]) if "reset_mask" in options
                  else np.arange(self.n_worlds))
        for b in worlds:
            if isinstance(seed, list):
                self._rng[b] = np.random.default_rng(seed[b * self.n_learners])
            elif seed is not None:
                self._rng[b] = np.random.default_rng(seed + b)
        self.reset_worlds(worlds)
        self._autoreset[worlds] = False
        self._ended[worlds] = False
        slots = np.zeros(self.n_worlds, dtype=bool)
        slots[worlds] = True
        return self.observe(), _masked(self._reset_infos(), self.per_env(slots))

    def _reset_worlds_of(self, mask: object) -> np.ndarray:
        """The worlds a Gymnasium ``reset_mask`` ``(num_envs,)`` of bools names: with
        ``agents="all"`` every vehicle of a world is in it or none (a world resets whole)."""
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
            raise TypeError(f"options['reset_mask'] must be a numpy array of bools, got "
                            f"{type(mask).__name__}")
        if mask.shape != (self.num_envs,):
            raise ValueError(f"options['reset_mask'] must have shape ({self.num_envs},), got "
                             f"{mask.shape}")
        per = mask.reshape(self.n_worlds, self.n_learners)
        if (per.any(axis=1) != per.all(axis=1)).any():
            raise ValueError("options['reset_mask'] must name every sub-env of a world or none: "
                             "the vehicles of one world reset together")
        if not per.any():
            raise ValueError("options['reset_mask'] must contain at least one True value")
        return np.flatnonzero(per[:, 0])

    def step(self, actions: ArrayLike,
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One control period of every world with the sub-envs' ``actions`` ``(num_envs, 2)``
        in ``[-1, 1]`` (clipped), autoreset by :attr:`autoreset_mode`: ``(obs, reward,
        terminated, truncated, infos)``."""
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            return self._step_next_step(actions)
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            raise ValueError(
                f"sub-env(s) {np.flatnonzero(self.per_env(self._ended)).tolist()} ended and "
                "autoreset_mode is DISABLED: reset them first, reset(options={'reset_mask': "
                "mask})")
        obs, reward, terminated, truncated, infos = self.advance(actions)
        ended = (terminated | truncated).reshape(self.n_worlds, self.n_learners).any(axis=1)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.any():
            slots = self.per_env(ended)
            final = np.full(self.num_envs, None, dtype=object)
            for k in np.flatnonzero(slots):
                final[k] = obs[k]
            final_info = _masked(infos, slots)
            self.reset_worlds(np.flatnonzero(ended))
            obs = self.observe()
            infos = _masked(self._with_reset_infos(infos, slots), np.ones(self.num_envs, bool))
            infos["final_obs"], infos["_final_obs"] = final, slots.copy()
            infos["final_info"], infos["_final_info"] = final_info, slots.copy()
            return obs, reward, terminated, truncated, infos
        self._ended = ended
        return obs, reward, terminated, truncated, _masked(infos, np.ones(self.num_envs, bool))

    def render(self) -> np.ndarray | None:  # type: ignore[override]  # (world 0's frame)
        """World 0 as an RGB array (``render_mode="rgb_array"``), drawn like the single env's;
        ``None`` with a warning without a render mode."""
        return RenderingMixin.render(self)  # type: ignore[arg-type]  # (it has world, _renderer)

    def _step_next_step(self, actions: ArrayLike,
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        restart = self._autoreset
        saved = {b: self._rng[b].bit_generator.state for b in np.flatnonzero(restart)}
        obs, reward, terminated, truncated, raw = self.advance(actions)
        if restart.any():
            for b, st in saved.items():  # the extra step of an ended world draws nothing
                self._rng[b].bit_generator.state = st
            self.reset_worlds(np.flatnonzero(restart))
            obs = self.observe()
            slots = self.per_env(restart)
            reward = np.where(slots, 0.0, reward)
            terminated = terminated & ~slots
            truncated = truncated & ~slots
        ended = (terminated | truncated).reshape(self.n_worlds, self.n_learners)
        self._autoreset = ended.any(axis=1)
        if restart.any():
            raw = self._with_reset_infos(raw, self.per_env(restart))
        return obs, reward, terminated, truncated, _masked(raw, np.ones(self.num_envs, bool))

    def close_extras(self, **kwargs: Any) -> None:
        """Close the renderer's window, if any."""
        RenderingMixin.close(self)  # type: ignore[arg-type]  # (it has _renderer)


def _column(mask: np.ndarray, val: np.ndarray) -> np.ndarray:
    """``(num_envs,)`` ``mask`` shaped to broadcast against ``val`` ``(num_envs, ...)``."""
    return mask.reshape(mask.shape + (1,) * (val.ndim - 1))


def _masked(infos: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, Any]:
    """Gymnasium's vector infos: each value where ``mask`` (else 0) and its ``_key`` mask."""
    out: dict[str, np.ndarray] = {}
    every = bool(mask.all())  # (then each value is a copy of itself: the same numbers)
    for key, val in infos.items():
        out[key] = (np.array(val) if every
                    else np.where(_column(mask, val), val, np.zeros_like(val)))
        out[f"_{key}"] = mask.copy()
    return out


def _autoreset_mode(mode: object) -> AutoresetMode:
    """``mode`` as an :class:`gymnasium.vector.AutoresetMode` (the enum, its value such as
    ``"SameStep"``, or its name such as ``"SAME_STEP"``); ``ValueError`` naming the allowed."""
    if isinstance(mode, AutoresetMode):
        return mode
    for m in AutoresetMode:
        if mode in (m.value, m.name):
            return m
    raise ValueError(f"autoreset_mode must be one of "
                     f"{', '.join(m.name for m in AutoresetMode)} (gymnasium.vector."
                     f"AutoresetMode), got {mode!r}")
