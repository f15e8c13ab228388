"""Native Gymnasium vector env: B tracking tasks stepped as one batched world.

``gymnasium.make_vec("unicycle_env/Tracking-v0", num_envs=B,
vectorization_mode="vector_entry_point")`` returns a :class:`TrackingVectorEnv`: the same task
as :class:`~unicycle_env.envs.single.TrackingEnv` (ego = vehicle 0 of each world, the other
vehicles run law (10) with their scenario shields), the same observation and reward, but all
B worlds live in one :class:`~unicycle_env.world.World`, so a step is one set of array
operations. With ``shield=True`` the ego's shield is :meth:`World.shield_actions`, the function
behind :class:`safety.shield.ShieldWrapper`.

Autoreset follows Gymnasium 1.x's default ``AutoresetMode.NEXT_STEP``: when a sub-env ends
(terminated or truncated) at step t, the step t + 1 ignores its action, resets it and returns
its first observation with reward 0 and both flags False. The time limit
(``max_episode_steps``, from the registration) truncates inside the vector env. All B worlds
draw from one RNG seeded by ``reset(seed=...)`` (an int seeds the batch; a list of ints is
combined into one seed sequence), so results depend on B and the seed, deterministically.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from ..actions import ACTION_TYPES
from ..observations import ObservationLayout
from ..scenarios import make_scenario
from ..world import RewardWeights, World
from .common import terminal_flags

__all__ = ["TrackingVectorEnv"]


class TrackingVectorEnv(VectorEnv):
    """B copies of ``Tracking-v0`` in one batched world (see the module docstring).

    Infos are dicts of arrays with Gymnasium's ``_key`` masks: ``cost``, ``min_distance`` [m],
    ``tracking_error`` [m], ``shield_active``, ``contact``, ``saturated`` and one
    ``reward_<term>`` per named reward term.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, scenario="paper-example1", *, shield: bool = False,
                 action_type: str = "acceleration", n_neighbours: int = 4,
                 control_dt: float = 0.02, substeps: int = 4, rule: str = "most_urgent",
                 reward_weights: RewardWeights | None = None,
                 max_episode_steps: int | None = None, **scenario_options: Any):
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")
        if not isinstance(shield, (bool, np.bool_)):
            raise ValueError(f"shield must be True or False, got {shield!r}")
        if max_episode_steps is not None and (int(max_episode_steps) != max_episode_steps
                                              or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be a positive integer or None, "
                             f"got {max_episode_steps!r}")
        self.scenario = make_scenario(scenario, **scenario_options)
        self.num_envs = int(num_envs)
        self.world = World(self.scenario, self.num_envs, control_dt=control_dt,
                           substeps=substeps, rule=rule, reward_weights=reward_weights)
        self.world.shield[0] = bool(shield)
        self.layout = ObservationLayout(self.world, n_neighbours)
        self.single_observation_space = gym.spaces.Box(self.layout.low[0], self.layout.high[0],
                                                       dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space,
                                                         self.num_envs)
        self.torque_mask = np.zeros(self.world.N, dtype=bool)
        self.torque_mask[0] = action_type == "wheel_torque"
        self.max_episode_steps = max_episode_steps
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._rng = np.random.default_rng()
        self._actions = np.zeros((self.num_envs, self.world.N, 2))

    def reset(self, *, seed=None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.world.reset(self._rng)
        self._steps[:] = 0
        self._autoreset[:] = False
        return self.layout.build()[:, 0], {}

    def step(self, actions):
        a = np.asarray(actions, dtype=float)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape {(self.num_envs, 2)}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("actions must be finite (no NaN or inf)")
        w = self.world
        self._actions[:] = w.tracking_actions()
        self._actions[:, 0] = np.clip(a, -1.0, 1.0)
        out = w.step(self._actions, self._rng, torque=self.torque_mask)
        terms = w.rewards(out)
        reward = sum(v[:, 0] for v in terms.values())
        terminated = terminal_flags(out)[:, 0].copy()
        self._steps += 1
        truncated = np.zeros(self.num_envs, dtype=bool)
        if self.max_episode_steps is not None:
            truncated = (self._steps >= self.max_episode_steps) & ~terminated
        restart = self._autoreset
        if restart.any():
            idx = np.flatnonzero(restart)
            w.reset(self._rng, idx)
            self._steps[idx] = 0
            reward = np.where(restart, 0.0, reward)
            terminated[idx] = False
            truncated[idx] = False
        self._autoreset = terminated | truncated
        live = ~restart
        infos: dict[str, np.ndarray] = {}
        for key, val in (("cost", out["cost"][:, 0]), ("min_distance", out["min_distance"][:, 0]),
                         ("tracking_error", out["tracking_error"][:, 0]),
                         ("shield_active", out["shield_active"][:, 0]),
                         ("contact", out["contact"][:, 0]),
                         ("saturated", out["saturated"][:, 0]),
                         *((f"reward_{k}", v[:, 0]) for k, v in terms.items())):
            infos[key] = np.where(live, val, np.zeros_like(val))
            infos[f"_{key}"] = live.copy()
        return (self.layout.build()[:, 0], reward.astype(np.float64), terminated, truncated,
                infos)

    def close_extras(self, **kwargs):
        return None
