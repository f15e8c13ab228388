"""``unicycle sweep``: training sweeps over seeds and hyperparameters, one ``unicycle train`` run
per trial, here one after another or as Ray Tune trials (``--ray``).

``unicycle sweep --config sweep.toml [--out DIR] [--ray local|auto|ADDRESS] [--workers N]``.
The TOML file holds up to three tables::

    [train]                      # options of unicycle train shared by every trial
    algo = "ppo"                 # (its option names with underscores: n_envs, max_episode_steps,
    env = "circle"               #  checkpoint_every, shield, agents, engine, plugin, ...)
    timesteps = 50000
    n_envs = 4
    checkpoint_every = 10000

    [train.hp]                   # hyperparameters, as --hp KEY=VALUE
    n_steps = 128

    [train.option]               # scenario options, as --option KEY=VALUE
    duration = 30.0

    [grid]                       # the trials: every combination of these lists
    seed = [0, 1, 2]             # an option of [train]
    "hp.learning_rate" = [3e-4, 1e-4]   # a hyperparameter (hp.NAME)
    # "option.NAME" = [...]      # a scenario option

    [eval]                       # optional: unicycle eval of each trained trial
    episodes = 20                # (episodes, shield, scenario, condition, seed, batch,
    shield = "both"              #  max_steps, control_dt, rule, columns; [eval.option]:
    max_steps = 500              #  its scenario options)

The trials are the product of the ``[grid]`` lists in the file's order (the last key varies
fastest); no ``[grid]`` is one trial. A grid key must not also be set in ``[train]`` (or
``[train.hp]``, ``[train.option]``); ``out``, ``resume``, ``overwrite``, ``quiet`` and
``config`` are the sweep's to set (hyperparameters go in ``[train.hp]``). ``[eval]`` plays
each trial's policy (its run folder) on the training scenario with its options unless it
gives ``scenario`` (and ``[eval.option]``); ``columns`` are the metrics ``sweep.md`` shows
per filter (default ``tracking_rmse,collision,violation``). Every key, type, count, choice,
scenario option and filter is checked before any work, and before Ray, Stable-Baselines3 or
torch is imported (the hyperparameters need the engine's table: they are checked once it is
imported, still before any work); errors are one line on stderr with exit status 2.

Outputs in ``DIR`` (default ``results/sweep``): ``trials/<name>/``, one ``unicycle train`` run
folder per trial (``args.json``, ``run.json``, ``model.zip``, ``checkpoints/``, TensorBoard
logs in ``tb/``; with ``[eval]`` the ``unicycle eval`` outputs in ``eval/``), named by its
index and grid values (``0-seed=0,hp.learning_rate=0.0003``); ``sweep.json`` (the sweep's
options, and per trial its grid values, ``status`` — done, failed or pending —, steps, mean
episode return of the last 100 episodes, wall time and every eval metric per filter with its
95 % interval), ``sweep.md`` (a table of the trials: grid values, steps, mean return, the
headline metrics per filter) and ``sweep.csv`` (one row per trial, every metric), all atomic
and rewritten as each trial finishes, from the trials' own folders (so they are the same
whichever way the trials ran). A trial that fails is recorded with its error (the traceback
in ``trials/<name>/error.txt``), the others still run; the command then exits with status 2.

Resumable: the same sweep started again skips the finished trials (``run.json`` and, with
``[eval]``, the eval summary of their model), continues interrupted ones from their last
checkpoint (``unicycle train --resume``) or evaluation checkpoint, and runs the rest. The
options are recorded in ``sweep.json``; another sweep into the same ``DIR`` is an error unless
``--overwrite``, which deletes the earlier sweep (its trial folders included). ``--ray`` and
``--workers`` say where the trials run, not what they compute: they are not recorded, so a
sweep started here resumes on Ray and the other way round.

``--ray``: each pending trial is a Ray Tune trial (1 CPU, at most ``--workers`` at once,
default the cluster's CPUs; a trial whose worker dies is retried and resumes from its
checkpoint), Ray started as ``unicycle certify --ray`` starts it (the checkout on the workers'
``PYTHONPATH``, one numba and one torch thread per trial). Tune's own state goes to
``DIR/tune/`` (replaced by each ``--ray`` run; the sweep resumes from the trial folders, not
from it). On a cluster, ``DIR`` must be on a file system every node shares. Needs the
``distributed`` extra; without ``--ray`` nothing but the ``learn`` extra is needed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import re
import sys
import time
import tomllib
import traceback
import typing
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from unicycle_env import scenarios as _scenarios

from ._args import add_dataclass_options, check_minimums, make_parser, parse_into, run_cli
from .algos import check_engine
from .distributed import MAX_RETRIES, check_ray_options, ray_field, workers_field
from .evaluate import EvalArgs, _fmt, evaluate, run_args
from .io import (
    atomic_write_json,
    atomic_write_text,
    claim_out,
    differences,
    read_json,
    remove_folders,
    run_record,
)
from .metrics import Metric, definitions, metrics, select_metrics
from .plugins import canonical_plugins, load_plugins, parse_conditions, parse_shields
from .progress import duration
from .train import TrainArgs, _scenario, train

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = ["SweepArgs", "OUTPUTS", "TRAIN_KEYS", "EVAL_KEYS", "HEADLINE", "TIMING", "MAX_TRIALS",
           "read_sweep", "trials", "trial_name", "run_trial", "sweep", "markdown", "table_csv",
           "main"]

OUTPUTS = ("sweep.json", "sweep.md", "sweep.csv")
"""The files a sweep writes into its ``--out`` (besides ``trials/`` and, with ``--ray``,
``tune/``)."""

_SWEEP_OWNED = ("out", "resume", "overwrite", "quiet", "config")
TRAIN_KEYS = tuple(f.name for f in dataclasses.fields(TrainArgs) if f.name not in _SWEEP_OWNED)
"""The options of ``unicycle train`` a sweep's ``[train]`` and ``[grid]`` may set."""

