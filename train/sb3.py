"""Stable-Baselines3 plumbing: the batched env as an SB3 VecEnv, hyperparameter tables,
normalisation statistics as JSON, and checkpoint callbacks.

The env side is :class:`unicycle_env.envs.vector.TrackingVectorEnv` — one batched world — so
single-agent training (``agents="ego"``) and multi-agent training with one shared policy
(``agents="all"``: every vehicle of every world is one SB3 sub-env) step the same physics,
sensing and shield as every other env of the package. :class:`SB3VecEnv` gives it SB3's
same-step autoreset: when a world ends, the last observation goes to
``info["terminal_observation"]``, time-outs carry ``info["TimeLimit.truncated"] = True`` (so
SB3 bootstraps on them and not on terminations), and the world restarts in the same step.

Normalisation (SB3's ``VecNormalize``) is saved as ``normalization.json`` — plain numbers, no
pickle — and frozen at evaluation by :func:`unicycle_env.agents.learned.normalize_observation`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from unicycle_env.envs.vector import TrackingVectorEnv

from .algos import SB3_ALGOS
from .io import atomic_write_json, read_json

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize
    from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices

    from .progress import Progress

__all__ = ["ALGOS", "DEFAULTS", "SB3VecEnv", "ResidualVecEnv", "resolve_hyperparameters",
           "build_model", "normalization_state", "CheckpointCallback", "ProgressCallback"]

ALGOS = SB3_ALGOS

DEFAULTS: dict[str, dict[str, Any]] = {
    "ppo": {"learning_rate": 3e-4, "n_steps": 256, "batch_size": 256, "n_epochs": 10,
            "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0,
            "vf_coef": 0.5, "max_grad_norm": 0.5, "net_arch": [64, 64], "log_std_init": -0.5,
            "normalize_obs": True, "normalize_reward": True},
    "sac": {"learning_rate": 3e-4, "buffer_size": 200_000, "batch_size": 256,
            "learning_starts": 1000, "tau": 0.005, "gamma": 0.99, "train_freq": 1,
            "gradient_steps": 1, "ent_coef": "auto", "net_arch": [256, 256],
            "normalize_obs": True, "normalize_reward": False},
    "ppo-lagrangian": {},  # PPO's, and the multiplier's (below)
    "td3": {"learning_rate": 1e-3, "buffer_size": 200_000, "batch_size": 256,
            "learning_starts": 1000, "tau": 0.005, "gamma": 0.99, "train_freq": 1,
            "gradient_steps": 1, "policy_delay": 2, "target_policy_noise": 0.2,
            "target_noise_clip": 0.5, "action_noise": 0.1, "net_arch": [256, 256],
            "normalize_obs": True, "normalize_reward": False},
}
DEFAULTS["ppo-lagrangian"] = {**DEFAULTS["ppo"], "cost_limit": 0.0, "lagrangian_lr": 0.005,
                              "lambda_init": 0.0, "lambda_max": 100.0}
"""Per-algorithm defaults. Keys are SB3 constructor arguments except: ``net_arch`` (hidden
layer sizes of actor and critic), ``log_std_init`` (PPO's initial log standard deviation),
``action_noise`` (TD3's Gaussian exploration noise, standard deviation in action units),
``normalize_obs`` / ``normalize_reward`` (SB3 ``VecNormalize``; observations clipped at 10
standard deviations), and ``ppo-lagrangian``'s ``cost_limit``, ``lagrangian_lr``,
``lambda_init``, ``lambda_max`` (:mod:`unicycle_env.train.lagrangian`). n_steps and train_freq
count steps per sub-env."""

_POLICY_KEYS = ("net_arch", "log_std_init")
_ENV_KEYS = ("normalize_obs", "normalize_reward")
_SIGNED_KEYS = ("log_std_init",)


def resolve_hyperparameters(algo: str, *overrides: dict) -> dict[str, Any]:
    """The defaults of ``algo`` updated by ``overrides`` (later wins); unknown keys or values of
    the wrong type raise ``ValueError``."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    hp = dict(DEFAULTS[algo])
    for extra in overrides:
        for key, value in extra.items():
            if key not in hp:
                raise ValueError(f"unknown hyperparameter {key!r} for {algo}; allowed: "
                                 f"{', '.join(sorted(hp))}")
            hp[key] = _check_type(algo, key, value, DEFAULTS[algo][key])
    return hp


def _check_type(algo: str, key: str, value: Any, default: Any) -> Any:
    def bad(kind):
        return ValueError(f"hyperparameter {key!r} of {algo} must be {kind}, got {value!r}")

    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if isinstance(default, list):
        if (not isinstance(value, list) or not value
                or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                           for v in value)):
            raise bad("a non-empty list of positive integers")
        return list(value)
    if isinstance(default, str):  # ent_coef: "auto", "auto_0.1" or a number
        if isinstance(value, str) and value.startswith("auto"):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value >= 0:
            return float(value)
        raise bad("'auto' or a number >= 0")
    if isinstance(default, int):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise bad("an integer >= 1")
        return value
    signed = key in _SIGNED_KEYS
    if (not isinstance(value, (int, float)) or isinstance(value, bool)
            or not math.isfinite(value) or (value < 0 and not signed)):
        raise bad("a finite number" + ("" if signed else " >= 0"))
    return float(value)


_STAT_KEYS = ("cost", "shield_active", "tracking_error")  # the infos pop_stats averages


class SB3VecEnv(VecEnv):
    """One or several :class:`TrackingVectorEnv` as an SB3 ``VecEnv`` with same-step autoreset
    (see the module docstring). Several (a task mix: ``unicycle train --env crossing,swap``)
    are concatenated, sub-env by sub-env in the given order, and must share their observation
    size (their vehicles per world may differ); the observation space spans them all. Every
    step's infos hold the sub-env's safety ``cost`` (1 inside an avoidance radius r, else 0;
    also on contact with ``constrained=True``), what a constrained
    learner reads. Also accumulates the shield's intervention and the safety cost for the
    training logs (:meth:`pop_stats`)."""

    def __init__(self, venv: TrackingVectorEnv | Sequence[TrackingVectorEnv], *,
                 stagger: bool = False) -> None:
        import gymnasium as gym

        self.stagger = bool(stagger)
        parts = [venv] if isinstance(venv, TrackingVectorEnv) else list(venv)
        if not parts:
            raise ValueError("SB3VecEnv needs at least one TrackingVectorEnv")
        first = parts[0]
        for other in parts[1:]:
            if other.single_observation_space.shape != first.single_observation_space.shape:
                raise ValueError("the tasks of a mix must have the same observation size (the "
                                 "same n_neighbours): got "
                                 f"{first.single_observation_space.shape} and "
                                 f"{other.single_observation_space.shape}")
        self.parts = parts
        self.venv = first
        space = first.single_observation_space
        if len(parts) > 1:
            low = np.min([p.single_observation_space.low for p in parts], axis=0)
            high = np.max([p.single_observation_space.high for p in parts], axis=0)
            space = gym.spaces.Box(low, high, dtype=np.float32)
        self._sizes = [p.num_envs for p in parts]
        super().__init__(sum(self._sizes), space, first.single_action_space)
        self._actions: np.ndarray | None = None
        self._stats = np.zeros(4)  # steps, cost, shield active, tracking error

    @property
    def rng_state(self) -> list:
        """The generator states of every world of every part (what a checkpoint saves)."""
        return [st for p in self.parts for st in p.rng_state]

    @rng_state.setter
    def rng_state(self, states: Sequence) -> None:
        states = list(states)
        worlds = [p.n_worlds for p in self.parts]
        if len(states) != sum(worlds):
            raise ValueError(f"rng_state must be a list of {sum(worlds)} generator states (one "
                             f"per world), got {len(states)}")
        at = 0
        for p, n in zip(self.parts, worlds, strict=True):
            p.rng_state, at = states[at:at + n], at + n

    def reset(self) -> np.ndarray:
        """Reset every world (with the seeds of SB3's ``seed()``, if set: world b of the mix
        gets seed + b); the observations. With ``stagger`` each world's first episode starts
        as if a uniform share of its time limit had run (drawn from a generator of the same
        seed), so the episodes of the worlds are out of phase from the start and every rollout
        sees all phases of an episode (otherwise all worlds start, and every ``max_episode_steps``
        restart, together, and each PPO update sees one phase only)."""
        seed, obs, at = self._seeds[0], [], 0
        rng = np.random.default_rng(None if seed is None else [seed, 1])
        for p in self.parts:
            obs.append(p.reset(seed=None if seed is None else seed + at)[0])
            if self.stagger and p.max_episode_steps is not None:
                p.set_elapsed_steps(rng.integers(0, p.max_episode_steps, p.n_worlds))
            at += p.n_worlds
        self._reset_seeds()
        self._reset_options()
        return np.concatenate(obs)

    def step_async(self, actions: np.ndarray) -> None:
        """Take the actions of the next :meth:`step_wait`."""
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Step every world; ended sub-envs reset at once (SB3's ``terminal_observation``)."""
        assert self._actions is not None  # (step_async first)
        from unicycle_env.actions import check_action

        # The whole action is checked before any task steps (a bad row steps none of them).
        actions = check_action(self._actions, (self.num_envs, 2), name="actions", clip=False)
        cuts = np.cumsum(self._sizes)[:-1]
        results = [self._step_part(p, a) for p, a in
                   zip(self.parts, np.split(actions, cuts), strict=True)]
        obs, reward, done, cost = (np.concatenate([r[k] for r in results]) for k in range(4))
        infos: list[dict] = [{"cost": c} for c in cost.tolist()]
        at = 0
        for r, n in zip(results, self._sizes, strict=True):
            for i, info in r[4].items():
                infos[at + i].update(info)
            at += n
        return obs, reward.astype(np.float32), done, infos

    def _step_part(self, v: TrackingVectorEnv, actions: np.ndarray) -> tuple:
        obs, reward, term, trunc, raw = v.advance(actions, _STAT_KEYS)
        self._stats += (len(reward), raw["cost"].sum(), raw["shield_active"].sum(),
                        raw["tracking_error"].sum())
        done = term | trunc
        ended: dict[int, dict] = {}
        if done.any():
            for i in np.flatnonzero(done):
                ended[int(i)] = {"terminal_observation": obs[i],
                                 "TimeLimit.truncated": bool(trunc[i] and not term[i])}
            worlds = np.flatnonzero(done.reshape(v.n_worlds, v.n_learners).any(axis=1))
            v.reset_worlds(worlds)
            obs = v.observe()
        return obs, reward, done, raw["cost"].astype(np.float64), ended

    def pop_stats(self) -> dict[str, float]:
        """Means since the last call: ``cost`` rate, ``shield_active`` rate, ``tracking_error``
        [m]; empty before any step."""
        n, cost, active, err = self._stats
        self._stats = np.zeros(4)
        if n == 0:
            return {}
        return {"cost": cost / n, "shield_active": active / n, "tracking_error": err / n}

    def close(self) -> None:
        """Close the vector envs."""
        for p in self.parts:
            p.close()

    def _owners(self, indices: VecEnvIndices) -> list[TrackingVectorEnv]:
        """The task (vector env) of each sub-env asked for."""
        owner = [p for p in self.parts for _ in range(p.num_envs)]
        return [owner[i] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of each sub-env's vector env (its task's, in a mix)."""
        return [getattr(p, attr_name) for p in self._owners(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set the attribute of the vector env of every sub-env asked for."""
        for p in {id(p): p for p in self._owners(indices)}.values():
            setattr(p, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call the method once per vector env asked for; its result once per sub-env."""
        owners = self._owners(indices)
        results = {id(p): getattr(p, method_name)(*method_args, **method_kwargs)
                   for p in {id(p): p for p in owners}.values()}
        return [results[id(p)] for p in owners]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        """False for every sub-env: no Gymnasium wrapper."""
        return [False] * len(self._get_indices(indices))

    def _get_indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else list(indices)


class ResidualVecEnv(VecEnvWrapper):
    """The SB3 env of a residual run (:mod:`unicycle_env.agents.residual`): the learner's
    action is a bounded correction of ``base``'s, and its observation the row with the base
    action appended. Wraps :class:`SB3VecEnv` (before ``VecMonitor``/``VecNormalize``).

    The base runs here, once per step on every sub-env, with its state carried across steps
    (SB3's recurrent convention: ``episode_start`` on the first step of each episode), so a
    recurrent base such as the deadlock resolution meets the same stream of observations as
    in evaluation (:class:`~unicycle_env.agents.residual.ResidualPolicy`). A terminal
    observation gets the base action of its own step (the value function bootstraps on it)."""

    def __init__(self, venv: VecEnv, base: Any, scale: float, fade: float = 0.0) -> None:
        import gymnasium as gym

        from unicycle_env.agents.residual import check_fade, check_scale

        space = venv.observation_space
        low = np.concatenate([space.low, [-1.0, -1.0]]).astype(np.float32)  # type: ignore[attr-defined, unused-ignore]  # (a Box)
        high = np.concatenate([space.high, [1.0, 1.0]]).astype(np.float32)  # type: ignore[attr-defined, unused-ignore]  # (a Box)
        super().__init__(venv, observation_space=gym.spaces.Box(low, high, dtype=np.float32))
        self.base, self.scale, self.fade = base, check_scale(scale), check_fade(fade)
        self._state: Any = None
        self._obs: np.ndarray | None = None
        self._base_action = np.zeros((self.num_envs, 2), dtype=np.float32)

    def _observe(self, obs: np.ndarray, start: np.ndarray) -> np.ndarray:
        from unicycle_env.agents.residual import residual_input

        action, self._state = self.base.predict(obs, state=self._state, episode_start=start,
                                                deterministic=True)
        self._base_action = np.asarray(action, dtype=np.float32).reshape(self.num_envs, 2)
        self._obs = obs
        return residual_input(obs, self._base_action)

    def reset(self) -> np.ndarray:
        """Reset the worlds and the base's state; the observations with the base actions."""
        self._state = None
        return self._observe(self.venv.reset(), np.ones(self.num_envs, dtype=bool))  # type: ignore[arg-type, unused-ignore]  # (a Box: arrays)

    def step_async(self, actions: np.ndarray) -> None:
        """Step with the base actions corrected by ``actions`` (the residual action)."""
        from unicycle_env.actions import check_action
        from unicycle_env.agents.residual import residual_action

        actions = check_action(actions, (self.num_envs, 2), name="actions", clip=False)
        self.venv.step_async(residual_action(self._base_action, actions, self.scale, self._obs,
                                             self.fade))

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """The step's results, observations (terminal ones too) with the base actions."""
        from unicycle_env.agents.residual import residual_input

        obs, reward, done, infos = self.venv.step_wait()
        obs = np.asarray(obs)
        ended = np.flatnonzero(done)
        if ended.size:  # the base at each terminal observation, from the state before resets
            last = obs.copy()
            for i in ended:
                last[i] = infos[i]["terminal_observation"]
            action, _ = self.base.predict(last, state=self._state,
                                          episode_start=np.zeros(self.num_envs, dtype=bool),
                                          deterministic=True)
            action = np.asarray(action, dtype=np.float32).reshape(self.num_envs, 2)
            for i in ended:
                infos[i]["terminal_observation"] = residual_input(last[i], action[i])
        return self._observe(obs, done), reward, done, infos


def build_model(algo: str, env: VecEnv, hp: dict, seed: int,
                tensorboard_log: str | None) -> BaseAlgorithm:
    """An SB3 model of ``algo`` on ``env`` (already normalised if asked) from resolved ``hp``."""
    import stable_baselines3 as sb3

    from .algos import sb3_class_name
    from .lagrangian import LAGRANGIAN_KEYS

    kwargs = {k: v for k, v in hp.items() if k not in _POLICY_KEYS + _ENV_KEYS + LAGRANGIAN_KEYS
              and k != "action_noise"}
    policy_kwargs = {"net_arch": list(hp["net_arch"])}
    if "log_std_init" in hp:
        policy_kwargs["log_std_init"] = hp["log_std_init"]
    if "action_noise" in hp and hp["action_noise"] > 0:
        from stable_baselines3.common.noise import NormalActionNoise

        dim = env.action_space.shape[0]  # type: ignore[index, unused-ignore]  # (a Box)
        kwargs["action_noise"] = NormalActionNoise(np.zeros(dim), hp["action_noise"] * np.ones(dim))
    cls = getattr(sb3, sb3_class_name(algo))
    try:
        return cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0,
                   policy_kwargs=policy_kwargs, tensorboard_log=tensorboard_log, **kwargs)
    except (AssertionError, TypeError) as exc:  # SB3 checks its arguments with assert
        raise ValueError(f"SB3 {algo.upper()} rejected the hyperparameters "
                         f"{sorted(kwargs)}: {exc}") from None


# --- normalisation ---------------------------------------------------------------------------
def normalization_state(vec_normalize: VecNormalize) -> dict:
    """The statistics of an SB3 ``VecNormalize`` as plain numbers."""
    vn: Any = vec_normalize  # (SB3 types its statistics for dict observations too)
    state = {"norm_obs": bool(vn.norm_obs), "norm_reward": bool(vn.norm_reward),
             "ret_mean": float(vn.ret_rms.mean), "ret_var": float(vn.ret_rms.var),
             "ret_count": float(vn.ret_rms.count), "clip_obs": float(vn.clip_obs),
             "clip_reward": float(vn.clip_reward), "epsilon": float(vn.epsilon),
             "gamma": float(vn.gamma)}
    if vn.norm_obs:  # SB3 keeps observation statistics only when it normalises them
        state.update(obs_mean=vn.obs_rms.mean.tolist(), obs_var=vn.obs_rms.var.tolist(),
                     obs_count=float(vn.obs_rms.count))
    return state


def restore_normalization(vec_normalize: VecNormalize, state: dict) -> None:
    """Load :func:`normalization_state` output into an SB3 ``VecNormalize``."""
    vn: Any = vec_normalize  # (SB3 types its statistics for dict observations too)
    if vn.norm_obs:
        vn.obs_rms.mean = np.asarray(state["obs_mean"], dtype=np.float64)
        vn.obs_rms.var = np.asarray(state["obs_var"], dtype=np.float64)
        vn.obs_rms.count = state["obs_count"]
    vn.ret_rms.mean, vn.ret_rms.var = np.float64(state["ret_mean"]), np.float64(state["ret_var"])
    vn.ret_rms.count = state["ret_count"]


# --- callbacks -------------------------------------------------------------------------------
CHECKPOINT_FILES = ("model", "normalization", "replay_buffer")
"""The files of a checkpoint entry in ``latest.json``."""


def _file_sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run_identity(options: dict, hyperparameters: dict) -> str:
    """The identity of a training run: the hash of its options but the total ``timesteps`` (a
    resume may raise it) and of its resolved hyperparameters, so a checkpoint of another run
    is recognised."""
    from .io import content_hash

    return content_hash({"options": {k: v for k, v in options.items() if k != "timesteps"},
                         "hyperparameters": hyperparameters})


def check_checkpoint(folder: Path, entry: dict, run: str) -> None:
    """``ValueError`` unless the checkpoint ``entry`` of ``latest.json`` in ``folder`` was
    written by the run ``run`` (:func:`run_identity`) and its files are the ones written."""
    for key in CHECKPOINT_FILES:
        if key in entry and not (folder / entry[key]).is_file():
            raise ValueError(f"checkpoint file {folder / entry[key]} is missing; the run "
                             "cannot resume from it")
    if entry.get("run") != run:
        raise ValueError(f"{folder / 'latest.json'} is the checkpoint of another run (other "
                         "options or hyperparameters, or written by a version that recorded "
                         "no run); a run resumes only from its own checkpoints")
    sums = entry.get("file_sha256", {})
    for key in CHECKPOINT_FILES:
        if key in entry and sums.get(key) != _file_sha256(folder / entry[key]):
            raise ValueError(f"checkpoint file {folder / entry[key]} is not the one this run "
                             "wrote (its sha256 differs from latest.json's); the run cannot "
                             "resume from it")


class CheckpointCallback(BaseCallback):
    """Saves a checkpoint every ``every`` steps at the start of a rollout (after the previous
    one was trained on, so nothing counted is lost): the model, the normalisation, the replay
    buffer of off-policy algorithms, the env RNG and ``extra()``'s entries (PPO-Lagrangian's
    multiplier); ``checkpoints/latest.json`` points at it,
    with the ``run`` it belongs to (:func:`run_identity`) and the sha256 of each file
    (:func:`check_checkpoint` reads them back). Keeps the last ``keep`` checkpoints."""

    def __init__(self, folder: Path, every: int, venv: SB3VecEnv,
                 normalizer: VecNormalize | None = None, keep: int = 3, run: str = "",
                 extra: Callable[[], dict] | None = None) -> None:
        super().__init__()
        self.extra = extra  # more of the run's state for the entry (PPO-Lagrangian's λ)
        self.folder, self.every, self.keep = Path(folder), int(every), int(keep)
        self.run = run
        self.env, self.normalizer = venv, normalizer
        self.last: int | None = None

    def _on_training_start(self) -> None:
        self.last = self.model.num_timesteps

    def _on_rollout_start(self) -> None:
        assert self.last is not None  # (set when training starts)
        if self.model.num_timesteps - self.last >= self.every:
            self.save()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        assert self.last is not None  # (set when training starts)
        if self.model.num_timesteps > self.last:
            self.save()

    def save(self) -> dict:
        """Write a checkpoint now; its entry in ``latest.json``."""
        n = int(self.model.num_timesteps)
        self.folder.mkdir(parents=True, exist_ok=True)
        model_path = self.folder / f"model_{n}.zip"
        tmp = self.folder / f".model_{n}.tmp.zip"
        self.model.save(tmp)
        tmp.replace(model_path)
        entry: dict[str, Any] = {"timesteps": n, "model": model_path.name,
                                 "env_rng": self.env.rng_state}
        if self.normalizer is not None:
            norm = self.folder / f"normalization_{n}.json"
            atomic_write_json(norm, normalization_state(self.normalizer))
            entry["normalization"] = norm.name
        if hasattr(self.model, "replay_buffer") and self.model.replay_buffer is not None:
            rb = self.folder / f"replay_{n}.pkl"
            tmp_rb = self.folder / f".replay_{n}.tmp.pkl"
            self.model.save_replay_buffer(tmp_rb)  # type: ignore[attr-defined, unused-ignore]  # (off-policy)
            tmp_rb.replace(rb)
            entry["replay_buffer"] = rb.name
        if self.extra is not None:
            entry.update(self.extra())
        entry["run"] = self.run
        entry["file_sha256"] = {k: _file_sha256(self.folder / entry[k]) for k in CHECKPOINT_FILES
                           if k in entry}
        latest = read_json(self.folder / "latest.json", "checkpoint index") \
            if (self.folder / "latest.json").exists() else {"history": []}
        history = latest.get("history", []) + [entry]
        for old in history[:-self.keep]:
            for key in ("model", "normalization", "replay_buffer"):
                if key in old:
                    (self.folder / old[key]).unlink(missing_ok=True)
        atomic_write_json(self.folder / "latest.json", {**entry, "history": history[-self.keep:]})
        self.last = n
        return entry


class ProgressCallback(BaseCallback):
    """A progress line on stderr (:class:`~unicycle_env.train.progress.Progress`: timesteps of
    the requested total, %, timesteps/s, ETA, mean episode return) and, every rollout, the
    shield's intervention rate, the cost rate and the tracking error in the logs (TensorBoard
    ``rollout/``). The count stops at the total: SB3 finishes its last rollout (``n_steps`` ×
    ``n_envs`` timesteps), so a run may play more, which the last line says."""

    def __init__(self, total: int, venv: SB3VecEnv, label: str, enabled: bool = True,
                 stream: TextIO | None = None, every: int = 1) -> None:
        super().__init__()
        self.total, self.env, self.label, self.enabled = int(total), venv, label, enabled
        self.stream = stream
        self.every = max(1, int(every))
        self.last: int | None = None
        self.start: int | None = None
        self.bar: Progress | None = None
        self.curve: dict[str, list] = {"frames": [], "episode_return": [],
                                       "tracking_error": [], "cost": [], "shield_active": []}
        """The learning curve, one point every ``every`` timesteps (at the end of the rollout
        that reaches it) once an episode has ended: timesteps, mean return of the last 100
        episodes (SB3's), and since the last point the tracking error [m], cost rate and
        shield intervention rate (a run's ``curve.json``)."""

    def _on_training_start(self) -> None:
        from .progress import Progress

        self.start = self.model.num_timesteps
        self.bar = Progress(self.label, self.total, self.start, stream=self.stream,
                            enabled=self.enabled, unit="timesteps", note=self._return,
                            auto_close=False)

    def _return(self) -> str:
        buf = self.model.ep_info_buffer
        return f"mean return {np.mean([e['r'] for e in buf]):.3g}" if buf else ""

    def _on_rollout_end(self) -> None:
        # Off-policy rollouts can be one step long: the statistics are logged, and the curve
        # gets a point, every `every` timesteps (a count, not a clock: the same run gives the
        # same curve on any machine).
        n = int(self.model.num_timesteps)
        if self.last is None:
            self.last = self.start if self.start is not None else 0
        if n - self.last < self.every:
            return
        self.last = n
        stats = self.env.pop_stats()
        for key, value in stats.items():
            self.logger.record(f"rollout/{key}", value)
        buf = self.model.ep_info_buffer
        if buf and stats:
            c = self.curve
            c["frames"].append(n)
            c["episode_return"].append(float(np.mean([e["r"] for e in buf])))
            for key in ("tracking_error", "cost", "shield_active"):
                c[key].append(float(stats[key]))

    def _on_step(self) -> bool:
        assert self.bar is not None  # (made when training starts)
        self.bar.update_to(self.model.num_timesteps)
        return True

    def _on_training_end(self) -> None:
        n, ret = self.model.num_timesteps, self._return()
        assert self.bar is not None  # (made when training starts)
        if n > self.total:
            played = f"{n} played: SB3 completes its last rollout"
            self.bar.set_note(f"{ret}; {played}" if ret else played)
        self.bar.update_to(n)
        self.bar.close()
