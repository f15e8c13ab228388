"""``unicycle train``: Stable-Baselines3 PPO, SAC or TD3 on the tracking task, shielded or not;
or, with ``--engine benchmarl``, BenchMARL's MAPPO, IPPO or MASAC with every vehicle learning
(:mod:`unicycle_env.train.marl`: the run folder also holds ``policy.pt``, ``curve.json``,
``curve.png`` and BenchMARL's experiment in ``benchmarl/``; ``--timesteps`` then counts frames —
world steps — rounded up to whole batches of ``--n-envs`` × 100, and ``--hp`` takes BenchMARL's
keys).

``unicycle train --algo ppo --env circle --shield none --timesteps 200000 --n-envs 8 --seed 0
--out runs/ppo``. ``--env`` is a scenario name (see ``unicycle eval --help``) or the Gymnasium
id ``unicycle_env/Tracking-v0`` (its default scenario). ``--agents all`` trains one policy
shared by every vehicle of the scenario (parameter sharing: all vehicles of all ``--n-envs``
worlds are one SB3 VecEnv, see :mod:`unicycle_env.train.sb3`); ``--agents ego`` (default) trains
vehicle 0 while the others run law (10) with their scenario shields.

With ``--shield avoidance`` (alias ``on``) the learning vehicles' actions pass through the
avoidance law (16) inside every env step — or through any registered safety filter
(``--shield NAME``, ``--plugin FILE`` to register one): the policy is trained *through* the
shield and learns what it lets through (``args.json`` and ``run.json`` record ``"shield"`` and
``"trained_through_shield"``).

Hyperparameters: the per-algorithm table :data:`unicycle_env.train.sb3.DEFAULTS`, then a TOML or
JSON file (``--config FILE``: a flat table, or one table per algorithm such as ``[ppo]``), then
``--hp KEY=VALUE`` (a TOML value: ``--hp learning_rate=1e-4 --hp net_arch=[128,128]``); unknown
keys are errors. Scenario options: ``--option KEY=VALUE`` (``--option n_agents=4``).

Outputs in ``DIR`` (all atomic): ``args.json`` (options and resolved hyperparameters),
``checkpoints/`` every ``--checkpoint-every`` steps (model, normalisation, replay buffer,
env RNG; ``latest.json``), TensorBoard logs in ``tb/`` (with the ``learn`` extra's
``tensorboard``), and at the end ``model.zip``, ``normalization.json`` and ``run.json``.
``unicycle train --resume DIR [--timesteps N]`` continues from the last checkpoint up to the
run's (or the new) total: weights, optimiser, step count, normalisation, replay buffer and env
RNG are restored; episodes in flight at the checkpoint restart. A resumed run keeps its
options: any other option given with ``--resume`` must agree with ``args.json``. Every JSON
file of the run carries a sha256 of its content; one edited by hand or damaged (``args.json``,
``checkpoints/latest.json``, ...) is an error, never trusted; ``latest.json`` records the run
its checkpoints belong to (a hash of the options but ``timesteps``, and of the
hyperparameters) and the sha256 of each checkpoint file, so another run's checkpoint folder,
or another run's model zip copied over one of this run's, is refused before any step
(Stable-Baselines3 runs; a BenchMARL run resumes from BenchMARL's own checkpoints, which carry
no such record).

``--out`` is checked before any work and before Stable-Baselines3 is imported: it must be, or
be creatable as, a writable folder, and must not hold a run (``args.json``: continue it with
``--resume``) or other outputs of ours, unless ``--overwrite``, which deletes them (``tb/``
included) and starts over. Counts must be >= 1 (``--n-neighbours`` >= 0, ``--seed`` >= 0).
Errors are one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import platform
import sys
import time
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from unicycle_env.actions import ACTION_TYPES

from ._args import (
    add_dataclass_options,
    check_minimums,
    make_parser,
    parse_assignments,
    parse_into,
    run_cli,
)
from .algos import BENCHMARL_ALGOS, ENGINES, SB3_ALGOS, check_engine, sb3_class_name
from .io import (
    atomic_write_bytes,
    atomic_write_json,
    claim_out,
    differences,
    read_json,
    remove_folders,
    validate_out,
)
from .plugins import (
    ENV_VAR,
    canonical_plugins,
    changed_plugins,
    load_plugins,
    parse_shields,
    plugin_field,
    plugin_fingerprints,
)

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

    from .sb3 import SB3VecEnv

__all__ = ["TrainArgs", "OUTPUTS", "train", "main"]

OUTPUTS = ("args.json", "run.json", "model.zip", "normalization.json", "checkpoints/latest.json",
           "checkpoints/model_*.zip", "checkpoints/normalization_*.json",
           "checkpoints/replay_*.pkl")
"""The files of a run folder (besides the TensorBoard logs in ``tb/``)."""

MARL_OUTPUTS = ("policy.pt", "curve.json", "curve.png", "benchmarl/*/config.pkl",
                "benchmarl/*/checkpoints/checkpoint_*.pt")
"""The files a BenchMARL run adds (:mod:`unicycle_env.train.marl`; its experiment is in
``benchmarl/``)."""

ENV_ID = "unicycle_env/Tracking-v0"
RESIDUAL_BASES = ("tracking", "tracking-resolve", "tracking-detour")
"""The base policies of ``--residual``: law (10), with the tangential or the detour rule of
:mod:`unicycle_env.agents.resolve`."""


@dataclasses.dataclass
class TrainArgs:
    """Options of ``unicycle train``."""

    algo: str = dataclasses.field(default="ppo", metadata={
        "help": "algorithm: ppo, sac, td3 (--engine sb3); mappo, ippo, masac (--engine "
                "benchmarl)", "choices": [*SB3_ALGOS, *BENCHMARL_ALGOS]})
    engine: str = dataclasses.field(default="sb3", metadata={
        "help": "sb3: Stable-Baselines3 (the learn extra); benchmarl: BenchMARL over the "
                "batched TorchRL env, every vehicle learning (the marl extra)",
        "choices": list(ENGINES)})
    env: str = dataclasses.field(default="circle", metadata={
        "help": f"scenario name or the Gymnasium id {ENV_ID}; a task mix: several, "
                "comma-separated, each NAME or NAME:KEY=VALUE[:KEY=VALUE...] (--n-envs worlds "
                "of each)"})
    agents: str = dataclasses.field(default="ego", metadata={
        "help": "ego: vehicle 0 learns; all: one policy shared by every vehicle",
        "choices": ["ego", "all"]})
    shield: str = dataclasses.field(default="none", metadata={
        "help": "train through this safety filter (one registered name: none, avoidance, or a "
                "--plugin's; on = avoidance, off = none)"})
    timesteps: int | None = dataclasses.field(default=None, metadata={
        "help": "total env steps over all sub-envs [-] (default 50000; on --resume the run's; "
                "--engine benchmarl: frames, one step of one world, in whole batches)",
        "min": 1})
    n_envs: int = dataclasses.field(default=8, metadata={
        "help": "worlds stepped together [-] (with --agents all each gives N sub-envs)",
        "min": 1})
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of model and env [-]",
                                                       "min": 0})
    out: str = dataclasses.field(default="results/train", metadata={"help": "run folder"})
    resume: str | None = dataclasses.field(default=None, metadata={
        "help": "continue the run in this folder from its last checkpoint, with its options"})
    overwrite: bool = dataclasses.field(default=False, metadata={
        "help": "delete the run in --out (its files and tb/) and start a new one"})
    config: str | None = dataclasses.field(default=None, metadata={
        "help": "TOML or JSON file of hyperparameters"})
    max_episode_steps: int = dataclasses.field(default=1000, metadata={
        "help": "time limit per episode [steps of control_dt] (a truncation, bootstrapped; "
                "set it to the scenario's duration / control_dt to train whole episodes)",
        "min": 1})
    checkpoint_every: int = dataclasses.field(default=20000, metadata={
        "help": "env steps between checkpoints [-]", "min": 1})
    action_type: str = dataclasses.field(default="acceleration", metadata={
        "help": "action space", "choices": list(ACTION_TYPES)})
    n_neighbours: int = dataclasses.field(default=4, metadata={
        "help": "nearest sensed entities in the observation [-]", "min": 0})
    termination_penalty: bool = dataclasses.field(default=False, metadata={
        "help": "training reward: a terminating episode (contact, arena, over-speed) also pays "
                "the tracking penalty of the steps left to --max-episode-steps (discounted by "
                "the run's gamma), so a policy cannot shorten its penalty by leaving the arena"})
    constrained: bool = dataclasses.field(default=False, metadata={
        "help": "the envs' constrained-RL configuration: the safety cost apart from the reward "
                "(in the step infos only) and a contact charged as cost instead of ending the "
                "episode (always on with --algo ppo-lagrangian)"})
    stagger: bool = dataclasses.field(default=False, metadata={
        "help": "start each world's first episode at a random share of --max-episode-steps, so "
                "that rollouts see every phase of an episode at once (otherwise all worlds "
                "start and time out together)"})
    residual: str | None = dataclasses.field(default=None, metadata={
        "help": "learn a bounded correction on top of this base policy instead of an action "
                "(unicycle_env.agents.residual): the policy's input is the observation with the "
                "base action appended", "choices": list(RESIDUAL_BASES)})
    residual_scale: float = dataclasses.field(default=0.5, metadata={
        "help": "bound of the residual correction per action entry [-] (in (0, 2])"})
    residual_fade: float = dataclasses.field(default=0.3, metadata={
        "help": "the residual correction fades as (error/this)^2 within this distance of the "
                "reference [m] (0: no fade), so law (10) alone holds a vehicle at its goal"})
    threads: int = dataclasses.field(default=1, metadata={
        "help": "torch threads of the training [-] (1: no oversubscription beside the "
                "collector on small machines)", "min": 1})
    quiet: bool = dataclasses.field(default=False, metadata={"help": "no progress line"})
    plugin: str = plugin_field()


def _read_config(path: str | None, algo: str) -> dict:
    if path is None:
        return {}
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"--config {path}: file not found")
    try:
        if p.suffix == ".json":
            data = json.loads(p.read_text())
        elif p.suffix == ".toml":
            data = tomllib.loads(p.read_text())
        else:
            raise ValueError(f"--config must be a .toml or .json file, got {path}")
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"--config {path} is not valid: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path} must hold a table of hyperparameters")
    if any(k in SB3_ALGOS + BENCHMARL_ALGOS for k in data):
        data = data.get(algo, {})
        if not isinstance(data, dict):
            raise ValueError(f"--config {path}: [{algo}] must be a table of hyperparameters")
    return dict(data)


def _scenario(env: str) -> str:
    """The scenario ``--env`` names; several, comma-separated, make a task mix (one policy
    trained on all of them, ``--n-envs`` worlds of each), each ``NAME`` or
    ``NAME:KEY=VALUE[:KEY=VALUE...]`` with options of its own over the ``--option`` ones
    (``crossing:n_agents=4,swap:n_agents=4,crossing:n_agents=8``)."""
    import gymnasium as gym

    import unicycle_env  # noqa: F401 - registers the id

    if "," in env or ":" in env and not env.startswith("unicycle_env/"):
        from unicycle_env.scenarios import task_items, task_specs

        tasks = task_specs(env, what="--env")  # (more worlds of one task: --n-envs)
        if any(name.startswith("unicycle_env/") for name, _ in tasks):
            raise ValueError(f"--env {env!r}: a task mix lists scenario names, not the "
                             f"Gymnasium id {ENV_ID}")
        for name, _ in tasks:
            _scenario(name)
        return ",".join(task_items(env, "--env"))  # (a TOML value keeps its own commas)
    if env.startswith("unicycle_env/"):
        if env not in gym.registry:
            raise ValueError(f"--env {env!r} is not registered; allowed ids: {ENV_ID}")
        return gym.registry[env].kwargs.get("scenario", "paper-example1")
    from unicycle_env.scenarios import SCENARIOS

    if env not in SCENARIOS:
        raise ValueError(f"--env must be {ENV_ID}, a scenario ({', '.join(SCENARIOS)}) or "
                         f"several, comma-separated, got {env!r}")
    return env


def training_tasks(options: dict) -> list[tuple[str, dict]]:
    """``(scenario name, its options)`` of each task of a run (one unless a mix): the run's
    ``--option`` values under each task's own (:func:`unicycle_env.scenarios.task_specs`)."""
    from unicycle_env.scenarios import task_specs

    return task_specs(options["scenario"], options["scenario_options"])


