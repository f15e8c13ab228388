"""``unicycle eval``: any policy on a scenario, under one or several safety filters.

``--shield none,avoidance,NAME`` evaluates the policy under each filter on the same episodes
(``both``, the default, is ``avoidance,none``; ``on``/``off`` are ``avoidance``/``none``);
``--condition NAME`` plays the scenario under a sensing condition of
:mod:`unicycle_env.scenarios.conditions` (``as-designed``, the default, is the scenario as
written; ``exact``, ``delta-2x``, ``delay+0.5``): the same episodes, other sensing.
``--plugin FILE`` imports a file that registers filters, scenarios, conditions or metrics
first.

Writes ``DIR/episodes.csv`` (one row per episode and vehicle), ``DIR/summary.json``
(``{"schema_version", "command", "args", "runs": [{"policy", "scenario", "condition",
"shield", "episodes", KEY: {"value", "ci95", "n"}, "step_time_us"}], "metric_definitions":
[{"name", "key", "kind", "unit", "label", ...}], "sha256"}``), ``DIR/summary.md`` and
``DIR/summary.png``, all atomically. ``step_time_us`` is a measurement, not a metric: the wall
time [µs] of one environment step of one episode, the run's stepping loops (observations,
policy, filter, world step, metrics) divided by control periods × episodes of each batch
(:func:`unicycle_env.train.rollout.run_episodes`' ``timing``; ``null`` when nothing was timed); it
varies with the machine and its load, has no interval and is never part of the recorded options.
The metrics are those registered in :mod:`unicycle_env.train.metrics` (a metric registered there is
in every output with no edit here): per episode its vehicles are combined by the metric's rule (any
collision, violation or deadlock; the smallest margin; the mean RMSE and intervention rate;
the largest torque ratio; success when every vehicle succeeds), then summarised over episodes
with a 95 % interval by its kind (Wilson for rates, a seeded bootstrap for means; minima also
give the worst). The markdown table and the plot show the metrics with ``table=True``, or
those of ``--columns``. ``--trajectories`` adds ``DIR/trajectories_<shield>.png``;
``--video K`` films episode K of each run as the envs' ``rgb_array`` render mode draws it,
``DIR/video_<scenario>_<shield>_episode<K>.mp4`` (moviepy, the ``video`` extra; else ``.gif``),
and prints its path (:mod:`unicycle_env.train.video`).

The work is cut into units, one per filter and batch of ``--batch`` episodes, each seeded from
the run's seed and its batch index alone (a ``random`` policy too: it is reseeded per batch).
``--ray local|auto|ADDRESS`` runs them as Ray tasks (:mod:`unicycle_env.train.distributed`;
``--workers N`` caps the tasks in flight) and gives the same ``summary.json`` and ``episodes.csv``
as the run here (``step_time_us`` aside, a measurement); one progress line counts the episodes as
units finish. ``--ray`` and ``--workers`` are not recorded: a run started here resumes on Ray and
the other way round.

A run interrupted after some units resumes from ``DIR/checkpoint.json`` when started again
with the same options; finished units (``"batches"``: their indices, per filter) are neither
lost nor counted twice. The checkpoint
records the run's options and a sha256 of its content: one edited by hand or damaged is an
error, never merged; so is one of other options.

``--out`` is checked before any work: it must be, or be creatable as, a writable folder, and
must not hold another run's outputs (a checkpoint or summary of other options, or outputs that
record none); the same options into the same folder resume, or redo a finished run.
``--overwrite`` deletes the previous outputs there and starts over. Errors are one line on
stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import io
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from unicycle_env import scenarios as _scenarios
from unicycle_env.actions import ACTION_TYPES
from unicycle_env.agents import registry
from unicycle_env.agents.registry import NAMED_POLICIES, RESOLVE_PREFIX, check_policy, policy_path
from unicycle_env.safety.avoidance import RULES
from unicycle_env.scenarios import DEFAULT_CONDITION, conditioned, make_scenario

from ._args import (
    add_dataclass_options,
    check_minimums,
    make_parser,
    parse_assignments,
    parse_into,
    run_cli,
)
from .distributed import WHERE, check_ray_options, ray_field, run_units, workers_field
from .figures import legend_below, pyplot, save_png, trajectory_panels, wrap
from .io import (
    Throttled,
    atomic_write_json,
    atomic_write_text,
    claim_out,
    policy_fingerprint,
    read_checkpoint,
    run_record,
    write_checkpoint,
)
from .metrics import Metric, definitions, metrics, missing_metrics, select_metrics, summarise_rows
from .plugins import (
    CONDITION_HELP,
    SHIELD_HELP,
    canonical_plugins,
    load_plugins,
    parse_conditions,
    parse_shields,
    plugin_field,
    plugin_fingerprints,
)
from .progress import Counter, Progress
from .rollout import episode_steps, run_episodes

if TYPE_CHECKING:
    from unicycle_env.agents.base import Policy
    from unicycle_env.scenarios.base import ScenarioFamily
    from unicycle_env.world import World

__all__ = ["EvalArgs", "NAMED_POLICIES", "RESOLVE_PREFIX", "policy_path", "check_policy",
           "file_slug", "horizon", "OUTPUTS",
           "run_args", "prepare", "check_video", "make_policy", "policy_interface", "evaluate",
           "aggregate",
           "step_time_us", "markdown", "main"]

OUTPUTS = ("checkpoint.json", "summary.json", "summary.md", "summary.png", "episodes.csv",
           "trajectories_*.png", "video_*.mp4", "video_*.gif")
"""The files an eval run writes into its ``--out``."""

@dataclasses.dataclass
class EvalArgs:
    """Options of ``unicycle eval``."""

    policy: str = dataclasses.field(default="tracking", metadata={
        "help": "tracking (law (10)), tracking-resolve / tracking-detour / tracking-navigate "
                "(law (10) with the deadlock resolution's tangential / detour / navigation "
                "rule, unicycle_env.agents.resolve and .navigate), zero, random, or a run "
                "folder of unicycle train or an SB3 model (.zip); a run acts with its own "
                "action type and neighbours; resolve:POLICY / detour:POLICY / navigate:POLICY "
                "adds the deadlock resolution to any of them"})
    scenario: str = dataclasses.field(default="paper-example1", metadata={
        "help": "scenario name (unicycle scenarios lists them)"})
    shield: str = dataclasses.field(default="both", metadata={
        "help": SHIELD_HELP + " of the scenario's shielding vehicles"})
    condition: str = dataclasses.field(default=DEFAULT_CONDITION, metadata={
        "help": CONDITION_HELP.replace("condition(s)", "condition", 1)})
    episodes: int = dataclasses.field(default=10, metadata={"help": "episodes per run [-]",
                                                            "min": 1})
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of the episodes [-]",
                                                       "min": 0})
    out: str = dataclasses.field(default="results/eval", metadata={"help": "output folder"})
    batch: int = dataclasses.field(default=16, metadata={
        "help": "episodes stepped together in one batched world [-]", "min": 1})
    max_steps: int | None = dataclasses.field(default=None, metadata={
        "help": "steps per episode [-] (default: the scenario's duration / control period)",
        "min": 1})
    control_dt: float = dataclasses.field(default=0.02, metadata={
        "help": "control period [s]; with the shield at most 1/k (the hold bound of "
                "unicycle_env.safety.design)"})
    rule: str = dataclasses.field(default="most_urgent", metadata={
        "help": "composition rule for several sensed entities (saturated_sum is unsafe with "
                "several neighbours)", "choices": list(RULES)})
    action_type: str = dataclasses.field(default="acceleration", metadata={
        "help": "action space of the policy", "choices": list(ACTION_TYPES)})
    quiet: bool = dataclasses.field(default=False, metadata={"help": "no progress line"})
    columns: str = dataclasses.field(default="", metadata={
        "help": "comma-separated metrics of the markdown table and plot (names of "
                "unicycle_env.train.metrics; default: those with table=True); the CSV and JSON "
                "hold every metric"})
    trajectories: bool = dataclasses.field(default=False, metadata={
        "help": "also draw episode 0 of each run at four moments (10, 20, 35 and 100 %% of the "
                "horizon) with the detection, conflict and avoidance circles: "
                "trajectories_<shield>.png"})
    video: int | None = dataclasses.field(default=None, metadata={
        "metavar": "K", "help": "also film episode K of each run (K: an episode number of "
                "episodes.csv, 0 to --episodes minus 1) as the envs' rgb_array render mode "
                "draws it: video_<scenario>_<shield>_episode<K>.mp4 with moviepy (the video "
                "extra), else .gif; real time at 25 frames per second (a frame per 0.04 s of "
                "simulated time), sped up for episodes longer than 12 s (at most 300 frames)"})
    overwrite: bool = dataclasses.field(default=False, metadata={
        "help": "delete the outputs of an earlier run in --out and start over (without it, "
                "--out must hold no outputs or those of a run with the same options)"})
    plugin: str = plugin_field()
    ray: str | None = ray_field()
    workers: int | None = workers_field()
    scenario_options: dict = dataclasses.field(default_factory=dict, metadata={
        "cli": False, "help": "scenario options (--option KEY=VALUE)"})


def run_args(args: EvalArgs) -> dict:
    """The options that define an eval run's outputs (recorded in them, compared on resume),
    with the sha256 of a policy given as a path
    (:func:`unicycle_env.train.io.policy_fingerprint`)."""
    out = {k: v for k, v in dataclasses.asdict(args).items()
           if k not in ("out", "quiet", "overwrite", "columns", "trajectories", "video",
                        *WHERE)}
    out["policy_sha256"] = policy_fingerprint(policy_path(args.policy))
    out["plugin_sha256"] = plugin_fingerprints(args.plugin)
    return out


def prepare(args: EvalArgs) -> Path:
    """Check the options and ``--out`` before any work (see the module docstring); the
    plugins are imported first, ``args.shield`` becomes the list of filter names and
    ``args.condition`` is checked."""
    check_minimums(args)
    check_video(args.video, args.episodes)
    load_plugins([args.plugin])
    args.plugin = canonical_plugins(args.plugin)
    args.shield = ",".join(parse_shields(args.shield))
    args.condition = parse_conditions(args.condition, flag="--condition", single=True)[0]
    known = _scenarios.SCENARIOS  # read now: a plugin's are registered
    if args.scenario not in known:
        raise ValueError(f"--scenario: unknown scenario {args.scenario!r}; allowed: "
                         f"{', '.join(known)} (unicycle scenarios lists them; a --plugin file "
                         "can register more)")
    check_policy(args.policy)
    _scenarios.make_scenario(args.scenario, **args.scenario_options)  # options: a check
    select_metrics(args.columns)
    return claim_out(args.out, command="eval", args=run_args(args), files=OUTPUTS,
                     overwrite=args.overwrite)


def check_video(video: int | None, episodes: int) -> None:
    """``ValueError`` naming ``--video`` unless it is None or an episode number of the run
    (an integer in ``[0, episodes - 1]``)."""
    if video is None:
        return
    if isinstance(video, bool) or not isinstance(video, (int, np.integer)) or \
            not 0 <= video < episodes:
        raise ValueError(f"--video must be an episode number from 0 to {episodes - 1} (the "
                         f"run has --episodes {episodes}), got {video!r}")


def make_policy(name: str, scenario: ScenarioFamily, action_type: str = "acceleration",
                seed: int = 0, control_dt: float = 0.02) -> Policy:
    """:func:`unicycle_env.agents.registry.make_policy`, with torch limited to one thread once a
    learned policy of any engine is loaded (an SB3 model, a BenchMARL actor, either under the
    resolution or a residual): a small network called once per control period, where torch's
    thread pool costs more than it gives (a BenchMARL actor: 8.3 ms a call with 2 threads, 1.0 ms
    with 1; an SB3 PPO's evaluation 2,452 µs a step against 760, measured here). The commands
    own their process, so they set it; library users keep theirs."""
    import sys

    policy = registry.make_policy(name, scenario, action_type, seed, control_dt)
    if "torch" in sys.modules:  # only a learned policy imports it
        import torch

        torch.set_num_threads(1)
    return policy


def policy_interface(policy: Policy, action_type: str) -> tuple[str, int]:
    """``(action_type, n_neighbours)`` a policy acts with: a trained run's own, else the given
    action type and the envs' default of 4 neighbours."""
    trained_type = getattr(policy, "action_type", None)
    trained_k = getattr(policy, "n_neighbours", None)
    return (trained_type or action_type), (4 if trained_k is None else int(trained_k))


def aggregate(rows: list[dict], selected: Sequence[Metric] | None = None) -> dict:
    """The metrics of one run from its episode-and-vehicle rows: ``{"episodes", KEY: {"value",
    "ci95", "n"}}`` for every registered (or ``selected``) metric
    (:mod:`unicycle_env.train.metrics`)."""
    episodes = len({r["episode"] for r in rows})
    return {"episodes": episodes, **summarise_rows(rows, selected)}


def _runs(args: EvalArgs) -> list[str]:
    return parse_shields(args.shield)


_UNIT_SETUP: dict = {}
"""The scenario and policy of the last unit spec this process ran (a worker runs many units of
one run: the policy, a model perhaps, is loaded once)."""


def unit_spec(args: EvalArgs) -> dict:
    """What a work unit of the eval run needs, as plain values (sent to Ray workers). A policy
    given as a path is made absolute (a worker may run in another folder) and carries its
    sha256 (:func:`unicycle_env.train.io.policy_fingerprint`), which every unit checks before it
    plays."""
    spec = {k: getattr(args, k) for k in (
        "policy", "scenario", "condition", "episodes", "seed", "batch", "max_steps",
        "control_dt", "rule", "action_type", "scenario_options")}
    inner = policy_path(args.policy)
    if inner not in NAMED_POLICIES:
        spec["policy"] = args.policy[:len(args.policy) - len(inner)] + str(Path(inner).resolve())
    spec["policy_sha256"] = policy_fingerprint(policy_path(spec["policy"]))
    return spec


def run_unit(spec: dict, shield: str, c: int, record: bool = False,
             progress: Callable[[], Progress] | None = None,
             on_step: Callable[[int, World, np.ndarray], object] | None = None) -> dict:
    """Batch ``c`` of an eval run (``spec`` of :func:`unit_spec`) under the filter ``shield``:
    ``{"rows", "timing", "recording", "steps"}``. Its rows depend on the run's seed and ``c``
    alone (:func:`unicycle_env.train.rollout.run_episodes`), so it runs here or on a Ray worker
    alike; ``steps`` counts the environment steps it played (B per control period of its B
    episodes: the progress of a unit run elsewhere). ``progress``, a callable returning a
    :class:`~unicycle_env.train.progress.Progress`, is advanced step by step (in this process
    only); ``record`` keeps a :class:`~unicycle_env.train.rollout.Recording` of episode 0
    (batch 0, in this process only); ``on_step`` is ``run_episodes``' (a video, in this
    process only)."""
    import json

    if spec["policy_sha256"] is not None:  # the driver's model, not another under its path
        found = policy_fingerprint(policy_path(spec["policy"]))
        if found != spec["policy_sha256"]:
            raise ValueError(f"the policy {policy_path(spec['policy'])} is not the model the run "
                             f"started with (sha256 {spec['policy_sha256'][:12]}..., found "
                             f"{'none' if found is None else found[:12] + '...'} here): on a "
                             "cluster every node needs the same file at that path; a model "
                             "saved over it during the run is refused")
    key = json.dumps(spec, sort_keys=True, default=str)
    if _UNIT_SETUP.get("key") != key:
        scenario = conditioned(make_scenario(spec["scenario"], **spec["scenario_options"]),
                               spec["condition"])
        policy = make_policy(spec["policy"], scenario, spec["action_type"], spec["seed"],
                             spec["control_dt"])
        _UNIT_SETUP.clear()
        _UNIT_SETUP.update(key=key, scenario=scenario, policy=policy)
    scenario, policy = _UNIT_SETUP["scenario"], _UNIT_SETUP["policy"]
    action_type, n_neighbours = policy_interface(policy, spec["action_type"])
    timing: dict = {}
    count = Counter(None if progress is None else progress())
    args = EvalArgs(**{k: spec[k] for k in ("max_steps", "control_dt")})
    rows, rec = run_episodes(
        scenario, policy, shield=shield, episodes=spec["episodes"], seed=spec["seed"],
        batch=spec["batch"], max_steps=spec["max_steps"], action_type=action_type,
        n_neighbours=n_neighbours, control_dt=spec["control_dt"], rule=spec["rule"],
        agents=getattr(policy, "agents", None) or "all", first_batch=c, stop_batch=c + 1,
        timing=timing, record=record and c == 0,
        snapshot_times=_snapshot_times(scenario, args) if record else (),
        progress=count, on_step=on_step)
    return {"rows": rows, "timing": timing, "recording": rec, "steps": count.steps}


class EvalRun:
    """One eval run cut into work units (filter × batch of episodes;
    :mod:`unicycle_env.train.distributed`): built from checked options (``--out`` claimed, the
    checkpoint read), it lists the units not done yet (:meth:`units`), records each as it finishes
    (:meth:`finished`: into the checkpoint, in any order) and writes the outputs once all are in
    (:meth:`finish`)."""

    def __init__(self, args: EvalArgs) -> None:
        self.args = args
        self.out = prepare(args)
        self.options = run_args(args)
        self.ckpt_path = self.out / "checkpoint.json"
        saved = read_checkpoint(self.ckpt_path, "eval", self.options, ("runs",))
        self.state = saved["runs"] if saved is not None else {}
        self.selected = metrics()  # as the run starts
        self.shields = _runs(args)
        self.n_batches = -(-args.episodes // args.batch)
        for shield in self.shields:
            st = self.state.setdefault(shield, {"batches": [], "rows": []})
            _check_state(self.ckpt_path, st, args, self.selected)
            if isinstance(st["batches"], int):  # a checkpoint of batches played in order
                st["batches"] = list(range(st["batches"]))
        self.spec = unit_spec(args)
        self.checkpoint = Throttled(lambda: write_checkpoint(
            self.ckpt_path, "eval", self.options, {"runs": self.state}))
        self.episode_steps = episode_steps(
            _scenarios.make_scenario(args.scenario, **args.scenario_options)
            .sample(np.random.default_rng(0)).duration, args.control_dt, args.max_steps)
        self.bar: Progress | None = None  # the progress line (run_all's, shared by its runs)
        self.recordings: dict = {}

    def _label(self, shield: str) -> str:
        a = self.args
        return (f"{a.policy} {a.scenario} shield={shield}"
                + ("" if a.condition == DEFAULT_CONDITION else f" {a.condition}"))

    def progress(self, shield: str) -> Progress:
        """The progress line the units of ``shield`` advance (:func:`run_all`'s, shared by
        its runs; made here on first use otherwise), its note naming the run."""
        if self.bar is None:
            self.bar = _progress([self], "eval")
        self.bar.set_note(self._label(shield))
        return self.bar

    def _size(self, c: int) -> int:
        return min(self.args.batch, self.args.episodes - c * self.args.batch)

    def episodes_left(self) -> int:
        return sum(self._size(c) for shield in self.shields for c in range(self.n_batches)
                   if c not in self.state[shield]["batches"])

    def steps_left(self) -> int:
        """The environment steps the units not done yet take at most (every episode to the
        horizon) [-]."""
        return self.episodes_left() * self.episode_steps

    def units(self, here: bool = True) -> list[tuple[tuple[str, int], tuple]]:
        """The units not done yet, ``((shield, c), args of run_unit)``; ``here``: they run in
        this process (progress step by step, episode 0 recorded for ``--trajectories``)."""
        out = []
        for shield in self.shields:
            for c in range(self.n_batches):
                if c in self.state[shield]["batches"]:
                    continue
                extra = (self.args.trajectories, functools.partial(self.progress, shield)) \
                    if here else ()
                out.append(((shield, c), (self.spec, shield, c, *extra)))
        return out

    def finished(self, key: tuple[str, int], result: dict) -> None:
        """Record a finished unit in the checkpoint (rows kept in episode order)."""
        shield, c = key
        st = self.state[shield]
        if c in st["batches"]:  # a guard: a unit is never counted twice
            return
        timing = st.get("timing", {"seconds": 0.0, "steps": 0})
        # One assignment: an interrupt lands before or after it, never between the batch list
        # and its rows (the checkpoint written on the way out stays consistent).
        self.state[shield] = {
            "batches": sorted(st["batches"] + [c]),
            "rows": sorted(st["rows"] + result["rows"],
                           key=lambda r: (int(r["episode"]), int(r["agent"]))),
            "timing": {"seconds": timing["seconds"] + result["timing"].get("seconds", 0.0),
                       "steps": timing["steps"] + result["timing"].get("steps", 0)}}
        if result.get("recording") is not None:
            self.recordings[shield] = result["recording"]
        self.checkpoint.touch()

    def finish(self) -> dict:
        """Write the outputs (every unit done) and return the summary."""
        args, out = self.args, self.out
        names = {"policy": args.policy, "scenario": args.scenario, "condition": args.condition}
        all_rows, runs = [], []
        for shield in self.shields:
            st = self.state[shield]
            if args.trajectories:
                rec = self.recordings.get(shield)
                if rec is None:  # resumed or run elsewhere: play batch 0 again (the same episodes)
                    _UNIT_SETUP.clear()  # a fresh policy, as batch 0 had
                    rec = run_unit(self.spec, shield, 0, record=True)["recording"]
                trajectory_panels(rec, out / f"trajectories_{file_slug(shield)}.png",
                                  f"{args.policy} / {args.scenario} / shield {shield}: episode 0")
            for r in st["rows"]:
                all_rows.append({**names, "shield": shield, **r})
            result = aggregate(st["rows"], self.selected)
            if result["episodes"] != args.episodes:  # a guard: never report fewer, silently
                raise ValueError(f"{self.ckpt_path} and this run give {result['episodes']} of "
                                 f"{args.episodes} episodes (shield {shield}); give --overwrite "
                                 "to start over")
            runs.append({**names, "shield": shield, **result,
                         "step_time_us": step_time_us(st.get("timing", {}))})
        summary = {**run_record("eval", self.options), "runs": runs,
                   "metric_definitions": definitions(self.selected)}
        _write_outputs(out, all_rows, summary, self.selected, select_metrics(args.columns))
        if args.video is not None:  # the paths are returned, not part of summary.json
            return {**summary, "videos": [str(self.video(shield)) for shield in self.shields]}
        return summary

    def video(self, shield: str) -> Path:
        """Film episode ``--video`` of the run under ``shield`` (its batch played again here:
        the same episode, :mod:`unicycle_env.train.video`) and return the file written."""
        from .video import EpisodeVideo, frame_stride

        args = self.args
        k = args.video
        assert k is not None  # (a video was asked for)
        c, b = divmod(k, args.batch)
        cond = "" if args.condition == DEFAULT_CONDITION else f"_{file_slug(args.condition)}"
        name = f"video_{file_slug(args.scenario)}_{file_slug(shield)}{cond}_episode{k}"
        meter = Progress(f"eval: filming episode {k} ({self._label(shield)})",
                         self.episode_steps, enabled=not args.quiet, unit="steps")
        film = EpisodeVideo(self.out / name, c, b, frame_stride(self.episode_steps,
                                                                 args.control_dt),
                            title=f"{args.policy} / {args.scenario} / shield {shield}: "
                                  f"episode {k}", progress=meter)
        try:
            _UNIT_SETUP.clear()  # a fresh policy, as the batch had
            run_unit(self.spec, shield, c, on_step=film)
            return film.finish()
        finally:
            film.close()


def _progress(runs: Sequence[EvalRun], label: str) -> Progress:
    """One progress line for the episodes of every filter of ``runs`` (those of finished units
    counted as done), silent when every run is ``--quiet``."""
    total = sum(r.args.episodes * len(r.shields) for r in runs)
    return Progress(label, total, total - sum(r.episodes_left() for r in runs),
                    enabled=not all(r.args.quiet for r in runs),
                    steps_total=sum(r.steps_left() for r in runs))


def run_all(runs: Sequence[EvalRun], ray: str | None, workers: int | None, plugin: str,
            label: str) -> None:
    """Every unit of ``runs``, here in order or on Ray
    (:func:`unicycle_env.train.distributed.run_units`). One progress line counts the episodes
    and steps of all runs: here step by step, on Ray as each unit returns (its episodes and
    the steps it played)."""
    here = ray is None
    units = [((i, *key), args) for i, run in enumerate(runs) for key, args in run.units(here)]
    bar = _progress(runs, label if here else f"{label} on Ray")
    for run in runs:
        run.bar = bar

    def finished(key: tuple, result: dict) -> None:
        runs[key[0]].finished(key[1:], result)
        if not here:
            bar.advance(len({r["episode"] for r in result["rows"]}), steps=result["steps"])

    try:
        run_units(units, run_unit, finished, ray=ray, workers=workers, plugin=plugin)
    finally:  # the checkpoints are written at the end, also when interrupted
        bar.close()
        for run in runs:
            run.checkpoint.flush()


def evaluate(args: EvalArgs) -> dict:
    """Run the evaluation the options describe and write its outputs; returns the summary."""
    check_ray_options(args.ray, args.workers)
    run = EvalRun(args)
    run_all([run], args.ray, args.workers, args.plugin, "eval")
    return run.finish()


TRAJECTORY_FRACTIONS = (0.1, 0.2, 0.35, 1.0)
"""The moments of ``--trajectories``' four panels, as shares of the horizon."""


def horizon(scenario: ScenarioFamily, args: EvalArgs) -> float:
    """The episodes' horizon [s]: ``--max-steps`` periods, else the scenario's duration, in
    whole control periods."""
    duration = scenario.sample(np.random.default_rng(0)).duration
    return episode_steps(duration, args.control_dt, args.max_steps) * args.control_dt


def _snapshot_times(scenario: ScenarioFamily, args: EvalArgs) -> list[float]:
    return [f * horizon(scenario, args) for f in TRAJECTORY_FRACTIONS]


def file_slug(text: str) -> str:
    """``text`` as a file name part: runs of other characters than ``A-Za-z0-9_.-`` -> ``_``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def step_time_us(timing: dict) -> float | None:
    """Wall time [µs] of one environment step of one episode from a ``timing`` dict of
    :func:`unicycle_env.train.rollout.run_episodes` (``None`` when no step was timed)."""
    steps = timing.get("steps", 0)
    return 1e6 * float(timing["seconds"]) / steps if steps else None


def _check_state(path: Path, state: dict, args: EvalArgs,
                 selected: Sequence[Metric] | None = None) -> None:
    """A checkpointed run (hash and options already verified) must hold the rows of exactly
    its finished batches — a list of distinct batch indices (integers), or a count of the first
    ones in older checkpoints — one row per episode of those batches and vehicle, each once,
    with every metric of this run (and, from checkpoints that have it, their stepping time). A
    count of a seeded policy's batches (``random``) is refused: those batches drew from one
    stream across batches, the batches played now are reseeded per batch."""
    def bad(why: str) -> ValueError:
        return ValueError(f"{path} is inconsistent: {why}; give --overwrite to start over")

    try:
        batches, rows = state["batches"], state["rows"]
        timing = state.get("timing", {"seconds": 0.0, "steps": 0})
        float(timing["seconds"]), int(timing["steps"])
        pairs = [(r["episode"], r["agent"]) for r in rows]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path} does not hold eval batches; give --overwrite to start "
                         "over") from None
    n_batches = -(-args.episodes // args.batch)

    def index(c: object) -> bool:
        return isinstance(c, int) and not isinstance(c, bool)

    if index(batches):
        if policy_path(args.policy) == "random":
            raise ValueError(f"{path} was written before the random policy was reseeded per "
                             "batch: its batches cannot be continued; give --overwrite to start "
                             "over")
        done = set(range(batches))
    elif isinstance(batches, list) and all(index(c) for c in batches):
        if len(set(batches)) != len(batches):
            raise bad(f"a batch is listed twice ({sorted(batches)})")
        done = set(batches)
    else:
        raise bad(f"the finished batches must be batch indices, got {batches!r}")
    if not done <= set(range(n_batches)):
        raise bad(f"batches {sorted(done - set(range(n_batches)))} are not batches of "
                  f"{args.episodes} episodes in batches of {args.batch}")
    if not all(index(e) and index(a) for e, a in pairs):
        raise bad("episode and agent numbers must be integers")
    if len(set(pairs)) != len(pairs):
        raise bad("a row of an episode and vehicle is there twice")
    expected = {e for c in done for e in range(c * args.batch, min((c + 1) * args.batch,
                                                                   args.episodes))}
    agents = {a for _, a in pairs}
    if {e for e, _ in pairs} != expected or set(pairs) != {(e, a) for e in expected
                                                           for a in agents}:
        raise bad(f"{len(done)} batches done but rows of {len({e for e, _ in pairs})} "
                  "episodes, or an episode without a row of every vehicle")
    missing = missing_metrics(rows, selected)
    if missing:
        raise ValueError(f"{path} holds rows without the metric(s) {', '.join(missing)} "
                         "(registered since it was written); give --overwrite to start over")


def _write_outputs(out: Path, rows: list[dict], summary: dict,
                   selected: Sequence[Metric] | None = None,
                   columns: Sequence[Metric] | None = None) -> None:
    buf = io.StringIO()
    names = [m.name for m in (metrics() if selected is None else selected)]
    fields = ["policy", "scenario", "condition", "shield"] + ["episode", "agent"] + names
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(out / "episodes.csv", buf.getvalue())
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", markdown(summary["runs"], columns))
    _plot(summary["runs"], out / "summary.png", columns)


def _fmt(m: dict | None, pct: bool | None = False) -> str:
    """``value [lo, hi]`` of one summary entry (``–`` for a run without it, ``– (n = 0)`` when
    no episode has a value), and ``; worst w``
    for the metrics that keep their extreme over the episodes (``min_margin``: the mean of the
    per-episode minima, and the smallest of them)."""
    if m is None:
        return "–"
    if m.get("n") == 0:  # no episode had a value (every makespan NaN: nobody arrived in all)
        return "– (n = 0)"
    f = (lambda x: f"{100 * x:.1f} %") if pct else (lambda x: f"{x:.4g}")
    lo, hi = m["ci95"]
    worst = m.get("worst")  # a minimum or maximum metric: its extreme over the episodes too
    extra = "" if worst is None or worst == m["value"] else f"; worst {f(worst)}"
    return f"{f(m['value'])} [{f(lo)}, {f(hi)}]{extra}"


def _columns(columns: str | Sequence[Metric | str] | None) -> tuple[Metric, ...]:
    if columns is None or isinstance(columns, str):
        return select_metrics(columns)
    return select_metrics([c if isinstance(c, str) else c.name for c in columns])


def _fmt_time(us: float | None) -> str:
    """A step time [µs] in a table cell (``–`` when none was measured)."""
    if us is None:
        return "–"
    return f"{us:.3g}" if us < 1000 else f"{us:.0f}"


def markdown(runs: list[dict], columns: str | Sequence[Metric | str] | None = None, *,
             step_time: bool = False) -> str:
    """A markdown table of runs with 95 % intervals: one column per metric of ``columns``
    (metrics or their names; default: the registered metrics with ``table=True``). A
    ``condition`` column follows the scenario when a run has another sensing condition than
    ``as-designed``; ``step_time`` adds the measured ``step [µs]`` last."""
    cols = _columns(columns)
    cond = any(r.get("condition", DEFAULT_CONDITION) != DEFAULT_CONDITION for r in runs)
    point = any("point" in r for r in runs)  # a compare --sweep's runs
    keys = ["policy", "scenario", *(["point"] if point else []), *(["condition"] if cond else []),
            "shield", "episodes"]
    heads = keys + [m.header for m in cols] + (["step [µs]"] if step_time else [])
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in runs:
        cells = [str(r.get(k, DEFAULT_CONDITION)) for k in keys]
        cells += [_fmt(r.get(m.key), m.percent) for m in cols]
        cells += [_fmt_time(r.get("step_time_us"))] if step_time else []
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _plot(runs: list[dict], path: Path,
          columns: str | Sequence[Metric | str] | None = None) -> None:
    """Bars with 95 % intervals of the shares among ``columns`` (metrics shown as percent)."""
    plt = pyplot()

    shown = [m for m in _columns(columns) if m.percent]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(runs), 1)
    nan = {"value": np.nan, "ci95": [np.nan, np.nan]}
    for k, r in enumerate(runs):
        ms = [r.get(m.key, nan) for m in shown]
        vals = [m["value"] for m in ms]
        err = np.array([[m["value"] - m["ci95"][0], m["ci95"][1] - m["value"]]
                        for m in ms]).reshape(-1, 2).T
        ax.bar(np.arange(len(shown)) + k * width, vals, width, color=f"C{k % 10}",
               edgecolor=f"C{k % 10}", linewidth=1.5,  # (a zero bar stays a line of its colour)
               yerr=np.clip(np.nan_to_num(err), 0.0, None),
               capsize=3, label=wrap(f"{r['policy']} / {r['scenario']} / shield {r['shield']}"
                                     + ("" if r.get("condition", DEFAULT_CONDITION)
                                        == DEFAULT_CONDITION else f" / {r['condition']}"), 40))
    ax.set_xticks(np.arange(len(shown)) + 0.4 - width / 2)
    ax.set_xticklabels([wrap(m.label, 12) for m in shown])
    per_step = [m.label for m in shown if m.kind != "rate"]
    ax.set_ylabel(wrap("share of episodes [-]" + (f"; {', '.join(per_step)}: mean per episode"
                                                  if per_step else ""), 40))
    ax.set_ylim(0, 1.05)
    legend_below(fig, ax, ncol=min(2, len(runs)), title="policy / scenario / filter")
    ax.set_title("Evaluation with 95 % intervals")
    save_png(fig, path)


def build_parser(prog: str = "unicycle eval") -> argparse.ArgumentParser:
    parser = make_parser(prog, __doc__)
    add_dataclass_options(parser, EvalArgs)
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="scenario option (TOML value), repeatable, e.g. n_agents=4")
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "unicycle eval") -> int:
    """Entry point of ``unicycle eval`` / ``python -m unicycle_env.train.eval``."""
    parser = build_parser(prog)
    args = parse_into(EvalArgs, parser, argv)

    def run() -> int:
        args.scenario_options = parse_assignments(parser.parse_args(argv).option, "--option")
        summary = evaluate(args)
        print(markdown(summary["runs"], args.columns))
        out = Path(args.out)
        written = [out / n for n in ("summary.json", "summary.md", "episodes.csv", "summary.png")
                   if (out / n).is_file()] + sorted(out.glob("trajectories_*.png"))
        print(f"results in {out}: {', '.join(p.name for p in written)}")
        for path in summary.get("videos", ()):
            print(f"video: {path}")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