EVAL_KEYS = ("episodes", "shield", "scenario", "condition", "seed", "batch", "max_steps",
             "control_dt", "rule", "columns")
"""The options of ``unicycle eval`` a sweep's ``[eval]`` may set (``option``: a table of
scenario options)."""

HEADLINE = ("tracking_rmse", "collision", "violation")
"""The metrics ``sweep.md`` shows per filter unless ``[eval] columns`` names others."""

TIMING = ("wall_time_s", "fps", "step_time_us")
"""The fields of ``sweep.json`` that are measurements of the machine, not results."""

MAX_TRIALS = 10_000
"""The most trials a sweep may have (beyond it the grid is a typo, not a study)."""

_NAME_MAX = 100


@dataclasses.dataclass
class SweepArgs:
    """Options of ``unicycle sweep``."""

    config: str | None = dataclasses.field(default=None, metadata={
        "help": "the sweep's TOML file ([train], [train.hp], [train.option], [grid], [eval]; "
                "see above) (required)"})
    out: str = dataclasses.field(default="results/sweep", metadata={
        "help": "output folder: trials/<name>/ per trial, sweep.json, sweep.md, sweep.csv"})
    ray: str | None = ray_field()
    workers: int | None = workers_field()
    overwrite: bool = dataclasses.field(default=False, metadata={
        "help": "delete an earlier sweep in --out (its trial folders included) and start over"})
    quiet: bool = dataclasses.field(default=False, metadata={
        "help": "no progress lines of the trials' training and evaluation (the line per "
                "trial stays)"})


# --- the TOML file -----------------------------------------------------------------------------
def _kind(tp: Any) -> tuple[type, str]:
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    tp = args[0] if args else tp
    return tp, {bool: "true or false", int: "an integer", float: "a number",
                str: "a string"}.get(tp, tp.__name__)


def _checked(cls: type[DataclassInstance], key: str, value: Any, where: str) -> Any:
    """``value`` of the field ``key`` of ``cls`` with its type and choices checked."""
    field = {f.name: f for f in dataclasses.fields(cls)}[key]
    tp, kind = _kind(typing.get_type_hints(cls)[key])
    ok = (isinstance(value, bool) if tp is bool else
          isinstance(value, int) and not isinstance(value, bool) if tp is int else
          isinstance(value, (int, float)) and not isinstance(value, bool) if tp is float else
          isinstance(value, tp))
    if not ok:
        raise ValueError(f"{where} {key} must be {kind}, got {json.dumps(value, default=str)}")
    choices = field.metadata.get("choices")
    if choices and value not in choices:
        raise ValueError(f"{where} {key} must be one of {', '.join(choices)}, got {value!r}")
    return float(value) if tp is float else value


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ValueError(f"{where} must be a table, got {json.dumps(value, default=str)}")
    return dict(value)


def _unknown(keys: Iterable[str], allowed: Sequence[str], where: str, why: str = "") -> None:
    bad = [k for k in keys if k not in allowed]
    if bad:
        raise ValueError(f"{where} has unknown key(s) {', '.join(bad)}{why}; allowed: "
                         f"{', '.join(allowed)}")


