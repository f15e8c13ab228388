"""A batched multi-agent TorchRL env: B worlds of N vehicles as one ``EnvBase`` (the VMAS form).

``TorchRLTrackingEnv(num_envs=B, scenario="crossing", n_agents=4, shield=True)`` steps all B
worlds of the native vector env (:class:`~unicycle_env.envs.vector.TrackingVectorEnv` with
``agents="all"``) at once — the same physics, observations, rewards, shields and seeding as
``multi_v0`` — and speaks TorchRL's multi-agent layout, as ``torchrl.envs.VmasEnv`` does:

* ``("agents", "observation")`` ``(B, N, D)`` float32 (the observation of
  :class:`~unicycle_env.envs.single.TrackingEnv`), ``("agents", "action")`` ``(B, N, 2)`` in
  ``[-1, 1]`` (clipped to the box, as every env of the package), ``("agents", "reward")``
  ``(B, N, 1)``;
* ``done``, ``terminated`` and ``truncated`` ``(B, 1)`` at the root: a world ends for all its
  vehicles at once (contact, arena, over-speed; truncation at ``max_steps``, default the
  scenario's duration);
* ``("agents", "info", KEY)`` ``(B, N)`` (``(B, N, 2)`` for the 2-vectors) float32: the flat
  info keys of :func:`~unicycle_env.envs.common.info_arrays` (``cost``, ``min_distance``,
  ``shield_active``, ``reward_tracking``, ...), the same at reset and at every step;
* ``state`` ``(B, 7N + ...)``: the global state of ``multi_v0``'s ``state()``, for centralised
  critics.

Resets: ``reset()`` resets every world; a ``_reset`` mask ``(B, 1)`` (TorchRL's partial reset,
what collectors send when some worlds are done) resets those worlds only, and the others keep
their state. Seeding: ``set_seed(s)`` seeds world b with ``s + b`` at the next reset, as the
native vector env does. ``group_map`` is ``{"agents": ["robot_0", ..., "robot_{N-1}"]}``.

Needs the ``marl`` extra (torch, TorchRL); ``import unicycle_env`` does not import this module.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from unicycle_env.safety.base import ShieldSpec

from ..scenarios.base import ScenarioFamily
from .multi import global_state
from .vector import TrackingVectorEnv

__all__ = ["TorchRLTrackingEnv", "GROUP"]

GROUP = "agents"
"""The one agent group (every vehicle shares the same task and spaces)."""


class TorchRLTrackingEnv(EnvBase):
    """B worlds of the multi-agent task as one TorchRL env (see the module docstring).

    Args:
        num_envs: worlds B stepped together.
        scenario: a scenario name or object; its options (``n_agents=4``, ...) as keywords.
        shield: the safety filter every vehicle runs (:func:`unicycle_env.safety.base.make_filter`;
            default none, as ``multi_v0``).
        max_steps: the time limit in control periods (default: the scenario's duration).
        termination_penalty: the training reward of
            :class:`~unicycle_env.envs.vector.TrackingVectorEnv` (default False: the rewards
            of ``multi_v0``): a terminating world's vehicles also pay the tracking penalty of
            the steps left (discounted by ``termination_discount``), so leaving the arena is
            never a way out.
        device: the torch device of the tensordicts (the physics runs on the CPU in numpy).
        Other keywords (``action_type``, ``n_neighbours``, ``control_dt``, ``substeps``,
        ``rule``, ``reward_weights``, ``constrained``) as for ``multi_v0.parallel_env``.
    """

    def __init__(self, num_envs: int = 1, scenario: str | ScenarioFamily = "crossing", *,
                 shield: ShieldSpec = False, max_steps: int | None = None,
                 termination_penalty: bool = False, termination_discount: float = 1.0,
                 device: str | torch.device = "cpu", **options: Any) -> None:
        venv = TrackingVectorEnv(num_envs, scenario, agents="all", shield=shield,
                                 max_episode_steps=max_steps, autoreset_mode="DISABLED",
                                 **options)
        if venv.max_episode_steps is None:
            venv.max_episode_steps = int(round(venv.world.template.duration / venv.world.dt))
        venv.set_termination_penalty(termination_penalty, termination_discount)
        super().__init__(batch_size=torch.Size([venv.n_worlds]), device=device)
        self.venv = venv
        self.max_steps = venv.max_episode_steps
        self.n_agents = venv.n_learners
        self.group_map = {GROUP: [f"robot_{i}" for i in range(self.n_agents)]}
        self._seed: int | None = None
        self._make_specs()

    # --- specs ----------------------------------------------------------------------------
    def _make_specs(self) -> None:
        B, N, v = self.venv.n_worlds, self.n_agents, self.venv
        space = v.single_observation_space
        low = torch.as_tensor(np.broadcast_to(space.low, (B, N) + space.shape).copy())
        high = torch.as_tensor(np.broadcast_to(space.high, (B, N) + space.shape).copy())
        first = v.reset()[1]  # unseeded: fresh entropy, as multi_v0
        self._last_infos = first
        infos = self._info_arrays(first)
        info_spec = Composite({k: Unbounded(shape=a.shape, dtype=torch.float32)
                               for k, a in infos.items()}, shape=(B, N))
        state = self._state()
        self.observation_spec = Composite({
            GROUP: Composite({"observation": Bounded(low, high, shape=(B, N) + space.shape,
                                                     dtype=torch.float32),
                              "info": info_spec}, shape=(B, N)),
            "state": Unbounded(shape=state.shape, dtype=torch.float32)}, shape=(B,))
        self.action_spec = Composite({GROUP: Composite({
            "action": Bounded(-1.0, 1.0, shape=(B, N, 2), dtype=torch.float32)},
            shape=(B, N))}, shape=(B,))
        self.reward_spec = Composite({GROUP: Composite({
            "reward": Unbounded(shape=(B, N, 1), dtype=torch.float32)}, shape=(B, N))},
            shape=(B,))
        flag = Categorical(2, shape=(B, 1), dtype=torch.bool)
        self.done_spec = Composite({"done": flag.clone(), "terminated": flag.clone(),
                                    "truncated": flag.clone()}, shape=(B,))

    # --- what the vector env gives, as tensors ----------------------------------------------
    def _info_arrays(self, infos: dict) -> dict[str, torch.Tensor]:
        B, N = self.venv.n_worlds, self.venv.n_learners
        return {k: torch.as_tensor(np.asarray(val, dtype=np.float32).reshape(
                    (B, N) + np.shape(val)[1:]))
                for k, val in infos.items()
                if not k.startswith(("_", "final")) and np.asarray(val).dtype != object}

    def _state(self) -> torch.Tensor:
        w = self.venv.world
        return torch.as_tensor(global_state(w), dtype=torch.float32)

    def _pack(self, obs: np.ndarray, infos: dict, reward: np.ndarray | None = None,
              terminated: np.ndarray | None = None,
              truncated: np.ndarray | None = None) -> TensorDict:
        B, N = self.venv.n_worlds, self.n_agents
        agents = {"observation": torch.as_tensor(obs.reshape(B, N, -1), dtype=torch.float32),
                  "info": TensorDict(self._info_arrays(infos), batch_size=(B, N))}
        if reward is not None:
            agents["reward"] = torch.as_tensor(reward.reshape(B, N, 1), dtype=torch.float32)
        term = np.zeros(B, bool) if terminated is None else terminated.reshape(B, N)[:, 0]
        trunc = np.zeros(B, bool) if truncated is None else truncated.reshape(B, N)[:, 0]
        return TensorDict({
            GROUP: TensorDict(agents, batch_size=(B, N)), "state": self._state(),
            "terminated": torch.as_tensor(term).reshape(B, 1),
            "truncated": torch.as_tensor(trunc).reshape(B, 1),
            "done": torch.as_tensor(term | trunc).reshape(B, 1)},
            batch_size=(B,), device=self.device)

    # --- EnvBase ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        B = self.venv.n_worlds
        if mask is not None:
            if mask.dtype != torch.bool or mask.numel() != B:
                raise ValueError(f"_reset must be {B} booleans (shape ({B}, 1)), got "
                                 f"{mask.dtype} of shape {tuple(mask.shape)}")
            if not bool(mask.any()):  # nothing to reset: the worlds as they are
                return self._pack(self.venv.observe(), self._last_infos)
        seed, self._seed = self._seed, None
        if mask is None or bool(mask.all()):
            obs, infos = self.venv.reset(seed=seed)
        else:
            worlds = mask.reshape(-1).cpu().numpy()
            obs, infos = self.venv.reset(seed=seed, options={
                "reset_mask": np.repeat(worlds, self.n_agents)})
        self._last_infos = infos
        return self._pack(obs, infos)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action")).detach().cpu().numpy()
        want = (self.venv.n_worlds, self.n_agents, 2)
        if action.shape != want:
            raise ValueError(f"('{GROUP}', 'action') must have shape {want} (worlds, agents, "
                             f"2), got {action.shape}")
        # Validated (dtype, NaN/inf) and clipped to [-1, 1] by the vector env's check_action.
        obs, reward, terminated, truncated, infos = self.venv.step(
            action.reshape(self.venv.num_envs, 2))
        self._last_infos = infos
        return self._pack(obs, infos, reward, terminated, truncated)

    def _set_seed(self, seed: int | None) -> int | None:
        self._seed = None if seed is None else int(seed)
        return seed

    def render(self, mode: str = "rgb_array") -> np.ndarray | None:
        """World 0 as an RGB array (``render_mode="rgb_array"`` given at construction)."""
        return self.venv.render()

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the vector env and the TorchRL env."""
        self.venv.close()
        super().close(raise_if_closed=raise_if_closed)
