"""Trained models as policies: Stable-Baselines3 models and BenchMARL actors.

:func:`load_policy` opens a run folder written by ``unicycle train`` (``run.json``,
``model.zip`` and, if the run normalised observations, ``normalization.json``) or a bare SB3
model file (``.zip``, PPO, SAC or TD3) and returns a :class:`LearnedPolicy`: observations are
normalised with the run's *frozen* statistics, and actions are deterministic by default. A run
of ``unicycle train --engine benchmarl`` (``run.json`` with ``"engine": "benchmarl"`` and
``policy.pt``) gives a :class:`BenchMARLPolicy`.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from .base import ArrayPolicy
from .runfiles import read_json

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from torch.nn import Module

    from unicycle_env.scenarios.base import ScenarioFamily

    from .residual import ResidualPolicy

__all__ = ["LearnedPolicy", "BenchMARLPolicy", "load_policy"]

ALGORITHMS = ("PPO", "SAC", "TD3")


def normalize_observation(state: dict | None, obs: np.ndarray) -> np.ndarray:
    """Frozen observation normalisation of a trained run: ``clip((o − mean)/sqrt(var + ε),
    ±clip_obs)`` with the saved statistics (the identity when none were used)."""
    if state is None or not state["norm_obs"]:
        return obs
    mean = np.asarray(state["obs_mean"])
    std = np.sqrt(np.asarray(state["obs_var"]) + state["epsilon"])
    c = state["clip_obs"]
    return np.clip((obs - mean) / std, -c, c).astype(np.float32)


class LearnedPolicy(ArrayPolicy):
    """An SB3 model with its frozen observation normalisation.

    Attributes:
        model: the SB3 model (CPU).
        normalization: the saved statistics (``unicycle_env.train.sb3.normalization_state``) or
            ``None``.
        run: the run's ``run.json`` (``action_type``, ``n_neighbours``, ...) or ``{}``.
    """

    def __init__(self, model: BaseAlgorithm, normalization: dict | None = None,
                 run: dict | None = None) -> None:
        self.model, self.normalization, self.run = model, normalization, run or {}
        self.obs_dim = int(model.observation_space.shape[0])  # type: ignore[index, unused-ignore]  # (a Box)

    @property
    def action_type(self) -> str | None:
        """The action space the run trained in (``"acceleration"`` or ``"wheel_torque"``),
        from its ``run.json``; ``None`` for a bare model."""
        return self.run.get("action_type")

    @property
    def n_neighbours(self) -> int | None:
        """The neighbour slots of the run's observations, from its ``run.json``; ``None``
        for a bare model."""
        return self.run.get("n_neighbours")

    @property
    def agents(self) -> str | None:
        """``"ego"`` (trained on vehicle 0, the others on law (10)) or ``"all"`` (shared by
        every vehicle), from the run's ``run.json``; ``None`` for a bare model."""
        return self.run.get("agents")

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """The model's actions ``(..., 2)`` for normalised observation rows ``(..., D)``."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"the policy was trained on observations of size {self.obs_dim} "
                             f"(n_neighbours={self.n_neighbours}), got {obs.shape[-1]}")
        lead = obs.shape[:-1]
        flat = normalize_observation(self.normalization, obs.reshape(-1, self.obs_dim))
        action, _ = self.model.predict(flat, deterministic=deterministic)
        return np.asarray(action, dtype=np.float32).reshape(lead + (2,))

    def predict(self, observation: ArrayLike | Mapping[str, ArrayLike], state: Any = None,
                episode_start: Any = None, deterministic: bool = True,
                ) -> tuple[np.ndarray | dict[str, np.ndarray], Any]:
        """SB3's ``predict``, deterministic by default."""
        return super().predict(observation, state, episode_start, deterministic)


