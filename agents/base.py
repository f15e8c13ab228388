"""The ``Policy`` protocol (SB3's ``predict``) and trivial baselines.

Anything with ``predict(observation, state=None, episode_start=None, deterministic=False)
-> (action, state)`` is a policy: SB3 models, the analytic tracking agent, the baselines here.
Observations are arrays ``(..., D)`` (one row per vehicle, any leading axes) or dicts of
agent name -> observation (PettingZoo); actions come back in the same form, in ``[-1, 1]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["Policy", "ArrayPolicy", "ZeroPolicy", "RandomPolicy"]


@runtime_checkable
class Policy(Protocol):
    """SB3's ``PolicyPredictor``: ``predict(...) -> (action, state)``."""

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[Any, Any]:
        """Actions in ``[-1, 1]`` for ``observation`` (rows ``(..., D)`` or an agent dict) and
        the recurrent state (``None`` for a stateless policy)."""
        ...


class ArrayPolicy:
    """Base for policies defined on observation rows: handles arrays and agent dicts."""

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """``(..., D) -> (..., 2)`` actions in ``[-1, 1]``."""
        raise NotImplementedError

    def predict(self, observation: ArrayLike | Mapping[str, ArrayLike], state: Any = None,
                episode_start: Any = None, deterministic: bool = False,
                ) -> tuple[np.ndarray | dict[str, np.ndarray], Any]:
        """SB3's ``predict``: :meth:`act` on an array of rows ``(..., D)`` or on the rows of an
        agent dict (PettingZoo), returning actions in the same form; ``state`` is passed
        through."""
        if isinstance(observation, dict):
            names = list(observation)
            acts = self.act(np.stack([np.asarray(observation[n]) for n in names]), deterministic)
            return {n: acts[i] for i, n in enumerate(names)}, state
        return self.act(np.asarray(observation), deterministic), state


class ZeroPolicy(ArrayPolicy):
    """Always the zero action (u = 0, or zero wheel torques)."""

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """Zeros ``(..., 2)``."""
        return np.zeros(obs.shape[:-1] + (2,), dtype=np.float32)


class RandomPolicy(ArrayPolicy):
    """Uniform actions in ``[-1, 1]²`` from its own seeded generator. :meth:`reseed` starts
    the stream of batch ``c`` (``default_rng([seed, c])``), so that a batch's actions depend on
    the seed and its index alone (:func:`unicycle_env.train.rollout.run_episodes` calls it)."""

    def __init__(self, seed: int | None = None) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reseed(self, c: int) -> None:
        """Restart the generator for batch ``c``: ``default_rng([seed, c])`` (fresh entropy
        with ``seed=None``)."""
        self.rng = np.random.default_rng(None if self.seed is None else [self.seed, c])

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """Uniform draws in ``[-1, 1]`` ``(..., 2)`` (``deterministic`` is ignored)."""
        return self.rng.uniform(-1.0, 1.0, obs.shape[:-1] + (2,)).astype(np.float32)
