"""PPO-Lagrangian on top of Stable-Baselines3's PPO: ``unicycle train --algo ppo-lagrangian``.

The constrained problem of safe RL (Altman's CMDP; the PPO-Lagrangian baseline of Ray, Achiam
& Amodei, "Benchmarking Safe Exploration in Deep RL", 2019, and of OmniSafe):

    max_π  E[Σ_t r_t]    subject to    J_c(π) = E[Σ_t c_t] <= d,

with c_t the env's safety ``cost`` (1 on a step inside an avoidance radius r, also on contact in
the envs' constrained configuration, which also keeps the cost out of the reward:
``constrained=True``) and d the budget ``cost_limit`` [cost steps per episode]. Its Lagrangian
``L(π, λ) = E[Σ r_t] − λ (J_c − d)`` is a saddle point problem: PPO maximises it over π, here
as PPO on the penalised reward ``r_t − λ c_t`` (one critic for the penalised return; the
multiplier enters the advantages through it), and λ follows projected gradient ascent,

    λ ← min(λ_max, max(0, λ + lr_λ (Ĵ_c − d)))                                  (:meth:`update`)

once per rollout, with Ĵ_c the rollout's cost per step times the episode length
(``max_episode_steps``): an estimate of the episode cost that every rollout gives, where
whole episodes end rarely (every sub-env of a world ends at once). ``λ`` is a checkpointed
part of the run (``--resume`` continues it) and logged as ``rollout/lambda`` with
``rollout/episode_cost``.

Hyperparameters (besides PPO's, :data:`unicycle_env.train.sb3.DEFAULTS`): ``cost_limit`` d
(default 0: no cost at all), ``lagrangian_lr`` lr_λ [1/cost step] (default 0.005),
``lambda_init`` (0) and ``lambda_max`` (100, per cost step, in the reward's units).
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

__all__ = ["LAGRANGIAN_KEYS", "LagrangeMultiplier", "LagrangianVecEnv", "LagrangianCallback"]

LAGRANGIAN_KEYS = ("cost_limit", "lagrangian_lr", "lambda_init", "lambda_max")
"""The hyperparameters of ``ppo-lagrangian`` that PPO does not have."""


class LagrangeMultiplier:
    """The multiplier λ >= 0 of the constraint J_c <= d (module docstring).

    Args:
        cost_limit: the budget d [cost steps per episode], >= 0.
        lr: the ascent step lr_λ [1/cost step], > 0.
        init: λ at the start, in ``[0, max_value]``.
        max_value: the upper bound λ_max, > 0.
    """

    def __init__(self, cost_limit: float, lr: float, init: float = 0.0,
                 max_value: float = 100.0) -> None:
        def number(name: str, value: Any) -> float:
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real) \
                    or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            return float(value)

        cost_limit, lr, init, max_value = (number(n, v) for n, v in (
            ("cost_limit", cost_limit), ("lagrangian_lr", lr), ("lambda_init", init),
            ("lambda_max", max_value)))
        if cost_limit < 0:
            raise ValueError(f"cost_limit must be >= 0 [cost steps per episode], got {cost_limit}")
        for name, value in (("lagrangian_lr", lr), ("lambda_max", max_value)):
            if value <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if not 0.0 <= init <= max_value:
            raise ValueError(f"lambda_init must be a number in [0, lambda_max = {max_value}], "
                             f"got {init}")
        self.cost_limit, self.lr, self.max_value = float(cost_limit), float(lr), float(max_value)
        self.value = float(init)

    def update(self, episode_cost: float) -> float:
        """One projected ascent step on the estimated episode cost Ĵ_c; the new λ."""
        if isinstance(episode_cost, (bool, np.bool_)) or \
                not isinstance(episode_cost, numbers.Real) or not math.isfinite(episode_cost):
            raise ValueError(f"episode_cost must be a finite number, got {episode_cost!r}")
        step = self.value + self.lr * (float(episode_cost) - self.cost_limit)
        self.value = min(self.max_value, max(0.0, step))
        return self.value


class LagrangianVecEnv(VecEnvWrapper):
    """Rewards penalised by ``λ·cost`` (the step infos' ``cost``), for PPO on the Lagrangian;
    counts the cost of each rollout (:meth:`pop_cost_rate`). Goes outside ``VecMonitor`` (whose
    episode returns stay the task's) and inside ``VecNormalize``."""

    def __init__(self, venv: VecEnv, multiplier: LagrangeMultiplier) -> None:
        super().__init__(venv)
        self.multiplier = multiplier
        self._cost, self._steps = 0.0, 0

    def reset(self) -> Any:
        """Reset the envs."""
        return self.venv.reset()

    def step_wait(self) -> tuple[Any, np.ndarray, np.ndarray, list[dict]]:
        """The step with ``reward − λ·cost``."""
        obs, reward, done, infos = self.venv.step_wait()
        cost = np.array([info.get("cost", 0.0) for info in infos], dtype=np.float64)
        self._cost += float(cost.sum())
        self._steps += len(cost)
        penalised = np.asarray(reward, dtype=np.float64) - self.multiplier.value * cost
        return obs, penalised.astype(np.float32), done, infos

    def pop_cost_rate(self) -> float | None:
        """The cost per sub-env step since the last call (None before any step)."""
        cost, steps = self._cost, self._steps
        self._cost, self._steps = 0.0, 0
        return cost / steps if steps else None


class LagrangianCallback(BaseCallback):
    """At the end of each rollout: Ĵ_c = the rollout's cost per step × ``horizon`` steps, one
    :meth:`LagrangeMultiplier.update`, and the logs ``rollout/lambda``,
    ``rollout/episode_cost``."""

    def __init__(self, env: LagrangianVecEnv, horizon: int) -> None:
        super().__init__()
        self.env, self.horizon = env, int(horizon)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        rate = self.env.pop_cost_rate()
        if rate is None:
            return
        estimate = rate * self.horizon
        lam = self.env.multiplier.update(estimate)
        self.logger.record("rollout/lambda", lam)
        self.logger.record("rollout/episode_cost", estimate)
