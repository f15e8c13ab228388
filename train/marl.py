"""BenchMARL on the package's worlds: a task class, and ``unicycle train --engine benchmarl``.

The task. :class:`UnicycleTask` lists the scenarios as BenchMARL tasks (``CROSSING``, ``SWAP``,
``CLUTTER``); any other scenario name works through :class:`UnicycleTaskClass` itself::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from unicycle_env.train.marl import UnicycleTask

    task = UnicycleTask.CROSSING.get_task({"n_agents": 4, "shield": "avoidance"})
    Experiment(task, MappoConfig.get_from_yaml(), MlpConfig.get_from_yaml(), seed=0,
               config=ExperimentConfig.get_from_yaml()).run()

Each env BenchMARL asks for is a :class:`~unicycle_env.envs.torchrl_env.TorchRLTrackingEnv`:
``num_envs`` worlds stepped as one batch (as BenchMARL's VMAS tasks are), one group
``"agents"``, continuous actions in ``[-1, 1]²``, the global ``state`` for centralised critics,
and the flat infos (``cost``, ``shield_active``, ...) per agent. The task config holds the
scenario's options (``n_agents``, ...) and ``shield`` (``"none"``, ``"avoidance"`` or any
registered filter: the shield is inside the env step, so MAPPO, IPPO, MASAC, ... train through
it unchanged), ``max_steps``, ``n_neighbours``, ``action_type``, ``control_dt`` and
``termination_penalty`` (default False; True makes a terminating world's vehicles pay the
tracking penalty of the steps left, discounted by ``termination_discount`` — see
:class:`~unicycle_env.envs.vector.TrackingVectorEnv` — without which a policy soon learns to
leave the arena, since every reward is a penalty; the CLI passes the run's ``gamma``).
:meth:`UnicycleTaskClass.log_info` adds the cost rate, shield activity, contact rate, smallest
distance and mean tracking error of each collected batch to BenchMARL's loggers.

The CLI. ``unicycle train --engine benchmarl --algo mappo|ippo|masac --env crossing --option
n_agents=4 --shield avoidance --timesteps 600000 --n-envs 60 --out runs/mappo`` writes a run
folder like the SB3 path's: ``args.json`` (options and hyperparameters), BenchMARL's experiment
in ``benchmarl/`` (its ``config.pkl``, checkpoints and CSV logs), TensorBoard logs in ``tb/``,
``curve.json`` and ``curve.png`` (the learning curve: mean episode return per collected batch
where an episode ended), ``policy.pt`` (the
trained actor) and ``run.json``. ``--timesteps`` counts *frames*, BenchMARL's unit: one step of
one world (N agent-steps). ``--resume DIR`` continues from the last checkpoint (weights,
optimisers, counters); episodes in flight restart, from generators seeded with the run's seed
plus the frames done, so no episode is replayed. Hyperparameters (``--hp KEY=VALUE``): the
fields of BenchMARL's ``ExperimentConfig`` that are not ours to set (``lr``, ``gamma``,
``on_policy_collected_frames_per_batch``, ...), of the algorithm's config (``clip_epsilon``,
``entropy_coef``, ...) and of the MLP (``num_cells``); see :data:`DEFAULTS`.

:func:`unicycle_env.agents.learned.load_policy` opens such a run folder as a policy for
``unicycle eval`` and ``compare``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from .algos import BENCHMARL_ALGOS as ALGOS
from .io import atomic_write_bytes, atomic_write_json, read_json

__all__ = ["ALGOS", "DEFAULTS", "resolve_hyperparameters", "train_benchmarl", "task_config",
           "latest_checkpoint"]  # and UnicycleTask, UnicycleTaskClass (built on first access)

TASK_KEYS = ("shield", "max_steps", "n_neighbours", "action_type", "control_dt",
             "termination_penalty", "termination_discount", "reward_scale", "seed_offset")
"""Task config keys that are not scenario options."""

# ExperimentConfig fields the run sets itself (the CLI's options, folders, devices, loggers).
_OURS = ("sampling_device", "train_device", "buffer_device", "max_n_iters", "max_n_frames",
         "on_policy_n_envs_per_worker", "off_policy_n_envs_per_worker", "render", "loggers",
         "project_name", "wandb_extra_kwargs", "create_json", "save_folder", "restore_file",
         "restore_map_location", "checkpoint_interval", "checkpoint_at_end",
         "keep_checkpoints_num", "evaluation_interval", "prefer_continuous_actions")

DEFAULTS: dict[str, Any] = {
    "gamma": 0.995, "on_policy_n_minibatch_iters": 10,
    "on_policy_minibatch_size": 1000, "evaluation": False, "num_cells": [256, 256],
    "lr": 1e-4, "entropy_coef": 0.01, "lmbda": 0.95, "reward_scale": 0.05,
    "off_policy_memory_size": 200_000, "off_policy_n_optimizer_steps": 100,
}
"""Our departures from BenchMARL's own defaults (its ``base_experiment.yaml``, the algorithm's
yaml and ``mlp.yaml`` give the rest): learning rate 1e-4, 10 passes over the batch in
minibatches of 1000 frames, γ = 0.995 (a 4 s horizon at 50 Hz), no periodic evaluation
(``unicycle eval`` evaluates), and — for the PPO algorithms — an entropy bonus of 0.01 (with
1e-4 or 1e-3 the action spread collapsed within 20 batches on ``crossing``) and λ = 0.95.
The collected frames per batch default to ``--n-envs`` × 100 (one batch of 100 steps of
every world). Keys that an algorithm does not have (``entropy_coef`` for MASAC) are dropped
for it. Off-policy (MASAC): a replay memory of 200,000 frames (BenchMARL's 1,000,000 made
every checkpoint 445 MB) and 100 optimiser steps per batch (1,000 ran at 7 frames/s here).
``reward_scale`` is ours, not BenchMARL's: the task's rewards are multiplied by it
(TorchRL's ``RewardScaling``) so that returns are of order ten (a step's reward is
−‖z − z^d‖ [m] at 50 Hz, thousands over an episode); the logged returns and ``curve.json``
are in these scaled units."""


def _benchmarl():
    try:
        import benchmarl  # noqa: F401
    except ImportError:
        raise ValueError("--engine benchmarl needs the 'marl' extra (pip install -c "
                         "constraints.txt -e '.[marl]')") from None
    from benchmarl.algorithms import IppoConfig, MappoConfig, MasacConfig
    from benchmarl.experiment import ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    return {"mappo": MappoConfig, "ippo": IppoConfig, "masac": MasacConfig}, ExperimentConfig, \
        MlpConfig


# --- the task -------------------------------------------------------------------------------
def _task_base():
    """BenchMARL's ``TaskClass`` and ``Task`` (imported when first needed)."""
    from benchmarl.environments.common import Task, TaskClass

    return Task, TaskClass