def _owned(keys: Iterable[str], where: str) -> str:
    owned = [k for k in keys if k in _SWEEP_OWNED]
    if not owned:
        return ""
    return (f" ({', '.join(owned)}: set by the sweep, one run folder per trial in --out"
            + ("; hyperparameters go in [train.hp]" if "config" in owned else "") + ")")


def _numbers_as_floats(value):
    """``value`` with every int (not bool) as a float, in lists and tables too: 1 and 1.0 are
    one value to a hyperparameter or an option."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return float(value)
    if isinstance(value, list):
        return [_numbers_as_floats(v) for v in value]
    if isinstance(value, dict):
        return {k: _numbers_as_floats(v) for k, v in value.items()}
    return value


def _grid(raw: dict, where: str) -> list[list]:
    """``[[key, values], ...]`` in the file's order; ``hp.NAME`` / ``option.NAME`` written as
    dotted keys (nested tables) are flattened."""
    flat: list[tuple[str, object]] = []
    for key, value in raw.items():
        if key in ("hp", "option") and isinstance(value, dict):
            flat += [(f"{key}.{k}", v) for k, v in value.items()]
        else:
            flat.append((key, value))
    grid, seen = [], set()
    for key, values in flat:
        prefix, _, name = key.partition(".")
        if key in seen:
            raise ValueError(f"{where} gives {key} twice")
        seen.add(key)
        if "." in key and (prefix not in ("hp", "option") or not name):
            raise ValueError(f"{where} key {key!r} must be an option of unicycle train, "
                             "hp.NAME (a hyperparameter) or option.NAME (a scenario option)")
        if "." not in key and key not in TRAIN_KEYS:
            raise ValueError(f"{where} key {key!r} is not an option of unicycle train"
                             f"{_owned([key], where)} nor hp.NAME or option.NAME; allowed "
                             f"options: {', '.join(TRAIN_KEYS)}")
        if not isinstance(values, list):
            raise ValueError(f"{where} {key} must be a list of values, got "
                             f"{json.dumps(values, default=str)}")
        if not values:
            raise ValueError(f"{where} {key} is an empty list (a grid key needs one value or "
                             "more)")
        shown = [json.dumps(_numbers_as_floats(v), sort_keys=True, default=str)
                 for v in values]
        dup = next((i for i, s in enumerate(shown) if s in shown[:i]), None)
        if dup is not None:
            first = shown.index(shown[dup])
            raise ValueError(f"{where} {key} lists {json.dumps(values[dup], default=str)} "
                             f"twice (as {json.dumps(values[first], default=str)}: the same "
                             "value, the same trial)")
        if "." not in key:
            values = [_checked(TrainArgs, key, v, f"{where} {key}: value") for v in values]
        grid.append([key, list(values)])
    return grid


def read_sweep(path: str | None) -> dict:
    """The sweep a TOML file describes (its recorded options): ``{"train", "hp", "option",
    "grid", "eval"}``; ``ValueError`` (one line) for anything it cannot run."""
    if path is None:
        raise ValueError("--config FILE is required: the sweep's TOML file (see unicycle "
                         "sweep --help)")
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"--config {path} is a folder; give the sweep's TOML file")
    if not p.is_file():
        raise ValueError(f"--config {path}: file not found")
    if p.suffix != ".toml":
        raise ValueError(f"--config must be a .toml file, got {path}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"--config {path} is not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--config {path} cannot be read: {exc}") from None
    _unknown(data, ("train", "grid", "eval"), f"{path}:")
    train_t = _table(data, "train", f"{path}: [train]")
    hp = _table(train_t, "hp", f"{path}: [train.hp]")
    option = _table(train_t, "option", f"{path}: [train.option]")
    train_t.pop("hp", None)
    train_t.pop("option", None)
    where = f"{path}: [train]"
    _unknown(train_t, TRAIN_KEYS, where, _owned(train_t, where))
    train_t = {k: _checked(TrainArgs, k, v, where) for k, v in train_t.items()}
    grid = _grid(_table(data, "grid", f"{path}: [grid]"), f"{path}: [grid]")
    for key, _ in grid:
        prefix, _, name = key.partition(".")
        there = {"hp": (hp, "[train.hp]"), "option": (option, "[train.option]")}.get(
            prefix, (train_t, "[train]"))
        if (name if name else key) in there[0]:
            raise ValueError(f"{path}: {key} is both in {there[1]} and in [grid]; give it in "
                             "one of them")
    ev = None
    if "eval" in data:
        ev = _table(data, "eval", f"{path}: [eval]")
        ev_option = _table(ev, "option", f"{path}: [eval.option]")
        ev.pop("option", None)
        _unknown(ev, EVAL_KEYS, f"{path}: [eval]")
        ev = {k: _checked(EvalArgs, k, v, f"{path}: [eval]") for k, v in ev.items()}
        ev["option"] = ev_option
        if ev_option and "scenario" not in ev:
            raise ValueError(f"{path}: [eval.option] needs [eval] scenario (without it the "
                             "trials are evaluated on their training scenario with its "
                             "options)")
    if "train" not in data and "grid" not in data:  # an empty file: not the defaults, unasked
        raise ValueError(f"{path}: neither a [train] nor a [grid] table; a sweep gives at least "
                         "one (unicycle sweep --help shows the format)")
    count = math.prod(len(v) for _, v in grid)
    if count > MAX_TRIALS:
        raise ValueError(f"{path}: [grid] makes {count} trials, more than {MAX_TRIALS}; split "
                         "the sweep")
    options = {"train": train_t, "hp": hp, "option": option, "grid": grid, "eval": ev}
    try:
        json.dumps(options, allow_nan=False)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: values must be strings, numbers, booleans, lists or tables "
                         "(no dates or times, no nan or inf)") from None
    return options


# --- the trials --------------------------------------------------------------------------------
def _show(value: object) -> str:
    if isinstance(value, str):
        return value
    return json.dumps(value, separators=(",", ":"), sort_keys=True)


def trial_name(index: int, count: int, values: dict) -> str:
    """The folder name of a trial: its index (zero-padded to the sweep's size) and its grid
    values, ``3-seed=1,hp.learning_rate=0.0001``, other characters than ``A-Za-z0-9_.=,+-`` as
    ``_``; long ones are cut and end in a hash of the full name."""
    index_part = f"{index:0{len(str(max(count - 1, 0)))}d}"
    if not values:
        return index_part
    text = ",".join(f"{k}={_show(v)}" for k, v in values.items())
    slug = re.sub(r"[^A-Za-z0-9_.=,+-]+", "_", text)
    if len(slug) > _NAME_MAX:
        slug = slug[:_NAME_MAX - 9] + "-" + hashlib.sha256(text.encode()).hexdigest()[:8]
    return f"{index_part}-{slug}"


def trials(options: dict) -> list[dict]:
    """Every trial of a sweep, in order: ``{"index", "name", "values", "train", "hp",
    "option"}`` (the trial's options of ``unicycle train``, hyperparameters and scenario
    options)."""
    keys = [k for k, _ in options["grid"]]
    combos = list(itertools.product(*(v for _, v in options["grid"])))
    out = []
    for index, combo in enumerate(combos):
        values = dict(zip(keys, combo, strict=True))
        train_t, hp, opt = dict(options["train"]), dict(options["hp"]), dict(options["option"])
        for key, value in values.items():
            prefix, _, name = key.partition(".")
            {"hp": hp, "option": opt}.get(prefix, train_t)[name or key] = value
        out.append({"index": index, "name": trial_name(index, len(combos), values),
                    "values": values, "train": train_t, "hp": hp, "option": opt})
    return out


def _check_trial(trial: dict, options: dict, path: str) -> dict:
    """Check one trial's options without an engine (types, counts, engine and algorithm,
    scenario and its options, filters, the evaluation's); returns its run spec."""
    try:
        return _checked_trial(trial, options, path)
    except ValueError as exc:
        if str(exc).startswith(f"{path}:"):
            raise
        raise ValueError(f"{path}: trial {trial['name']}: {exc}") from None


def _checked_trial(trial: dict, options: dict, path: str) -> dict:
    where = f"{path}: trial {trial['name']}:"
    t = dict(trial["train"])
    args = TrainArgs(**t)
    check_minimums(args)
    check_engine(args.engine, args.algo)
    if args.engine == "benchmarl" and "agents" in t and args.agents != "all":
        raise ValueError(f"{where} engine benchmarl trains every vehicle: agents = \"all\" (or "
                         "leave agents out)")
    plugin = canonical_plugins(args.plugin)
    load_plugins([plugin])
    if plugin:  # $UNICYCLE_PLUGINS' too: a Ray worker does not see the driver's environment
        t["plugin"] = plugin
    if "shield" in t:
        t["shield"] = parse_shields(args.shield, single=True)[0]
    scenario = _scenario(args.env)
    _scenarios.make_scenario(scenario, **trial["option"])  # its options: a check
    ev = None
    if options["eval"] is not None:
        ev = {k: v for k, v in options["eval"].items() if k != "option"}
        ev.setdefault("scenario", scenario)
        ev_options = options["eval"]["option"] if "scenario" in options["eval"] else \
            trial["option"]
        check = EvalArgs(**ev, plugin=plugin, scenario_options=ev_options)
        check_minimums(check)
        ev["shield"] = ",".join(parse_shields(check.shield))
        ev["condition"] = parse_conditions(check.condition, flag="[eval] condition",
                                           single=True)[0]
        if check.scenario not in _scenarios.SCENARIOS:
            raise ValueError(f"{path}: [eval] scenario: unknown scenario {check.scenario!r}; "
                             f"allowed: {', '.join(_scenarios.SCENARIOS)}")
        _scenarios.make_scenario(check.scenario, **ev_options)
        select_metrics(check.columns, flag="[eval] columns")
        ev = {"args": {**ev, "plugin": plugin}, "scenario_options": ev_options}
    given = sorted(k for k in t if k != "timesteps") + (["option"] if trial["option"] else [])
    return {**trial, "train": t, "engine": args.engine, "algo": args.algo,
            "n_envs": args.n_envs, "eval": ev, "given": given}


def _check_hyperparameters(specs: list[dict], path: str) -> None:
    """The trials' hyperparameters against their engine's table (imports the engine); an error
    names the config file and the trial, as the other checks do."""
    for spec in specs:
        try:
            if spec["engine"] == "benchmarl":
                from .marl import resolve_hyperparameters as marl_hp

                marl_hp(spec["algo"], spec["n_envs"], spec["hp"])
            else:
                from .sb3 import resolve_hyperparameters

                resolve_hyperparameters(spec["algo"], spec["hp"])
        except ValueError as exc:
            raise ValueError(f"{path}: trial {spec['name']}: {exc}") from None


# --- one trial ---------------------------------------------------------------------------------
def _eval_args(spec: dict, quiet: bool, overwrite: bool = False) -> EvalArgs:
    folder = Path(spec["folder"])
    return EvalArgs(**spec["eval"]["args"], policy=str(folder), out=str(folder / "eval"),
                    quiet=quiet, overwrite=overwrite,
                    scenario_options=dict(spec["eval"]["scenario_options"]))


def _eval_state(spec: dict) -> str:
    """``"done"`` (the summary of this model and these options is there), ``"partial"`` (a
    checkpoint of them), ``"stale"`` (outputs of another model or options: redone) or
    ``"none"``."""
    folder = Path(spec["folder"]) / "eval"
    expected = json.loads(json.dumps(run_args(_eval_args(spec, True))))
    state = "none"
    for name, found in (("checkpoint.json", "partial"), ("summary.json", "done")):
        if (folder / name).is_file():
            data = read_json(folder / name, f"the evaluation of trial {spec['name']}")
            if data.get("args") != expected:
                return "stale"
            state = found
    return state


def _finished(spec: dict) -> bool:
    folder = Path(spec["folder"])
    return (folder / "run.json").is_file() and (
        spec["eval"] is None or _eval_state(spec) == "done")


def _check_folder(spec: dict) -> None:
    """A trial folder that holds a run must hold this trial's (``args.json``)."""
    folder = Path(spec["folder"])
    if not (folder / "args.json").is_file():
        return
    saved = read_json(folder / "args.json", f"the run of trial {spec['name']}",
                      ("options", "hyperparameters"))
    options, hp = saved["options"], saved["hyperparameters"]
    mine = {k: v for k, v in spec["train"].items() if k in options and k != "plugin"}
    theirs = {k: options[k] for k in mine}
    mine["scenario_options"], theirs["scenario_options"] = spec["option"], \
        options.get("scenario_options")
    for key, value in spec["hp"].items():
        mine[f"--hp {key}"], theirs[f"--hp {key}"] = value, hp.get(key)
    if mine != theirs:
        raise ValueError(f"{folder} holds a run of other options than trial {spec['name']} "
                         f"({differences(theirs, mine)}); give --overwrite to start the sweep "
                         "over")


def run_trial(spec: dict) -> dict:
    """Train (or resume) and evaluate one trial, in its folder ``spec["folder"]``; what it did
    is returned: ``{"index", "action"}`` with action ``trained``, ``resumed``, ``evaluated``
    (the training was done) or ``skipped``. A module-level function of plain arguments, so a
    Ray worker runs it as the driver would."""
    import torch

    # The trial's torch threads (train's --threads, default 1) for its training and its
    # evaluation, here and on a Ray worker alike: the weights and metrics then do not depend
    # on where the trial ran (torch's default, all cores, sums in another order).
    torch.set_num_threads(int(spec["train"].get("threads", 1)))
    folder = Path(spec["folder"])
    quiet = bool(spec.get("quiet"))
    action = "skipped"
    if not (folder / "run.json").is_file():
        _check_folder(spec)
        resume = (folder / "args.json").is_file()
        args = TrainArgs(**spec["train"], out=str(folder), quiet=quiet,
                         resume=str(folder) if resume else None)
        train(args, dict(spec["hp"]), dict(spec["option"]), frozenset(spec["given"]))
        action = "resumed" if resume else "trained"
    if spec["eval"] is not None:
        state = _eval_state(spec)
        if state != "done":
            evaluate(_eval_args(spec, quiet, overwrite=state == "stale"))
            action = "evaluated" if action == "skipped" else action
    return {"index": spec["index"], "action": action}


def _guarded(spec: dict) -> dict:
    """:func:`run_trial`, an exception recorded as the trial's error (the traceback in its
    folder's ``error.txt``) instead of raised, so the other trials go on."""
    folder = Path(spec["folder"])
    try:
        result = run_trial(spec)
    except Exception as exc:  # a trial's failure is the sweep's record, not its end
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "error.txt", traceback.format_exc())
        message = " ".join(str(exc).split()) or type(exc).__name__
        if not isinstance(exc, (ValueError, OSError)):
            message = f"{type(exc).__name__}: {message}"
        return {"index": spec["index"], "error": message}
    if (folder / "error.txt").exists():
        (folder / "error.txt").unlink()
    return result


