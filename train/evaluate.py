"""``unicycle eval``: any policy on a scenario, with the shield on, off or both.

Writes ``DIR/episodes.csv`` (one row per episode and vehicle), ``DIR/summary.json``
(``{"schema_version", "command", "args", "runs": [{"policy", "scenario", "shield", "episodes",
METRIC: {"value", "ci95", "n"}}], "sha256"}``), ``DIR/summary.md`` and ``DIR/summary.png``,
all atomically. Metrics are defined in :mod:`train.rollout`; per episode they are aggregated
over vehicles (any collision, violation or deadlock; the smallest margin; the mean RMSE and
intervention rate; the largest torque ratio; success when every vehicle succeeds), then given
with 95 % intervals over episodes (Wilson for rates, a seeded bootstrap for means).

A run interrupted after some batches resumes from ``DIR/checkpoint.json`` when started again
with the same options; finished batches are neither lost nor counted twice. The checkpoint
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
import io
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from safety.avoidance import RULES
from unicycle_env.actions import ACTION_TYPES
from unicycle_env.scenarios import SCENARIOS, make_scenario

from ._args import (
    add_dataclass_options,
    check_minimums,
    make_parser,
    parse_assignments,
    parse_into,
    run_cli,
)
from .io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    claim_out,
    policy_fingerprint,
    read_checkpoint,
    run_record,
    write_checkpoint,
)
from .progress import Progress
from .rollout import METRICS, run_episodes
from .stats import summarise

__all__ = ["EvalArgs", "OUTPUTS", "run_args", "prepare", "make_policy", "policy_interface",
           "evaluate", "aggregate", "markdown", "main"]

OUTPUTS = ("checkpoint.json", "summary.json", "summary.md", "summary.png", "episodes.csv")
"""The files an eval run writes into its ``--out``."""

KINDS = {"collision_rate": ("collision", "rate", "any"),
         "avoidance_violation_rate": ("violation", "rate", "any"),
         "min_distance_margin": ("min_margin", "min", "min"),
         "tracking_rmse": ("tracking_rmse", "mean", "mean"),
         "intervention_rate": ("intervention_rate", "mean", "mean"),
         "peak_torque_ratio": ("peak_torque_ratio", "mean", "max"),
         "deadlock_rate": ("deadlock", "rate", "any"),
         "unsafe_rate": ("unsafe", "rate", "any"),
         "success_rate": ("success", "rate", "all")}


@dataclasses.dataclass
class EvalArgs:
    """Options of ``unicycle eval``."""

    policy: str = dataclasses.field(default="tracking", metadata={
        "help": "tracking (law (10)), zero, random, or a run folder of unicycle train or an SB3 "
                "model (.zip); a run acts with its own action type and neighbours"})
    scenario: str = dataclasses.field(default="paper-example1", metadata={
        "help": "scenario name", "choices": list(SCENARIOS)})
    shield: str = dataclasses.field(default="both", metadata={
        "help": "avoidance law of the scenario's shielding vehicles", "choices": ["on", "off",
                                                                                  "both"]})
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
                "safety.design)"})
    rule: str = dataclasses.field(default="most_urgent", metadata={
        "help": "composition rule for several sensed entities (saturated_sum is unsafe with "
                "several neighbours)", "choices": list(RULES)})
    action_type: str = dataclasses.field(default="acceleration", metadata={
        "help": "action space of the policy", "choices": list(ACTION_TYPES)})
    quiet: bool = dataclasses.field(default=False, metadata={"help": "no progress line"})
    overwrite: bool = dataclasses.field(default=False, metadata={
        "help": "delete the outputs of an earlier run in --out and start over (without it, "
                "--out must hold no outputs or those of a run with the same options)"})
    scenario_options: dict = dataclasses.field(default_factory=dict, metadata={
        "cli": False, "help": "scenario options (--option KEY=VALUE)"})


def run_args(args: EvalArgs) -> dict:
    """The options that define an eval run's outputs (recorded in them, compared on resume),
    with the sha256 of a policy given as a path (:func:`train.io.policy_fingerprint`)."""
    out = {k: v for k, v in dataclasses.asdict(args).items()
           if k not in ("out", "quiet", "overwrite")}
    out["policy_sha256"] = policy_fingerprint(args.policy)
    return out


def prepare(args: EvalArgs) -> Path:
    """Check the options and ``--out`` before any work (see the module docstring)."""
    check_minimums(args)
    return claim_out(args.out, command="eval", args=run_args(args), files=OUTPUTS,
                     overwrite=args.overwrite)


def make_policy(name: str, scenario, action_type: str = "acceleration", seed: int = 0):
    """A policy from a name (tracking, zero, random) or a path to a trained model."""
    from agents.base import RandomPolicy, ZeroPolicy
    from agents.tracking import TrackingAgent

    if name == "tracking":
        params = None
        if action_type == "wheel_torque":
            agents = scenario.sample(np.random.default_rng(0)).agents
            dicts = {tuple(a.params.as_dict().items()) for a in agents}
            if len(dicts) > 1:
                raise ValueError("the tracking agent acts in wheel torques only when all "
                                 "vehicles share their physical parameters")
            params = agents[0].params
        return TrackingAgent(action_type, params=params)
    if name == "zero":
        return ZeroPolicy()
    if name == "random":
        return RandomPolicy(seed)
    path = Path(name)
    if not path.exists():
        raise ValueError(f"policy must be tracking, zero, random or an existing path; "
                         f"{name!r} is none of them")
    from agents.learned import load_policy

    return load_policy(path)


def policy_interface(policy, action_type: str) -> tuple[str, int]:
    """``(action_type, n_neighbours)`` a policy acts with: a trained run's own, else the given
    action type and the envs' default of 4 neighbours."""
    trained_type = getattr(policy, "action_type", None)
    trained_k = getattr(policy, "n_neighbours", None)
    return (trained_type or action_type), (4 if trained_k is None else int(trained_k))