def make_training_env(options: dict, hp: dict,
                      ) -> tuple[VecEnv, SB3VecEnv, VecNormalize | None]:
    """``(vec_env, sb3_vec, normalizer)`` for the saved options of a run."""
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from unicycle_env.envs.vector import TrackingVectorEnv
    from unicycle_env.scenarios import make_scenario

    from .sb3 import SB3VecEnv

    # The scenario is built first, so --option can only set the scenario's own options.
    scenarios = [make_scenario(name, **opts) for name, opts in training_tasks(options)]
    parts = [TrackingVectorEnv(options["n_envs"], scenario, agents=options["agents"],
                               shield=options["shield"], action_type=options["action_type"],
                               n_neighbours=options["n_neighbours"],
                               max_episode_steps=options["max_episode_steps"],
                               termination_penalty=bool(options.get("termination_penalty",
                                                                    False)),
                               termination_discount=(float(hp["gamma"]) if options.get(
                                   "termination_penalty") else 1.0),
                               constrained=bool(options.get("constrained", False)))
             for scenario in scenarios]
    sb = SB3VecEnv(parts[0] if len(parts) == 1 else parts,
                   stagger=bool(options.get("stagger", False)))
    inner: VecEnv = sb
    if options.get("residual"):
        from unicycle_env.agents.registry import make_policy

        from .sb3 import ResidualVecEnv

        if options["action_type"] == "wheel_torque" and len(scenarios) > 1:
            from unicycle_env.agents.named import shared_params

            if len({tuple(shared_params(sc).as_dict().items()) for sc in scenarios}) > 1:
                raise ValueError("--residual with wheel-torque actions acts through the "
                                 "vehicles' parameters: the tasks of the mix must share them")
        base = make_policy(options["residual"], scenarios[0], options["action_type"],
                           control_dt=parts[0].world.dt)
        inner = ResidualVecEnv(sb, base, options["residual_scale"],
                               options.get("residual_fade", 0.0))
    env: VecEnv = VecMonitor(inner)
    if options.get("algo") == "ppo-lagrangian":
        from .lagrangian import LagrangeMultiplier, LagrangianVecEnv

        env = LagrangianVecEnv(env, LagrangeMultiplier(hp["cost_limit"], hp["lagrangian_lr"],
                                                       hp["lambda_init"], hp["lambda_max"]))
    normalizer = None
    if hp["normalize_obs"] or hp["normalize_reward"]:
        normalizer = env = VecNormalize(env, norm_obs=hp["normalize_obs"],
                                        norm_reward=hp["normalize_reward"], clip_obs=10.0,
                                        gamma=hp["gamma"])
    return env, sb, normalizer