def _tune_trial(config: dict, specs: list[dict]) -> None:
    """The Ray Tune trainable: one trial (Tune counts it as one CPU; the trial sets its torch
    threads, :func:`run_trial`)."""
    from ray import tune

    result = _guarded(specs[config["trial"]])
    tune.report({"action": result.get("action", ""), "error": result.get("error", "")})


def _tune_dirname(trial: Any) -> str:
    return f"trial_{trial.config['trial']}"


# --- the summary -------------------------------------------------------------------------------
def _record(spec: dict, error: str | None) -> dict:
    """One trial's entry of ``sweep.json``, read from its folder."""
    folder = Path(spec["folder"])
    rec = {"index": spec["index"], "name": spec["name"], "folder": f"trials/{spec['name']}",
           "values": spec["values"], "status": "pending"}
    if (folder / "run.json").is_file():
        run = read_json(folder / "run.json", f"the run of trial {spec['name']}")
        last = run.get("mean_episode_return_last_100", run.get("mean_episode_return_last"))
        rec.update(timesteps=run.get("timesteps"), mean_episode_return_last_100=last,
                   wall_time_s=run.get("wall_time_s"), fps=run.get("fps"))
        if spec["eval"] is None:
            rec["status"] = "done"
        elif _eval_state(spec) == "done":
            summary = read_json(folder / "eval" / "summary.json",
                                f"the evaluation of trial {spec['name']}", ("runs",))
            rec["eval"] = [{k: v for k, v in r.items() if k != "policy"}
                           for r in summary["runs"]]
            rec["status"] = "done"
    if error is not None:
        rec.update(status="failed", error=error)
    return rec