def task_config(scenario: str, config: dict | None = None) -> dict:
    """The task config of ``scenario``: ``config`` checked (its scenario options are the
    scenario's own, the other keys :data:`TASK_KEYS`), default ``shield="none"``."""
    from unicycle_env.errors import OptionError
    from unicycle_env.safety.base import make_filter
    from unicycle_env.scenarios import make_scenario

    config = {"shield": "none", **(config or {})}
    make_filter(config["shield"])  # an unknown filter is an error now, not when envs are built
    options = {k: v for k, v in config.items() if k not in TASK_KEYS}
    try:
        make_scenario(scenario, **options)  # unknown options raise here, naming them
    except OptionError as exc:
        raise OptionError(f"{exc}; the task's own keys: "
                          f"{', '.join(k for k in TASK_KEYS if k != 'seed_offset')}") from None
    return config


def _make_task_classes():
    Task, TaskClass = _task_base()
    from torchrl.data import Composite
    from torchrl.envs import RewardScaling

    from unicycle_env.envs.torchrl_env import GROUP, TorchRLTrackingEnv

    class UnicycleTaskClass(TaskClass):  # type: ignore[valid-type, misc]  # (BenchMARL's)
        """A scenario of the package as a BenchMARL task (see :mod:`unicycle_env.train.marl`)."""

        def get_env_fun(self, num_envs, continuous_actions, seed, device):
            config = dict(self.config)
            offset = int(config.pop("seed_offset", 0))
            config.pop("reward_scale", None)  # a transform (get_env_transforms), not the env's
            scenario = self.name.lower()

            def make():
                env = TorchRLTrackingEnv(num_envs, scenario, device=device, **config)
                if seed is not None:
                    env.set_seed(int(seed) + offset)
                return env

            return make

        def get_env_transforms(self, env):
            scale = float(self.config.get("reward_scale", 1.0))
            if scale == 1.0:
                return []
            return [RewardScaling(loc=0.0, scale=scale, in_keys=[(GROUP, "reward")])]

        def supports_continuous_actions(self) -> bool:
            return True

        def supports_discrete_actions(self) -> bool:
            return False

        def has_render(self, env: Any) -> bool:
            return False

        def max_steps(self, env: Any) -> int:
            return env.max_steps

        def group_map(self, env):
            return env.group_map

        def _only(self, env, key):
            spec = env.full_observation_spec_unbatched.clone()
            for k in list(spec[GROUP].keys()):
                if k != key:
                    del spec[(GROUP, k)]
            del spec["state"]
            return spec

        def observation_spec(self, env):
            return self._only(env, "observation")

        def info_spec(self, env):
            return self._only(env, "info")

        def state_spec(self, env):
            return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

        def action_spec(self, env):
            return env.full_action_spec_unbatched

        def action_mask_spec(self, env):
            return None

        @staticmethod
        def env_name() -> str:
            return "unicycle"

        @staticmethod
        def log_info(batch: Any) -> dict[str, float]:
            info = batch.get(("next", GROUP, "info"))
            return {"safety/cost_rate": info["cost"].mean().item(),
                    "safety/shield_active_rate": info["shield_active"].mean().item(),
                    "safety/contact_rate": info["contact"].mean().item(),
                    "safety/min_distance": info["min_distance"].min().item(),
                    "tracking/error_mean": info["tracking_error"].mean().item()}

    class UnicycleTask(Task):  # type: ignore[valid-type, misc]  # (BenchMARL's, lazily)
        """The package's multi-agent scenarios as BenchMARL tasks."""

        CROSSING = None
        SWAP = None
        CLUTTER = None

        @staticmethod
        def associated_class():
            return UnicycleTaskClass

        def get_from_yaml(self, path: str | None = None) -> Any:
            """The task with its default config (``shield="none"``, the scenario's defaults),
            or the config in the yaml file ``path``."""
            config = {}
            if path is not None:
                from benchmarl.utils import _read_yaml_config

                config = dict(_read_yaml_config(path))
            return self.get_task(task_config(self.name.lower(), config))

        def get_task(self, config: dict | None = None) -> Any:
            return UnicycleTaskClass(self.name, task_config(self.name.lower(), config))

    UnicycleTaskClass.__module__ = UnicycleTask.__module__ = __name__
    UnicycleTaskClass.__qualname__, UnicycleTask.__qualname__ = ("UnicycleTaskClass",
                                                                 "UnicycleTask")
    return UnicycleTaskClass, UnicycleTask