def _new_options(args: TrainArgs, scenario_options: dict) -> dict:
    options = {k: v for k, v in dataclasses.asdict(args).items()
               if k not in ("resume", "quiet", "config", "overwrite", "threads")}
    if args.engine == "benchmarl":
        options["agents"] = "all"  # every vehicle learns
    if args.algo == "ppo-lagrangian":
        options["constrained"] = True  # the cost is the constraint's, not the reward's
    options.update(timesteps=50_000 if args.timesteps is None else args.timesteps,
                   scenario=_scenario(args.env),
                   scenario_options=scenario_options,
                   trained_through_shield=args.shield != "none",
                   plugin_sha256=plugin_fingerprints(args.plugin))
    return options


def _check_resumed(out: Path, saved: dict, args: TrainArgs, given: frozenset,
                   hp_overrides: dict, scenario_options: dict) -> None:
    """Options given with ``--resume`` must agree with the run's (``args.json``)."""
    if args.overwrite:
        raise ValueError("--overwrite cannot be combined with --resume (a resumed run keeps "
                         "its files)")
    if "out" in given and Path(args.out).resolve() != out.resolve():
        raise ValueError(f"--out {args.out} and --resume {out} name different folders; a "
                         "resumed run writes into its own folder")
    options, hp = saved["options"], saved["hyperparameters"]
    mine = {k: getattr(args, k) for k in given
            if k in options and k not in ("out", "timesteps")}
    if "option" in given:
        mine["scenario_options"] = scenario_options
    theirs = {k: options[k] for k in mine}
    overrides = {**_read_config(args.config, options["algo"]), **hp_overrides}
    for key, value in overrides.items():
        mine[f"--hp {key}"], theirs[f"--hp {key}"] = value, hp.get(key)
    if mine != theirs:
        raise ValueError(f"--resume {out}: a resumed run keeps its options, these differ "
                         f"({differences(theirs, mine)}); only --timesteps may change")