def _number(x: Any, digits: str = ".4g") -> str:
    return "–" if x is None else format(x, digits)


def _shields(records: list[dict]) -> list[str]:
    return list(dict.fromkeys(r["shield"] for rec in records for r in rec.get("eval", ())))


def markdown(summary: dict, columns: Sequence[Metric]) -> str:
    """``sweep.md``: one row per trial, its grid values, steps, mean return and the
    ``columns`` metrics per filter (95 % intervals)."""
    records = summary["trials"]
    keys = [k for k, _ in summary["args"]["grid"]]
    shields = _shields(records)
    heads = (["trial", *keys, "steps", "mean return (last 100)"]
             + [f"{m.header} ({s})" for s in shields for m in columns] + ["status"])
    done = sum(r["status"] == "done" for r in records)
    lines = [f"# unicycle sweep: {len(records)} trials, {done} done", "",
             "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for rec in records:
        runs = {r["shield"]: r for r in rec.get("eval", ())}
        cells = [rec["name"], *(_show(rec["values"][k]) for k in keys),
                 _number(rec.get("timesteps"), "d"),
                 _number(rec.get("mean_episode_return_last_100"))]
        cells += [_fmt(runs[s].get(m.key), m.percent) if s in runs else "–"
                  for s in shields for m in columns]
        cells.append(rec["status"] + (f": {rec['error']}" if rec.get("error") else ""))
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def table_csv(summary: dict) -> str:
    """``sweep.csv``: one row per trial; per filter and metric its value and 95 % interval
    (``SHIELD.KEY``, ``SHIELD.KEY_lo``, ``SHIELD.KEY_hi``)."""
    records = summary["trials"]
    keys = [k for k, _ in summary["args"]["grid"]]
    shields = _shields(records)
    mkeys = [m["key"] for m in summary["metric_definitions"]]
    fields = (["index", "name", "status", *keys, "timesteps", "mean_episode_return_last_100",
               "wall_time_s"]
              + [f"{s}.{k}{end}" for s in shields for k in mkeys for end in ("", "_lo", "_hi")])
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for rec in records:
        row = {"index": rec["index"], "name": rec["name"], "status": rec["status"],
               **{k: _show(rec["values"][k]) for k in keys},
               **{k: rec.get(k) for k in ("timesteps", "mean_episode_return_last_100",
                                          "wall_time_s")}}
        for r in rec.get("eval", ()):
            for k in mkeys:
                m = r.get(k)
                if isinstance(m, dict):
                    row[f"{r['shield']}.{k}"] = m.get("value")
                    lo, hi = m.get("ci95", (None, None))
                    row[f"{r['shield']}.{k}_lo"], row[f"{r['shield']}.{k}_hi"] = lo, hi
        writer.writerow(row)
    return buf.getvalue()


def _write(out: Path, options: dict, specs: list[dict], errors: dict,
           columns: Sequence[Metric]) -> dict:
    summary = {**run_record("sweep", options),
               "trials": [_record(s, errors.get(s["index"])) for s in specs],
               "columns": [m.name for m in columns],
               "metric_definitions": definitions(metrics())}
    atomic_write_json(out / "sweep.json", summary)
    summary = read_json(out / "sweep.json", "the sweep's summary")  # as written (plain JSON)
    atomic_write_text(out / "sweep.md", markdown(summary, columns))
    atomic_write_text(out / "sweep.csv", table_csv(summary))
    return summary


# --- the sweep ---------------------------------------------------------------------------------
def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def sweep(args: SweepArgs) -> dict:
    """Run (or resume) the sweep the options describe and write its outputs; returns
    ``sweep.json``'s content. Trials that failed are recorded there (``"status":
    "failed"``, ``"error"``)."""
    check_minimums(args)
    check_ray_options(args.ray, args.workers)
    options = read_sweep(args.config)
    assert args.config is not None  # (read_sweep refuses a missing --config)
    trial_list = trials(options)
    out_dir = Path(args.out).absolute()  # Tune and the workers may run elsewhere
    specs = []
    for trial in trial_list:
        spec = _check_trial(trial, options, args.config)
        spec.update(folder=str(out_dir / "trials" / trial["name"]),
                    quiet=bool(args.quiet or args.ray is not None))
        specs.append(spec)
    columns = select_metrics((options["eval"] or {}).get("columns") or None,
                             flag="[eval] columns", default=HEADLINE)
    _check_hyperparameters(specs, args.config)  # imports the engine: the last check
    claim_out(args.out, command="sweep", args=options, files=OUTPUTS, overwrite=args.overwrite)
    out = out_dir
    if args.overwrite:
        remove_folders(out, ("trials", "tune"))
    # made here, before trials run at once: a trial's --out check creates and removes the
    # folders missing above its own, and would remove this shared one under another trial
    (out / "trials").mkdir(parents=True, exist_ok=True)
    n = len(specs)
    errors: dict[int, str] = {}
    for spec in specs:
        if (Path(spec["folder"]) / "args.json").is_file():
            _check_folder(spec)
    pending = []
    for spec in specs:
        if _finished(spec):
            _say(f"trial {spec['index'] + 1}/{n} {spec['name']}: skipped (finished)")
        else:
            pending.append(spec)
    _write(out, options, specs, errors, columns)
    where = "here" if args.ray is None else f"on Ray ({args.ray})"
    if pending:
        _say(f"sweep: {len(pending)} of {n} trials to run {where}")
    started, finished = time.monotonic(), [0]

    def so_far() -> str:
        """``sweep: 3/8 trials (38 %), 5:02 elapsed, ETA 8:20`` (this run's trials)."""
        k, left = finished[0], len(pending)
        elapsed = time.monotonic() - started
        eta = duration(elapsed * (left - k) / k) if k < left else None
        return (f"sweep: {k}/{left} trials ({math.floor(100 * k / max(left, 1))} %), "
                f"{duration(elapsed)} elapsed" + (f", ETA {eta}" if eta else ""))

    def done(spec: dict, result: dict) -> None:
        if result.get("error"):
            errors[spec["index"]] = result["error"]
            what = f"failed: {result['error']}"
        else:
            errors.pop(spec["index"], None)
            rec = _record(spec, None)
            what = (f"{result.get('action')} ({_number(rec.get('timesteps'), 'd')} steps, mean "
                    f"return {_number(rec.get('mean_episode_return_last_100'))})")
        finished[0] += 1
        _say(f"trial {spec['index'] + 1}/{n} {spec['name']}: {what}; {so_far()}")
        _write(out, options, specs, errors, columns)

    if args.ray is None:
        for spec in pending:
            done(spec, _guarded(spec))
    elif pending:
        _run_tune(pending, args, out, done)
    summary = _write(out, options, specs, errors, columns)
    return summary


def _run_tune(pending: list[dict], args: SweepArgs, out: Path,
              done: Callable[[dict, dict], None]) -> None:
    """The pending trials as Ray Tune trials; ``done(spec, result)`` as each reports."""
    import ray
    from ray import tune

    from .distributed import init_ray

    assert args.ray is not None  # (Tune runs with --ray)
    init_ray(args.ray, args.workers)
    cap = args.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    reported: set[int] = set()

    class Reported(tune.Callback):
        def on_trial_result(self, iteration, trials, trial, result, **info):
            k = trial.config["trial"]
            if k not in reported:
                reported.add(k)
                done(pending[k], {"action": result.get("action"),
                                  "error": result.get("error") or None})

    remove_folders(out, ("tune",))  # Tune's state of an earlier --ray run
    trainable = tune.with_resources(tune.with_parameters(_tune_trial, specs=pending),
                                    {"cpu": 1})
    tuner = tune.Tuner(
        trainable, param_space={"trial": tune.grid_search(list(range(len(pending))))},
        tune_config=tune.TuneConfig(max_concurrent_trials=cap,
                                    trial_dirname_creator=_tune_dirname),
        run_config=tune.RunConfig(storage_path=str(out), name="tune", verbose=0,
                                  callbacks=[Reported()],
                                  failure_config=tune.FailureConfig(max_failures=MAX_RETRIES)))
    with contextlib.redirect_stdout(sys.stderr):  # Tune's banner; stdout keeps the table
        results = tuner.fit()
    for result in results:  # type: ignore[attr-defined, unused-ignore]  # (a ResultGrid iterates its results)
        k = result.config["trial"]
        if result.error is not None and k not in reported:
            reported.add(k)
            done(pending[k], {"error": f"the Ray trial failed {MAX_RETRIES + 1} times: "
                                       f"{' '.join(str(result.error).split())[:300]}"})


def build_parser(prog: str = "unicycle sweep") -> argparse.ArgumentParser:
    parser = make_parser(prog, __doc__)
    return add_dataclass_options(parser, SweepArgs)


def main(argv: Sequence[str] | None = None, prog: str = "unicycle sweep") -> int:
    """Entry point of ``unicycle sweep`` / ``python -m unicycle_env.train.sweep``."""
    args = parse_into(SweepArgs, build_parser(prog), argv)

    def run() -> int:
        summary = sweep(args)
        out = Path(args.out)
        print((out / "sweep.md").read_text())
        print(f"results: {out / 'sweep.json'}, {out / 'sweep.csv'}, trial folders in "
              f"{out / 'trials'}")
        failed = [r for r in summary["trials"] if r["status"] != "done"]
        if failed and all(r["status"] == "pending" for r in failed):
            raise ValueError(f"{len(failed)} of {len(summary['trials'])} trials are not finished "
                             "(interrupted); the same command resumes them")
        if failed:
            first = failed[0]
            raise ValueError(f"{len(failed)} of {len(summary['trials'])} trials did not finish "
                             f"(trial {first['name']}: {first.get('error', first['status'])}; "
                             f"tracebacks in {out / 'trials'}/*/error.txt); run the sweep "
                             "again to retry them")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