def aggregate(rows: list[dict]) -> dict:
    """The metrics of one run from its episode-and-vehicle rows."""
    by_ep: dict[int, list[dict]] = {}
    for r in rows:
        by_ep.setdefault(r["episode"], []).append(r)
    out = {"episodes": len(by_ep)}
    for name, (field, kind, how) in KINDS.items():
        per_ep = []
        for ep_rows in by_ep.values():
            v = np.array([r[field] for r in ep_rows], dtype=float)
            if how == "any":
                per_ep.append(float(v.any()))
            elif how == "all":
                per_ep.append(float(v.all()))
            elif how == "min":
                per_ep.append(float(v.min()))
            elif how == "max":
                per_ep.append(float(v.max()))
            else:
                finite = v[np.isfinite(v)]
                per_ep.append(float(finite.mean()) if finite.size else float("nan"))
        out[name] = summarise(per_ep, kind)
    return out


def _runs(args: EvalArgs) -> list[bool]:
    return {"on": [True], "off": [False], "both": [True, False]}[args.shield]


def evaluate(args: EvalArgs) -> dict:
    """Run the evaluation the options describe and write its outputs; returns the summary."""
    out = prepare(args)
    options = run_args(args)
    ckpt_path = out / "checkpoint.json"
    saved = read_checkpoint(ckpt_path, "eval", options, ("runs",))
    runs_state = saved["runs"] if saved is not None else {}
    scenario = make_scenario(args.scenario, **args.scenario_options)
    all_rows, runs = [], []
    for shield in _runs(args):
        key = "on" if shield else "off"
        state = runs_state.get(key, {"batches": 0, "rows": []})
        _check_state(ckpt_path, state, args)
        label = f"eval {args.policy} {args.scenario} shield={key}"
        done = min(state["batches"] * args.batch, args.episodes)
        policy = make_policy(args.policy, scenario, args.action_type, args.seed)
        action_type, n_neighbours = policy_interface(policy, args.action_type)
        prog = Progress(label, args.episodes, done, enabled=not args.quiet)

        def save(c, rows, key=key):
            runs_state[key] = {"batches": c + 1, "rows": rows}
            write_checkpoint(ckpt_path, "eval", options, {"runs": runs_state})

        new_rows, _ = run_episodes(scenario, policy, shield=shield, episodes=args.episodes,
                                   seed=args.seed, batch=args.batch, max_steps=args.max_steps,
                                   action_type=action_type, n_neighbours=n_neighbours,
                                   control_dt=args.control_dt, rule=args.rule, progress=prog,
                                   agents=getattr(policy, "agents", None) or "all",
                                   first_batch=state["batches"],
                                   on_batch=lambda c, rows, prev=state["rows"]: save(
                                       c, prev + rows))
        rows = state["rows"] + new_rows
        for r in rows:
            all_rows.append({"policy": args.policy, "scenario": args.scenario, "shield": key,
                             **r})
        metrics = aggregate(rows)
        if metrics["episodes"] != args.episodes:  # a guard: never report fewer, silently
            raise ValueError(f"{ckpt_path} and this run give {metrics['episodes']} of "
                             f"{args.episodes} episodes (shield {key}); give --overwrite to "
                             "start over")
        runs.append({"policy": args.policy, "scenario": args.scenario, "shield": key,
                     **metrics})
    summary = {**run_record("eval", options), "runs": runs,
               "metric_definitions": "see train/rollout.py"}
    _write_outputs(out, all_rows, summary)
    return summary