def train(args: TrainArgs, hp_overrides: dict, scenario_options: dict,
          given: frozenset = frozenset()) -> dict:
    """Run (or resume) the training the options describe; returns ``run.json``'s content.
    ``given``: the options given on the command line (checked against a resumed run's)."""
    check_minimums(args)
    if args.resume is None:
        check_engine(args.engine, args.algo)
        if args.residual is not None:
            from unicycle_env.agents.residual import check_fade, check_scale

            check_scale(args.residual_scale)
            check_fade(args.residual_fade)
            if args.engine != "sb3":
                raise ValueError("--residual trains an SB3 policy (--engine sb3)")
        else:
            lone = [f"--{k.replace('_', '-')}" for k in ("residual_scale", "residual_fade")
                    if k in given]
            if lone:
                raise ValueError(f"{' and '.join(lone)} set the correction of --residual; give "
                                 "--residual BASE with them")
        if args.engine == "benchmarl":
            unsupported = [f"--{k}" for k in ("constrained", "stagger") if getattr(args, k)]
            if unsupported:
                raise ValueError(f"{', '.join(unsupported)}: options of --engine sb3 (the SB3 "
                                 "training env); BenchMARL's task config does not take them")
            if "," in args.env or ":" in args.env and not args.env.startswith("unicycle_env/"):
                raise ValueError("--engine benchmarl trains on one scenario: a task mix "
                                 "(commas or NAME:KEY=VALUE) is an --engine sb3 option; give "
                                 "the scenario's options with --option")
        if args.engine == "benchmarl" and "agents" in given and args.agents != "all":
            raise ValueError("--engine benchmarl trains every vehicle: --agents all (or leave "
                             "--agents out)")
    args = dataclasses.replace(args, plugin=canonical_plugins(args.plugin))
    if args.resume is None:
        load_plugins([args.plugin])
        args = dataclasses.replace(args, shield=parse_shields(args.shield, single=True)[0])
    if args.resume is not None:
        out = validate_out(args.resume, "--resume")
        saved = read_json(out / "args.json", "the run's options",
                          ("options", "hyperparameters"))
        # The run's plugins, checked before they run: unchanged, and no others added.
        changed = changed_plugins(saved["options"].get("plugin_sha256", {}))
        if changed:
            raise ValueError(f"--resume {out}: plugin(s) of the run changed since it was "
                             f"trained ({', '.join(changed)}); restore them or train a new run")
        theirs = set(filter(None, saved["options"].get("plugin", "").split(",")))
        extra = set(filter(None, args.plugin.split(","))) - theirs
        if extra:
            raise ValueError(f"--resume {out}: plugin(s) {sorted(extra)} (--plugin or "
                             f"${ENV_VAR}) were not part of the run; resume without them")
        load_plugins([saved["options"].get("plugin", "")])  # the run's filter, scenario, ...
        args = dataclasses.replace(args, shield=parse_shields(args.shield, single=True)[0])
        _check_resumed(out, saved, args, given, hp_overrides, scenario_options)
        options = dict(saved["options"])
        if args.timesteps is not None:
            options["timesteps"] = args.timesteps  # the new total is kept for later resumes
    else:
        out = validate_out(args.out)
        options = _new_options(args, scenario_options)
        if not args.overwrite and (out / "args.json").exists():
            saved = read_json(out / "args.json", f"a run in --out {out}; give --overwrite to "
                              "replace it", ("options",))
            diff = differences(saved["options"], options)
            raise ValueError(f"--out {out} already holds a run (args.json, "
                             f"{'other options: ' + diff if diff else 'the same options'}); "
                             f"continue it with --resume {out}, give --overwrite to replace "
                             "it, or choose another --out")
        claim_out(out, command="train", args=options, files=OUTPUTS + MARL_OUTPUTS,
                  overwrite=args.overwrite)
        if args.overwrite:
            remove_folders(out, ("tb", "benchmarl"))
    from .progress import _listen_compiles

    # the envs are built (and reset: the first step kernel call) before the progress starts
    _listen_compiles(None if args.quiet else "train", sys.stderr)
    if options.get("engine", "sb3") == "benchmarl":
        from .marl import train_benchmarl

        overrides = () if args.resume is not None else (
            _read_config(args.config, args.algo), hp_overrides)
        return train_benchmarl(options, overrides, saved if args.resume is not None else None,
                               out, quiet=args.quiet, threads=args.threads)
    from .sb3 import (
        CheckpointCallback,
        ProgressCallback,
        build_model,
        check_checkpoint,
        normalization_state,
        resolve_hyperparameters,
        restore_normalization,
        run_identity,
    )

    if args.resume is not None:
        hp = resolve_hyperparameters(options["algo"], saved["hyperparameters"])
    else:
        hp = resolve_hyperparameters(args.algo, _read_config(args.config, args.algo),
                                     hp_overrides)
    import torch

    torch.set_num_threads(args.threads)  # the same weights whatever the machine's cores
    env, sb, normalizer = make_training_env(options, hp)
    tb = _tensorboard_dir(out)
    ckpt_dir = out / "checkpoints"
    import stable_baselines3 as sb3

    cls = getattr(sb3, sb3_class_name(options["algo"]))
    from stable_baselines3.common.vec_env import unwrap_vec_wrapper

    from .lagrangian import LagrangianCallback, LagrangianVecEnv

    lagrangian = unwrap_vec_wrapper(env, LagrangianVecEnv)
    if args.resume is not None and (ckpt_dir / "latest.json").exists():
        entry = read_json(ckpt_dir / "latest.json", "the checkpoint index",
                          ("timesteps", "model", "env_rng"))
        check_checkpoint(ckpt_dir, entry, run_identity(saved["options"], hp))
        model = cls.load(ckpt_dir / entry["model"], env=env, device="cpu", tensorboard_log=tb)
        if normalizer is not None and "normalization" in entry:
            restore_normalization(normalizer, read_json(ckpt_dir / entry["normalization"],
                                                        "normalisation statistics"))
        if "replay_buffer" in entry:
            model.load_replay_buffer(ckpt_dir / entry["replay_buffer"])
        if lagrangian is not None and "lagrangian" in entry:
            lagrangian.multiplier.value = float(entry["lagrangian"]["lambda"])
        # load() re-seeds the env; keep the saved generator so episodes continue from it.
        sb._reset_seeds()
        sb.rng_state = entry["env_rng"]
        sb.stagger = False  # the worlds were staggered when the run started, not at each resume
        reset = False
        if options["timesteps"] != saved["options"]["timesteps"]:
            atomic_write_json(out / "args.json", {**saved, "options": options})
    else:
        if args.resume is not None:
            print(f"{out}: no checkpoint yet, starting from step 0", file=sys.stderr)
        model = build_model(options["algo"], env, hp, options["seed"], tb)
        reset = True
        if args.resume is not None and options["timesteps"] != saved["options"]["timesteps"]:
            atomic_write_json(out / "args.json", {**saved, "options": options})
    if args.resume is None:  # written once the model is built, so a bad run leaves no folder
        import numpy as np
        import torch

        atomic_write_json(out / "args.json", {
            "options": options, "hyperparameters": hp,
            "versions": {"python": platform.python_version(), "numpy": np.__version__,
                         "torch": torch.__version__, "stable_baselines3": sb3.__version__}})
    total = int(options["timesteps"])
    remaining = total - (0 if reset else model.num_timesteps)
    label = (f"train {options['algo']} {options['scenario']} agents={options['agents']} "
             f"shield={options['shield']}")
    start = 0 if reset else model.num_timesteps
    # The curve so far (read now: a damaged curve.json stops the run before any work), kept up
    # to the checkpoint the run resumes from.
    old_curve = (read_json(out / "curve.json", "the learning curve")
                 if not reset and (out / "curve.json").exists() else None)
    every = (hp["n_steps"] if "n_steps" in hp else 100) * env.num_envs  # one PPO rollout
    progress = ProgressCallback(total, sb, label, enabled=not args.quiet, every=every)
    episode = options["max_episode_steps"] * env.num_envs

    def checkpoint_extra() -> dict:
        _write_curve(out, old_curve, progress.curve, start, options["algo"], episode)
        return {} if lagrangian is None else {
            "lagrangian": {"lambda": lagrangian.multiplier.value}}

    ckpt = CheckpointCallback(ckpt_dir, options["checkpoint_every"], sb, normalizer,
                              run=run_identity(options, hp), extra=checkpoint_extra)
    callbacks: list = [ckpt, progress]
    if lagrangian is not None:
        callbacks.append(LagrangianCallback(lagrangian, options["max_episode_steps"]))
    t0 = time.perf_counter()
    if remaining <= 0:
        print(f"{out}: the run has {model.num_timesteps} steps, already >= --timesteps "
              f"{total}; nothing to train (give a larger --timesteps to continue)",
              file=sys.stderr)
    if remaining > 0:
        model.learn(remaining, callback=callbacks, reset_num_timesteps=reset,
                    tb_log_name="run")
    wall = time.perf_counter() - t0
    buf = io.BytesIO()
    model.save(buf)
    atomic_write_bytes(out / "model.zip", buf.getvalue())
    if normalizer is not None:
        atomic_write_json(out / "normalization.json", normalization_state(normalizer))
    _write_curve(out, old_curve, progress.curve, start, options["algo"], episode)
    returns = [float(e["r"]) for e in model.ep_info_buffer]
    run = {"algo": options["algo"], "env": options["env"], "scenario": options["scenario"],
           "scenario_options": options["scenario_options"], "agents": options["agents"],
           "shield": options["shield"],
           "trained_through_shield": options["trained_through_shield"],
           "action_type": options["action_type"], "n_neighbours": options["n_neighbours"],
           "observation_dim": int(env.observation_space.shape[0]),  # type: ignore[index, unused-ignore]  # (Box)
           "timesteps": int(model.num_timesteps), "wall_time_s": wall,
           "frames_this_session": int(model.num_timesteps - start),
           "fps": (model.num_timesteps - start) / max(wall, 1e-9),
           "normalized": normalizer is not None,
           "mean_episode_return_last_100": (sum(returns) / len(returns)) if returns else None}
    if options.get("constrained"):
        run["constrained"] = True
    if lagrangian is not None:
        run["lagrangian"] = {"lambda": lagrangian.multiplier.value,
                             "cost_limit": hp["cost_limit"]}
    if options.get("residual"):
        run["residual"] = {"base": options["residual"], "scale": options["residual_scale"],
                           "fade": options["residual_fade"],
                           "control_dt": sb.venv.world.dt}
    atomic_write_json(out / "run.json", run)
    env.close()
    return run