def __getattr__(name: str) -> type:
    """``UnicycleTaskClass`` and ``UnicycleTask`` are built on first access, so that importing
    this module does not import BenchMARL (the CLI validates its options first)."""
    if name in ("UnicycleTaskClass", "UnicycleTask"):
        if "UnicycleTaskClass" not in globals():
            cls, task = _make_task_classes()
            globals().update(UnicycleTaskClass=cls, UnicycleTask=task)
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --- hyperparameters ------------------------------------------------------------------------
def _sections(algo: str) -> dict[str, dict[str, Any]]:
    """BenchMARL's defaults of ``algo`` by section: ``experiment``, ``algorithm``, ``model``."""
    algos, ExperimentConfig, MlpConfig = _benchmarl()
    exp = {f.name: getattr(ExperimentConfig.get_from_yaml(), f.name)
           for f in dataclasses.fields(ExperimentConfig) if f.name not in _OURS}
    alg = dataclasses.asdict(algos[algo].get_from_yaml())
    model = {"num_cells": list(MlpConfig.get_from_yaml().num_cells)}
    return {"experiment": exp, "algorithm": alg, "model": model}


def resolve_hyperparameters(algo: str, n_envs: int, *overrides: dict) -> dict[str, Any]:
    """The flat hyperparameters of a BenchMARL run: BenchMARL's defaults, then
    :data:`DEFAULTS`, then ``overrides`` (later wins). Unknown keys or values of another type
    than the default's raise ``ValueError`` naming the allowed keys."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS} with --engine benchmarl, got {algo!r}")
    sections = _sections(algo)
    hp: dict[str, Any] = {}
    for values in sections.values():
        hp.update(values)
    hp["reward_scale"] = 1.0  # ours (the task's RewardScaling), not BenchMARL's
    hp.update({k: v for k, v in DEFAULTS.items() if k in hp})
    hp["on_policy_collected_frames_per_batch"] = 100 * n_envs
    hp["off_policy_collected_frames_per_batch"] = 100 * n_envs
    for extra in overrides:
        for key, value in extra.items():
            if key not in hp:
                raise ValueError(f"unknown hyperparameter {key!r} for {algo} (BenchMARL); "
                                 f"allowed: {', '.join(sorted(hp))}")
            hp[key] = _checked(algo, key, value, hp[key])
    return hp


POSITIVE = ("lr", "reward_scale", "gamma", "adam_eps", "polyak_tau", "clip_epsilon",
            "clip_grad_val")
"""Float hyperparameters that must be > 0 (every integer one must be >= 1, ``gamma`` and
``lmbda`` at most 1)."""


def _checked(algo: str, key: str, value: Any, default: Any) -> Any:
    """``value`` for ``key`` if it has the default's type and an allowed value, else
    ``ValueError`` naming the key and what is allowed."""
    def bad(kind):
        return ValueError(f"hyperparameter {key!r} of {algo} must be {kind}, got {value!r}")

    def is_int(v):
        return isinstance(v, int) and not isinstance(v, bool)

    def is_number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if key == "num_cells":
        if not isinstance(value, list) or not all(is_int(v) and v >= 1 for v in value):
            raise bad("a list of layer sizes (integers >= 1)")
        return value
    if default is None or isinstance(default, (dict, list, str)):
        if default is not None and not isinstance(value, type(default)):
            raise bad(f"a {type(default).__name__}")
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if is_int(default):
        if not is_int(value) or (default >= 1 and value < 1):
            raise bad("an integer" + (" >= 1" if default >= 1 else ""))
        return value
    if not is_number(value):
        raise bad("a finite number")
    if key in POSITIVE and value <= 0:
        raise bad("a number > 0")
    if key in ("gamma", "lmbda") and not 0 <= value <= 1:
        raise bad("a number in [0, 1]")
    return float(value)


# --- the run --------------------------------------------------------------------------------
def _experiment(options: dict, hp: dict, out: Path, restore: Path | None) -> Any:
    """BenchMARL's ``Experiment`` for the run's options (restored from ``restore``)."""
    algos, ExperimentConfig, MlpConfig = _benchmarl()
    from benchmarl.experiment import Experiment

    (out / "benchmarl").mkdir(parents=True, exist_ok=True)
    sections = _sections(options["algo"])
    exp = ExperimentConfig.get_from_yaml()
    for key in sections["experiment"]:
        setattr(exp, key, hp[key])
    per_batch = hp["on_policy_collected_frames_per_batch" if options["algo"] != "masac"
                  else "off_policy_collected_frames_per_batch"]
    every = -(-options["checkpoint_every"] // per_batch) * per_batch
    loggers = ["csv"]
    try:
        import tensorboard  # noqa: F401

        loggers.append("tensorboard")
    except ImportError:
        print("tensorboard is not installed; no TensorBoard logs", file=sys.stderr)
    exp.__dict__.update(
        sampling_device="cpu", train_device="cpu", buffer_device="cpu",
        max_n_iters=None, max_n_frames=int(options["timesteps"]),
        on_policy_n_envs_per_worker=options["n_envs"],
        off_policy_n_envs_per_worker=options["n_envs"], render=False, loggers=loggers,
        create_json=False, save_folder=str(out / "benchmarl"),
        restore_file=None if restore is None else str(restore),
        checkpoint_interval=every, checkpoint_at_end=True, keep_checkpoints_num=3,
        evaluation_interval=every, prefer_continuous_actions=True)
    algorithm = algos[options["algo"]].get_from_yaml()
    for key in sections["algorithm"]:
        setattr(algorithm, key, hp[key])
    model = MlpConfig.get_from_yaml()
    model.num_cells = list(hp["num_cells"])
    config = dict(options["scenario_options"], shield=options["shield"],
                  max_steps=options["max_episode_steps"],
                  n_neighbours=options["n_neighbours"], action_type=options["action_type"],
                  termination_penalty=bool(options.get("termination_penalty", False)),
                  termination_discount=(float(hp["gamma"]) if options.get(
                      "termination_penalty") else 1.0),
                  reward_scale=float(hp["reward_scale"]))
    if restore is not None:
        config["seed_offset"] = _frames_of(restore)
    task = __getattr__("UnicycleTaskClass")(options["scenario"].upper(),
                                            task_config(options["scenario"], config))
    return Experiment(task=task, algorithm_config=algorithm, model_config=model,
                      seed=int(options["seed"]), config=exp)


NOTICES = (("SyncDataCollector has been deprecated", DeprecationWarning),
           ("Creating .*WeightUpdater which inherits", DeprecationWarning),
           ("No episode terminated this iteration", UserWarning))
"""TorchRL's and BenchMARL's notices that say nothing about the run (a renamed class, and "no
episode ended in this batch", normal when episodes are longer than a batch): not shown."""


def _quiet_notices() -> None:
    import warnings

    for message, category in NOTICES:
        warnings.filterwarnings("ignore", message=message, category=category)


def _frames_of(checkpoint: Path) -> int:
    return int(checkpoint.stem.rpartition("_")[2])


def latest_checkpoint(out: Path) -> Path | None:
    """The checkpoint of the most frames of the run in ``out`` — in its own experiment folder,
    the one ``args.json`` records, never another experiment's — or None."""
    args = out / "args.json"
    if not args.is_file():
        return None
    folder = read_json(args, "the run's options").get("experiment_folder")
    if not folder:
        return None
    found = sorted((out / folder / "checkpoints").glob("checkpoint_*.pt"), key=_frames_of)
    return found[-1] if found else None


def _curve(folder: Path) -> dict:
    """The learning curve from BenchMARL's CSV logs: frames and mean episode return."""
    def column(name):
        files = sorted(folder.glob(f"**/scalars/{name}.csv"))
        if not files:
            return []
        rows = [line.split(",") for line in files[0].read_text().splitlines() if line]
        return [(int(float(r[0])), float(r[1])) for r in rows]

    def as_int(pairs):
        return [(step, int(value)) for step, value in pairs]

    ret = dict(column("collection_agents_reward_episode_reward_mean"))
    frames = dict(as_int(column("counters_total_frames")))
    steps = sorted(set(ret) & set(frames))
    return {"frames": [frames[s] for s in steps], "episode_return": [ret[s] for s in steps]}


def train_benchmarl(options: dict, overrides: tuple[dict, ...], saved: dict | None,
                    out: Path, quiet: bool = False, threads: int = 1) -> dict:
    """Run (or, with ``saved`` — the run's ``args.json`` — resume) a BenchMARL run of
    ``unicycle train`` in ``out``; returns ``run.json``'s content. ``options`` are the run's
    (checked by :func:`unicycle_env.train.train.train`), ``overrides`` the ``--config`` table and
    the ``--hp`` values of a new run; ``threads`` torch's intra-op threads (a property of the
    machine, not of the run: not recorded)."""
    if quiet:  # read by tqdm when it is imported (with BenchMARL, just below)
        os.environ["TQDM_DISABLE"] = "1"
        import logging

        logging.getLogger("torchrl").setLevel(logging.WARNING)
    _quiet_notices()
    if saved is None:
        hp = resolve_hyperparameters(options["algo"], options["n_envs"], *overrides)
    else:
        hp = resolve_hyperparameters(options["algo"], options["n_envs"],
                                     saved["hyperparameters"])
    restore = latest_checkpoint(out) if saved is not None else None
    if saved is not None and restore is None:
        print(f"{out}: no checkpoint yet, starting from frame 0", file=sys.stderr)
        shutil.rmtree(out / "benchmarl", ignore_errors=True)
    if restore is not None and _frames_of(restore) >= int(options["timesteps"]):
        raise ValueError(f"--timesteps {options['timesteps']}: the run has already trained "
                         f"{_frames_of(restore)} frames, nothing to do; give a larger total")
    import torch

    torch.set_num_threads(threads)
    experiment = _experiment(options, hp, out, restore)
    folder = str(Path(experiment.folder_name).resolve().relative_to(out.resolve()))
    if saved is None:
        import benchmarl
        import numpy as np
        import torchrl

        atomic_write_json(out / "args.json", {
            "options": options, "hyperparameters": hp, "experiment_folder": folder,
            "versions": {"python": platform.python_version(), "numpy": np.__version__,
                         "torch": torch.__version__, "torchrl": torchrl.__version__,
                         "benchmarl": getattr(benchmarl, "__version__", "unknown")}})
    elif (options["timesteps"] != saved["options"]["timesteps"]
          or saved.get("experiment_folder") != folder):
        atomic_write_json(out / "args.json", {**saved, "options": options,
                                              "experiment_folder": folder})
    _link_tensorboard(experiment, out)
    start = experiment.total_frames
    t0 = time.perf_counter()
    experiment.run()
    wall = time.perf_counter() - t0
    import io

    import torch

    buf = io.BytesIO()
    torch.save(copy.deepcopy(experiment.policy).cpu(), buf)
    atomic_write_bytes(out / "policy.pt", buf.getvalue())
    curve = _curve(Path(experiment.folder_name))
    atomic_write_json(out / "curve.json", curve)
    if curve["frames"]:
        from .figures import learning_curves

        learning_curves({options["algo"]: curve}, out / "curve.png",
                        f"{options['algo']} on {options['scenario']} "
                        f"{options['scenario_options']}, shield {options['shield']}")
    env = experiment.test_env
    n_agents = len(experiment.group_map["agents"])
    run = {"engine": "benchmarl", "algo": options["algo"], "env": options["env"],
           "scenario": options["scenario"], "scenario_options": options["scenario_options"],
           "agents": "all", "n_agents": n_agents, "shield": options["shield"],
           "trained_through_shield": options["trained_through_shield"],
           "action_type": options["action_type"], "n_neighbours": options["n_neighbours"],
           "observation_dim": int(env.observation_spec["agents", "observation"].shape[-1]),
           "share_policy_params": bool(hp["share_policy_params"]),
           "timesteps": int(experiment.total_frames), "frames": int(experiment.total_frames),
           "agent_steps": int(experiment.total_frames) * n_agents, "wall_time_s": wall,
           "frames_this_session": int(experiment.total_frames - start),
           "fps": (experiment.total_frames - start) / max(wall, 1e-9),
           "normalized": False, "experiment_folder": folder,
           "mean_episode_return_last": (curve["episode_return"][-1]
                                        if curve["episode_return"] else None)}
    atomic_write_json(out / "run.json", run)
    return run


def _link_tensorboard(experiment: Any, out: Path) -> None:
    """Point ``tb/`` at BenchMARL's TensorBoard folder (a JSON note where links fail)."""
    folder = Path(experiment.folder_name).resolve()
    tb = out / "tb"
    if tb.is_symlink() or tb.is_file():
        tb.unlink()
    elif tb.exists():
        shutil.rmtree(tb)
    try:
        tb.symlink_to(folder.relative_to(out.resolve()), target_is_directory=True)
    except (OSError, ValueError):
        tb.mkdir(exist_ok=True)
        (tb / "WHERE.json").write_text(json.dumps({"tensorboard": str(folder)}))