class BenchMARLPolicy(ArrayPolicy):
    """The actor of a ``unicycle train --engine benchmarl`` run (``policy.pt``, a TorchRL
    module reading ``("agents", "observation")`` ``(..., N, D)`` and writing
    ``("agents", "action")``).

    Rows of observations are read world-major (row ``b·N + i`` is vehicle i of world b, as
    :func:`unicycle_env.train.rollout.run_episodes` and the vector env give them), so each vehicle
    meets the parameters it trained with. With shared parameters (BenchMARL's default) any number of
    rows works: each row is evaluated as every agent's input and the first agent's output is kept.
    Deterministic actions are the distribution's mode (TorchRL's ``DETERMINISTIC``
    exploration), stochastic ones a sample.
    """

    def __init__(self, module: Module, run: dict) -> None:
        self.module, self.run = module, run
        self.obs_dim = int(run["observation_dim"])
        self.n_agents = int(run["n_agents"])
        self.shared = bool(run.get("share_policy_params", True))

    action_type = LearnedPolicy.action_type
    n_neighbours = LearnedPolicy.n_neighbours
    agents = LearnedPolicy.agents

    @property
    def team_size(self) -> int | None:
        """The number of vehicles a scenario must have for this policy (its agents' own
        parameters), or None with shared parameters (any number);
        :func:`unicycle_env.train.rollout.run_episodes` refuses a scenario of another size."""
        return None if self.shared else self.n_agents

    def predict(self, observation: ArrayLike | Mapping[str, ArrayLike], state: Any = None,
                episode_start: Any = None, deterministic: bool = True,
                ) -> tuple[np.ndarray | dict[str, np.ndarray], Any]:
        """SB3's ``predict``, deterministic by default."""
        return super().predict(observation, state, episode_start, deterministic)

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """The actor's actions ``(..., 2)`` for observation rows ``(..., D)``, world-major (the
        distribution's mode when ``deterministic``, else a sample)."""
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"the policy was trained on observations of size {self.obs_dim} "
                             f"(n_neighbours={self.n_neighbours}), "  # type: ignore[misc]
                             f"got {obs.shape[-1]}")  # (the shared property reads self.run only)
        lead, N = obs.shape[:-1], self.n_agents
        rows = obs.reshape(-1, self.obs_dim)
        if len(rows) % N == 0:
            x, tiled = torch.from_numpy(rows.reshape(-1, N, self.obs_dim)), False
        elif self.shared:
            x, tiled = torch.from_numpy(rows)[:, None, :].expand(-1, N, -1), True
        else:
            raise ValueError(f"the policy has one set of parameters per agent ({N} agents): "
                             f"give rows of whole worlds (a multiple of {N}), got {len(rows)}")
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with torch.no_grad(), set_exploration_type(mode):
            td = TensorDict({("agents", "observation"): x}, batch_size=x.shape[:1])
            action = self.module(td).get(("agents", "action"))
        action = (action[:, 0] if tiled else action.reshape(-1, 2)).numpy()
        return np.clip(action, -1.0, 1.0).astype(np.float32).reshape(lead + (2,))