def _write_curve(out: Path, old: dict | None, curve: dict, start: int, algo: str,
                 episode: int) -> None:
    """``curve.json`` (this session's points after those of the sessions before ``start``,
    when resumed: ``old``) and ``curve.png`` (smoothed over ``episode`` timesteps: one episode
    of every sub-env); written at every checkpoint and at the end."""
    if old is not None:
        keep = [i for i, f in enumerate(old["frames"]) if f <= start]
        curve = {k: [old[k][i] for i in keep] + list(v) for k, v in curve.items() if k in old}
    atomic_write_json(out / "curve.json", curve)
    if curve["frames"]:
        from .figures import training_curves

        frames = curve["frames"]
        step = (frames[-1] - frames[0]) / (len(frames) - 1) if len(frames) > 1 else episode
        training_curves(curve, out / "curve.png", title=f"unicycle train --algo {algo}",
                        window=max(1, round(episode / max(step, 1))))


def _tensorboard_dir(out: Path) -> str | None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        print("tensorboard is not installed (pip install -c constraints.txt -e '.[learn]'); "
              "no TensorBoard logs",
              file=sys.stderr)
        return None
    return str(out / "tb")


def build_parser(prog: str = "unicycle train") -> argparse.ArgumentParser:
    parser = make_parser(prog, __doc__)
    add_dataclass_options(parser, TrainArgs)
    parser.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE",
                        help="hyperparameter override (TOML value), repeatable")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="scenario option (TOML value), repeatable")
    return parser


def _given(prog: str, argv: Sequence[str] | None) -> frozenset:
    """The destinations of the options given on the command line."""
    parser = build_parser(prog)
    for action in parser._actions:
        action.default = argparse.SUPPRESS
    return frozenset(vars(parser.parse_args(argv)))


def main(argv: Sequence[str] | None = None, prog: str = "unicycle train") -> int:
    """Entry point of ``unicycle train`` / ``python -m unicycle_env.train.train``."""
    parser = build_parser(prog)
    ns = parser.parse_args(argv)
    args = parse_into(TrainArgs, parser, argv)

    def run() -> int:
        result = train(args, parse_assignments(ns.hp, "--hp"),
                       parse_assignments(ns.option, "--option"), _given(prog, argv))
        out = Path(args.resume or args.out)
        model = "policy.pt" if result.get("engine") == "benchmarl" else "model.zip"
        now = result.get("frames_this_session")
        done = f" ({now} in this session)" if now is not None and now != result["timesteps"] \
            else ""
        print(f"trained {result['timesteps']} steps{done} in {result['wall_time_s']:.1f} s "
              f"({result['fps']:.0f} steps/s); model: {out / model}")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