def _check_state(path: Path, state: dict, args: EvalArgs) -> None:
    """A checkpointed run (hash and options already verified) must hold the rows of exactly
    its finished batches."""
    try:
        batches, rows = int(state["batches"]), state["rows"]
        episodes = {int(r["episode"]) for r in rows}
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path} does not hold eval batches; give --overwrite to start "
                         "over") from None
    expected = set(range(min(batches * args.batch, args.episodes)))
    if batches < 0 or episodes != expected:
        raise ValueError(f"{path} is inconsistent: {batches} batches done but rows of "
                         f"{len(episodes)} episodes; give --overwrite to start over")


def _write_outputs(out: Path, rows: list[dict], summary: dict) -> None:
    buf = io.StringIO()
    fields = ["policy", "scenario", "shield"] + ["episode", "agent"] + list(METRICS)
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(out / "episodes.csv", buf.getvalue())
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", markdown(summary["runs"]))
    _plot(summary["runs"], out / "summary.png")


def _fmt(m: dict, pct: bool = False) -> str:
    f = (lambda x: f"{100 * x:.1f} %") if pct else (lambda x: f"{x:.4g}")
    lo, hi = m["ci95"]
    return f"{f(m['value'])} [{f(lo)}, {f(hi)}]"


def markdown(runs: list[dict]) -> str:
    """A markdown table of runs with 95 % intervals."""
    head = ("| policy | scenario | shield | episodes | collisions | avoidance violations | "
            "min margin [m] | tracking RMSE [m] | intervention | peak τ/M | deadlocks | "
            "success |")
    lines = [head, "|" + "---|" * 12]
    for r in runs:
        lines.append(
            f"| {r['policy']} | {r['scenario']} | {r['shield']} | {r['episodes']} | "
            f"{_fmt(r['collision_rate'], True)} | {_fmt(r['avoidance_violation_rate'], True)} | "
            f"{_fmt(r['min_distance_margin'])} | {_fmt(r['tracking_rmse'])} | "
            f"{_fmt(r['intervention_rate'], True)} | {_fmt(r['peak_torque_ratio'])} | "
            f"{_fmt(r['deadlock_rate'], True)} | {_fmt(r['success_rate'], True)} |")
    return "\n".join(lines) + "\n"


def _plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["collision_rate", "avoidance_violation_rate", "deadlock_rate", "success_rate",
             "intervention_rate"]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(runs), 1)
    for k, r in enumerate(runs):
        vals = [r[n]["value"] for n in names]
        err = np.array([[r[n]["value"] - r[n]["ci95"][0], r[n]["ci95"][1] - r[n]["value"]]
                        for n in names]).T
        ax.bar(np.arange(len(names)) + k * width, vals, width,
               yerr=np.clip(np.nan_to_num(err), 0.0, None),
               capsize=3, label=f"{r['policy']} / {r['scenario']} / shield {r['shield']}")
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2)
    ax.set_xticklabels([n.replace("_rate", "").replace("_", " ") for n in names])
    ax.set_ylabel("share of episodes (steps for intervention) [-]")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7)
    ax.set_title("Evaluation with 95 % intervals")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def build_parser(prog: str = "unicycle eval") -> argparse.ArgumentParser:
    parser = make_parser(prog, __doc__)
    add_dataclass_options(parser, EvalArgs)
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="scenario option (TOML value), repeatable, e.g. n_agents=4")
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "unicycle eval") -> int:
    parser = build_parser(prog)
    args = parse_into(EvalArgs, parser, argv)

    def run() -> int:
        args.scenario_options = parse_assignments(parser.parse_args(argv).option, "--option")
        summary = evaluate(args)
        print(markdown(summary["runs"]))
        print(f"results: {Path(args.out) / 'summary.json'}, {Path(args.out) / 'episodes.csv'}")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