def _load_benchmarl(path: Path, run: dict) -> BenchMARLPolicy:
    try:
        import torch
    except ImportError:  # pragma: no cover - the marl extra brings torch
        raise ValueError("loading a BenchMARL policy needs the 'marl' extra "
                         "(pip install -c constraints.txt -e .[marl])") from None
    file = path / "policy.pt"
    if not file.is_file():
        raise ValueError(f"{file} is missing: the BenchMARL run did not finish (resume it)")
    try:
        module = torch.load(file, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is reported the same way
        raise ValueError(f"{file} could not be loaded as a TorchRL policy: {exc}") from None
    return BenchMARLPolicy(module, run)


def _load_model(path: Path) -> BaseAlgorithm:
    try:
        import stable_baselines3 as sb3
    except ImportError:  # pragma: no cover - the learn extra is installed by make
        raise ValueError("loading a trained policy needs the 'learn' extra "
                         "(pip install -c constraints.txt -e '.[learn]')") from None
    if not path.is_file() or not zipfile.is_zipfile(path):
        raise ValueError(f"{path} is not an SB3 model file (a .zip archive)")
    with zipfile.ZipFile(path) as zf:
        if "data" not in zf.namelist():
            raise ValueError(f"{path} is a zip archive but not an SB3 model (no 'data' entry)")
    errors = []
    for name in ALGORITHMS:
        try:
            return getattr(sb3, name).load(str(path), device="cpu")
        except Exception as exc:  # noqa: BLE001 - report every failed attempt
            errors.append(f"{name}: {exc}")
    raise ValueError(f"{path} could not be loaded as PPO, SAC or TD3: {'; '.join(errors)}")


def _residual(learned: LearnedPolicy, run: dict, control_dt: float | None = None,
              scenario: ScenarioFamily | None = None) -> ResidualPolicy:
    """The residual policy of a ``unicycle train --residual`` run: its base (built as
    :func:`unicycle_env.agents.registry.make_policy` builds it for ``scenario``, by default the
    run's first task, called every ``control_dt`` [s], by default the run's) plus the learned
    correction."""
    from unicycle_env.scenarios import make_scenario, task_specs

    from .named import NAMED_POLICIES, make_named
    from .residual import ResidualPolicy

    spec = run["residual"]
    if not isinstance(spec, dict) or spec.get("base") not in NAMED_POLICIES:
        raise ValueError(f"run.json's residual must name a base policy of {NAMED_POLICIES}, "
                         f"got {spec!r}")
    if scenario is None:  # the run's first task (wheel torques need its vehicles' parameters)
        name, opts = task_specs(str(run["scenario"]), run["scenario_options"])[0]
        scenario = make_scenario(name, **opts)
    dt = float(spec.get("control_dt", 0.02)) if control_dt is None else control_dt
    base = make_named(spec["base"], scenario, run["action_type"], control_dt=dt)
    return ResidualPolicy(base, learned, float(spec["scale"]), run,
                          fade=float(spec.get("fade", 0.0)))


def load_policy(path: str | Path, control_dt: float | None = None,
                scenario: ScenarioFamily | None = None,
                ) -> LearnedPolicy | BenchMARLPolicy | ResidualPolicy:
    """Load a run folder of ``unicycle train`` or an SB3 ``.zip``; ``ValueError`` if it is not
    one of ours to read (missing, corrupted or foreign files, another schema version).
    A residual run's base is called every ``control_dt`` [s] (default: the run's) and acts for
    the vehicles of ``scenario`` (default: the run's first task; what wheel-torque actions
    need)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path} does not exist: give a run folder of unicycle train or an SB3 "
                         f"model file (relative paths are read from {Path.cwd()})")
    if path.is_dir():
        if not (path / "run.json").is_file() and (path / "args.json").is_file():
            raise ValueError(f"{path} holds a unicycle train run that did not finish (no "
                             f"run.json); continue it with: unicycle train --resume {path}")
        run = read_json(path / "run.json", "a unicycle train run",
                        ("algo", "action_type", "n_neighbours", "normalized"))
        if run.get("engine") == "benchmarl":
            return _load_benchmarl(path, run)
        norm = (read_json(path / "normalization.json", "normalisation statistics",
                          ("norm_obs", "epsilon", "clip_obs"))
                if run["normalized"] else None)
        if norm is not None and norm["norm_obs"] and not {"obs_mean", "obs_var"} <= set(norm):
            raise ValueError(f"{path / 'normalization.json'} lacks the observation statistics")
        model = _load_model(path / "model.zip")
        policy = LearnedPolicy(model, norm, run)
        if norm is not None and norm["norm_obs"] and len(norm["obs_mean"]) != policy.obs_dim:
            raise ValueError(f"{path / 'normalization.json'} is for observations of size "
                             f"{len(norm['obs_mean'])}, the model's are {policy.obs_dim}")
        if run.get("residual"):
            return _residual(policy, run, control_dt, scenario)
        return policy
    return LearnedPolicy(_load_model(path))
