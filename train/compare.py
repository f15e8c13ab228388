"""``unicycle compare``: the baseline comparison — every policy × scenario × sensing
condition × safety filter.

``unicycle compare --policies tracking,zero,runs/ppo --scenarios circle,clutter --conditions
as-designed,delta-2x --shield none,avoidance --episodes 100 --out DIR``. Each policy (a name of
``unicycle eval`` or a run folder of ``unicycle train``) is evaluated on each scenario under
each sensing condition of ``--conditions`` (:mod:`unicycle_env.scenarios.conditions`; ``all``
= every registered one; default ``as-designed``, the scenario as written) by
:func:`unicycle_env.train.evaluate.evaluate` — the same episodes (seeded per batch) for every
policy, condition and filter of ``--shield`` (a comma list of registered names; ``both`` =
avoidance,none; ``--plugin FILE`` registers more filters and conditions; ``--shield-of
POLICY=NAME1,...``, repeatable, gives one policy its own filters in place of ``--shield``, so a
study runs its rows rather than every policy × filter pair) — into
``DIR/runs/<policy>__<scenario>/`` (``as-designed``) and
``DIR/runs/<policy>__<scenario>__<condition>/`` (the others), each resumable on its own. Then:

* ``DIR/compare.md`` and ``DIR/compare.csv``: one row per policy × scenario × condition ×
  shield with the metrics of ``unicycle eval`` and their 95 % intervals (Wilson for rates,
  bootstrap for means) and the measured step time; ``DIR/compare.json`` with the same and the
  metric definitions. The CSV and JSON hold every metric registered in
  :mod:`unicycle_env.train.metrics` and always a ``condition`` column; the markdown table the unsafe
  rate and the metrics with ``table=True`` (or those of ``--columns``), a ``condition`` column when
  a condition other than ``as-designed`` is run, and ``step [µs]``: the wall time of one environment
  step of one episode (``step_time_us`` of :mod:`unicycle_env.train.evaluate`, a measurement without
  interval, never part of the recorded options);
* ``DIR/safety_vs_tracking.png``: the rate of unsafe episodes (a collision or an avoidance
  violation) against the tracking RMSE, one marker per run with both intervals;
* ``DIR/intervention.png``: the shield's intervention rate per policy and scenario;
* ``DIR/arrivals.png``: the share of vehicles arrived against time (``time_to_arrival`` of
  every vehicle and episode), one line per run;
* ``DIR/conditions.png`` (only with more than one condition): one column of panels per
  scenario, the unsafe-episode rate (Wilson intervals) above the tracking RMSE (bootstrap
  intervals), x = condition, one bar per shield (per policy and shield with several
  policies).

``--sweep KEY=V1,V2,...`` (repeatable) runs every scenario at each combination of the swept
scenario options (``--sweep n_agents=8,32,128,512:10,1024:10 --sweep density=0.39,0.0975``:
ten points; ``V:K`` gives that value its own episode count K), into
``DIR/runs/<policy>__<scenario>__<point>/``; the rows gain a ``point`` column (the CSV one per
key), and ``DIR/sweep.png`` draws the rates of the table (the metrics shown in percent)
against the first key, one row of panels per scenario and value of the others, one line per
policy, shield and sensing condition, and in grey the published curves the scenario lists for
that key and metric (``goals``: GCBF's success rates against N, their dynamics and sensing,
:mod:`unicycle_env.scenarios.published`) where the other keys and the ``--option`` values are
at their defaults.

``--ray local|auto|ADDRESS`` (``--workers N``) runs the units of every eval run (policy ×
scenario × condition × filter × batch, :class:`unicycle_env.train.evaluate.EvalRun`) as Ray tasks,
all in one pool, and gives the same ``compare.json`` as the comparison here (step times aside).

``compare.json`` records the options (``"command"``, ``"args"``) and a sha256 of its content.
Before any work every output folder is checked as ``unicycle eval`` checks its ``--out``:
``DIR`` must be, or be creatable as, a writable folder holding no other run's outputs; a
comparison or a run under ``DIR/runs/`` of other options (or a checkpoint edited since it was
written) is an error, one line on stderr with exit status 2. The same options into the same
folder resume the unfinished runs and reuse the finished ones. ``--overwrite`` deletes the
earlier outputs (the comparison's and those under ``DIR/runs/``) and starts over.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import itertools
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from unicycle_env.scenarios import DEFAULT_CONDITION, GENERATORS, make_scenario
from unicycle_env.scenarios import options as scenario_options
from unicycle_env.scenarios.published import PublishedCurve

from ._args import (
    add_dataclass_options,
    check_minimums,
    make_parser,
    parse_assignments,
    parse_into,
    run_cli,
)
from .distributed import WHERE, check_ray_options, ray_field, workers_field
from .evaluate import (
    NAMED_POLICIES,
    EvalArgs,
    EvalRun,
    file_slug,
    horizon,
    policy_path,
    run_all,
)
from .evaluate import OUTPUTS as EVAL_OUTPUTS
from .figures import MAX_WIDTH, legend_below, pyplot, save_png, wrap
from .io import (
    atomic_write_json,
    atomic_write_text,
    claim_out,
    policy_fingerprint,
    remove_outputs,
    run_record,
)
from .metrics import Metric, definitions, get_metric, metrics, select_metrics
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

__all__ = ["CompareArgs", "OUTPUTS", "compare", "main"]

OUTPUTS = ("compare.json", "compare.md", "compare.csv", "safety_vs_tracking.png",
           "intervention.png", "arrivals.png", "conditions.png", "sweep.png")
"""The files a comparison writes into its ``--out`` (beside the eval runs in ``runs/``);
``conditions.png`` only with more than one sensing condition, ``sweep.png`` only with
``--sweep``."""


EVAL_FIELDS = {f.name: f for f in dataclasses.fields(EvalArgs)}


@dataclasses.dataclass
class CompareArgs:
    """Options of ``unicycle compare``."""

    policies: str = dataclasses.field(default="tracking,zero", metadata={
        "help": "comma-separated policies: tracking, tracking-resolve, tracking-detour, "
                "tracking-navigate, zero, random or run folders, each also as resolve:POLICY, "
                "detour:POLICY or navigate:POLICY (with the deadlock resolution's tangential, "
                "detour or navigation rule)"})
    scenarios: str = dataclasses.field(default="clutter", metadata={
        "help": "comma-separated scenario names"})
    conditions: str = dataclasses.field(default=DEFAULT_CONDITION, metadata={
        "help": "comma-separated " + CONDITION_HELP + "; all = every registered one"})
    shield: str = dataclasses.field(default="both", metadata={"help": SHIELD_HELP})
    episodes: int = dataclasses.field(default=20, metadata={"help": "episodes per run [-]",
                                                            "min": 1})
    seed: int = dataclasses.field(default=0, metadata={"help": "seed of the episodes [-]",
                                                       "min": 0})
    out: str = dataclasses.field(default="results/compare", metadata={"help": "output folder"})
    batch: int = dataclasses.field(default=16, metadata={
        "help": "episodes stepped together [-]", "min": 1})
    max_steps: int | None = dataclasses.field(default=None, metadata={
        "help": "steps per episode [-] (default: each scenario's duration)", "min": 1})
    rule: str = dataclasses.field(default=EvalArgs.rule,
                                  metadata=EVAL_FIELDS["rule"].metadata)
    quiet: bool = dataclasses.field(default=False, metadata={"help": "no progress lines"})
    columns: str = dataclasses.field(default="", metadata={
        "help": "comma-separated metrics of the markdown tables (names of "
                "unicycle_env.train.metrics; default: unsafe and those with table=True); the CSV "
                "and JSON hold every metric"})
    overwrite: bool = dataclasses.field(default=False, metadata={
        "help": "delete the outputs of an earlier comparison in --out (and its runs/) and "
                "start over"})
    plugin: str = plugin_field()
    ray: str | None = ray_field()
    workers: int | None = workers_field()
    scenario_options: dict = dataclasses.field(default_factory=dict, metadata={
        "cli": False, "help": "scenario options for every scenario (--option KEY=VALUE)"})
    sweep: list = dataclasses.field(default_factory=list, metadata={
        "cli": False, "help": "scenario options swept (--sweep KEY=V1,V2:EPISODES,...)"})
    policy_shields: dict = dataclasses.field(default_factory=dict, metadata={
        "cli": False, "help": "the filters of one policy, in place of --shield "
                              "(--shield-of POLICY=NAME1,NAME2)"})


def parse_sweep(items: Sequence[str]) -> list[list]:
    """``["KEY=V1,V2:K,..."]`` (``--sweep``, repeatable) -> ``[[KEY, [[V1, None], [V2, K], ...]],
    ...]``: TOML values (bare words are strings), each with its own episode count K (an int
    >= 1) or None (``--episodes``); ``ValueError`` naming ``--sweep`` for a malformed item, a
    key given twice or a value listed twice."""
    out: list[list] = []
    for item in items or ():
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key or not raw.strip():
            raise ValueError(f"--sweep must be KEY=V1,V2,... (each value optionally :EPISODES), "
                             f"got {item!r}")
        if any(k == key for k, _ in out):
            raise ValueError(f"--sweep: {key!r} is swept twice")
        values: list[list] = []
        for part in raw.split(","):
            text, colon, eps = part.strip().rpartition(":") if ":" in part else (part, "", "")
            text = text.strip()
            try:
                value = tomllib.loads(f"v = {text}")["v"]
            except tomllib.TOMLDecodeError:
                value = text
            n = None
            if colon:
                if not eps.strip().isdigit() or int(eps) < 1:
                    raise ValueError(f"--sweep {key}: the episodes after ':' must be an int "
                                     f">= 1, got {part.strip()!r}")
                n = int(eps)
            if not text or any(v == value for v, _ in values):
                raise ValueError(f"--sweep {key}: an empty or repeated value in {raw!r}")
            values.append([value, n])
        out.append([key, values])
    return out


def sweep_points(sweep: Sequence[Sequence]) -> list[tuple[dict, int | None]]:
    """The points of a parsed sweep: every combination of its values, in order (the first key
    slowest), each with its episode count (the smallest given among its values, else None).
    One point without options when nothing is swept."""
    if not sweep:
        return [({}, None)]
    out = []
    for combo in itertools.product(*[values for _, values in sweep]):
        given = [n for _, n in combo if n is not None]
        out.append(({k: v for (k, _), (v, _) in zip(sweep, combo, strict=True)},
                    min(given) if given else None))
    return out


def point_label(point: dict) -> str:
    """``key=value`` pairs of a sweep point, comma-separated (the table's ``point``)."""
    return ",".join(f"{k}={v}" for k, v in point.items())


def _label(policy: str) -> str:
    inner = policy_path(policy)
    if inner != policy:
        return policy[:len(policy) - len(inner)] + _label(inner)
    p = Path(policy)
    return p.name if (p.exists() and policy not in NAMED_POLICIES) else policy


def _split(text: str, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ValueError(f"--{what} must list at least one name")
    if len(set(items)) != len(items):
        raise ValueError(f"--{what} lists a name twice: {text!r}")
    return items


def parse_policy_shields(items: Sequence[str]) -> dict[str, str]:
    """``["POLICY=NAME1,NAME2", ...]`` (``--shield-of``, repeatable) -> ``{POLICY: "NAME1,NAME2"}``
    (the names as given; checked against the registered filters by :func:`compare`);
    ``ValueError`` naming ``--shield-of`` for a malformed item or a policy given twice."""
    out: dict[str, str] = {}
    for item in items or ():
        policy, sep, names = item.rpartition("=")  # (a run folder's path may hold '=')
        policy = policy.strip()
        if not sep or not policy or not names.strip():
            raise ValueError(f"--shield-of must be POLICY=NAME1,NAME2,... (the filters of that "
                             f"policy), got {item!r}")
        if policy in out:
            raise ValueError(f"--shield-of: {policy!r} is given twice")
        out[policy] = names.strip()
    return out


def _run_args(args: CompareArgs) -> dict:
    skip = ("out", "quiet", "overwrite", "columns", *WHERE,
            *(("policy_shields",) if not args.policy_shields else ()))  # (as before it existed)
    out = {k: v for k, v in dataclasses.asdict(args).items() if k not in skip}
    out["policy_sha256"] = {p: policy_fingerprint(policy_path(p))
                            for p in _split(args.policies, "policies")
                            if policy_fingerprint(policy_path(p)) is not None}
    out["plugin_sha256"] = plugin_fingerprints(args.plugin)
    return out


def compare(args: CompareArgs) -> list[dict]:
    """Run every evaluation and write the comparison; returns the runs (one dict each)."""
    check_minimums(args)
    check_ray_options(args.ray, args.workers)
    load_plugins([args.plugin])
    args.plugin = canonical_plugins(args.plugin)
    args.shield = ",".join(parse_shields(args.shield))
    listed = _split(args.policies, "policies")
    stray = [p for p in args.policy_shields if p not in listed]
    if stray:
        raise ValueError(f"--shield-of names {', '.join(map(repr, stray))}, not among --policies "
                         f"({', '.join(listed)})")
    args.policy_shields = {p: ",".join(parse_shields(v)) for p, v in args.policy_shields.items()}
    conditions = parse_conditions(args.conditions)
    args.conditions = ",".join(conditions)  # canonical ("all" expanded) as recorded
    from unicycle_env.scenarios import SCENARIOS  # read now: a plugin's are registered

    columns = _columns(args.columns)
    policies, scenarios = _split(args.policies, "policies"), _split(args.scenarios, "scenarios")
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown:
        raise ValueError(f"--scenarios: unknown scenario(s) {', '.join(unknown)}; allowed: "
                         f"{', '.join(SCENARIOS)} (a --plugin file can register more)")
    labels = [_label(p) for p in policies]
    if len({file_slug(x) for x in labels}) != len(labels):
        raise ValueError(f"two policies share the name {labels} (as folder names); rename a "
                         "run folder")
    if len({file_slug(c) for c in conditions}) != len(conditions):
        raise ValueError(f"--conditions: two conditions share a folder name "
                         f"({', '.join(conditions)} as {', '.join(map(file_slug, conditions))})")
    out = claim_out(args.out, command="compare", args=_run_args(args), files=OUTPUTS,
                    overwrite=args.overwrite)
    if args.overwrite and (out / "runs").is_dir():  # the runs of the earlier comparison
        for sub in (out / "runs").iterdir():
            if sub.is_dir():
                remove_outputs(sub, EVAL_OUTPUTS)
    points = sweep_points(args.sweep)
    swept = {k for k, _ in args.sweep}
    clash = swept & set(args.scenario_options)
    if clash:
        raise ValueError(f"--sweep and --option both set {', '.join(sorted(clash))}")
    evals = []
    for policy, label in zip(policies, labels, strict=True):
        for scenario in scenarios:
            for point, n in points:
                for condition in conditions:
                    folder = _run_folder(label, scenario, condition)
                    if point:
                        folder += "__" + file_slug(point_label(point))
                    ev = EvalArgs(policy=policy, scenario=scenario, condition=condition,
                                  shield=args.policy_shields.get(policy, args.shield),
                                  plugin=args.plugin,
                                  episodes=args.episodes if n is None else n, seed=args.seed,
                                  batch=args.batch, max_steps=args.max_steps, rule=args.rule,
                                  quiet=args.quiet, columns=args.columns,
                                  out=str(out / "runs" / folder),
                                  scenario_options={**args.scenario_options, **point})
                    # every folder checked before any run
                    evals.append((label, point, ev, EvalRun(ev)))
    selected = metrics()  # as the comparison starts
    run_all([run for *_, run in evals], args.ray, args.workers, args.plugin, "compare")
    runs = []
    for label, point, _, run in evals:
        for r in run.finish()["runs"]:
            runs.append({**r, "policy": label,
                         **({"point": point_label(point), "sweep": point} if point else {})})
    atomic_write_json(out / "compare.json", {**run_record("compare", _run_args(args)),
                                             "runs": runs,
                                             "metric_definitions": definitions(selected)})
    atomic_write_text(out / "compare.md", markdown(runs, columns))
    atomic_write_text(out / "compare.csv", _csv(runs, selected))
    _plot_safety(runs, out / "safety_vs_tracking.png")
    _plot_intervention(runs, out / "intervention.png")
    if len(conditions) > 1:
        _plot_conditions(runs, out / "conditions.png")
    if args.sweep:
        _plot_sweep(runs, args.sweep, out / "sweep.png", columns, args.scenario_options)
    _plot_arrivals([(label, ev.out) for label, _, ev, _ in evals], out / "arrivals.png",
                   max(horizon(make_scenario(ev.scenario, **ev.scenario_options), ev)
                       for _, _, ev, _ in evals))
    return runs


def _run_folder(label: str, scenario: str, condition: str) -> str:
    """``<policy>__<scenario>`` (``as-designed``, as before conditions existed) or
    ``<policy>__<scenario>__<condition>``: the folder of one eval run under ``DIR/runs/``."""
    name = f"{file_slug(label)}__{file_slug(scenario)}"
    return name if condition == DEFAULT_CONDITION else f"{name}__{file_slug(condition)}"


def _csv(runs: list[dict], selected: Sequence[Metric] | None = None) -> str:
    """One row per run: its sensing condition, every metric's value and 95 % interval
    (``KEY``, ``KEY_lo``, ``KEY_hi``; empty for a run without it) and the measured
    ``step_time_us`` [µs] last (empty when none was measured)."""
    selected = metrics() if selected is None else selected
    buf = io.StringIO()
    keys = list(dict.fromkeys(k for r in runs for k in r.get("sweep", {})))
    cols = ["policy", "scenario", *keys, "condition", "shield", "episodes"]
    for m in selected:
        cols += [m.key, f"{m.key}_lo", f"{m.key}_hi"]
    w = csv.writer(buf)
    w.writerow(cols + ["step_time_us"])
    for r in runs:
        row = [r["policy"], r["scenario"], *(r.get("sweep", {}).get(k, "") for k in keys),
               r.get("condition", DEFAULT_CONDITION), r["shield"], r["episodes"]]
        for m in selected:
            s = r.get(m.key)
            row += ["", "", ""] if s is None else [s["value"], *s["ci95"]]
        step = r.get("step_time_us")
        w.writerow(row + ["" if step is None else step])
    return buf.getvalue()


DEFAULT_COLUMNS = ("unsafe",)
"""The comparison's first table column(s); the metrics with ``table=True`` follow."""


def _columns(columns: str | Sequence[Metric | str] | None) -> tuple[Metric, ...]:
    if columns is not None and not isinstance(columns, str):
        columns = [c if isinstance(c, str) else c.name for c in columns]
    if columns:
        return select_metrics(columns)
    return select_metrics(None, default=[*DEFAULT_COLUMNS,
                                         *(m.name for m in select_metrics(None))])


def markdown(runs: list[dict], columns: str | Sequence[Metric | str] | None = None) -> str:
    """One table: policy × scenario (× condition, when not only ``as-designed``) × shield with
    the metrics of ``columns`` (default: unsafe and the metrics with ``table=True``), their 95 %
    intervals, and the measured step time [µs]."""
    from .evaluate import markdown as eval_markdown

    return eval_markdown(runs, _columns(columns), step_time=True)


def _err(m: dict) -> list[list[float]]:
    v, (lo, hi) = m["value"], m["ci95"]
    return [[max(v - lo, 0.0) if np.isfinite(v - lo) else 0.0],
            [max(hi - v, 0.0) if np.isfinite(hi - v) else 0.0]]


def _shield_colors(runs: list[dict]) -> dict[str, str]:
    """One colour per filter of the runs (``none`` red), the same in every figure."""
    palette = ["tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink",
               "tab:olive", "tab:cyan"]
    named = [n for n in dict.fromkeys(r["shield"] for r in runs) if n != "none"]
    colors = {"none": "tab:red", **{n: palette[k % len(palette)] for k, n in enumerate(named)}}
    return {n: c for n, c in colors.items() if any(r["shield"] == n for r in runs)}


SAFETY_LEGEND_RUNS = 12
"""Up to this many runs the safety figure's legend names each run; beyond, it keys the
marker's shape, colour, fill and size."""


def _plot_safety(runs: list[dict], path: Path, x: str = "tracking_rmse",
                 y: str = "unsafe") -> None:
    """Metric ``y`` against metric ``x`` (names), one marker per run with both intervals: the
    marker's shape is the policy's, its colour the filter's, its fill the scenario's and, with
    several sensing conditions, its size the condition's. No labels on the points (they would
    overlap): the legend below names each run, or (more than :data:`SAFETY_LEGEND_RUNS` runs)
    keys the shapes, colours, fills and sizes."""
    from matplotlib.lines import Line2D

    mx, my = get_metric(x), get_metric(y)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    markers = "osD^v<>pP*X"
    fills = ("full", "none", "left", "right", "bottom", "top")
    policies = sorted({r["policy"] for r in runs})
    scenarios = sorted({r["scenario"] for r in runs})
    conditions = _conditions_of(runs)
    colors = _shield_colors(runs)
    several = len(conditions) > 1
    per_run = len(runs) <= SAFETY_LEGEND_RUNS

    def size(r: dict) -> float:
        return 7.0 + (3.0 * conditions.index(_condition(r)) if several else 0.0)

    for r in runs:
        vx, vy = r.get(mx.key), r.get(my.key)  # (the summaries of the two metrics)
        if vx is None or vy is None or not np.isfinite(vx["value"]):
            continue
        label = " / ".join([r["policy"], r["scenario"], *([_condition(r)] if several else []),
                            f"filter {r['shield']}"])
        ax.errorbar(vx["value"], vy["value"], xerr=_err(vx), yerr=_err(vy),
                    marker=markers[policies.index(r["policy"]) % len(markers)],
                    color=colors[r["shield"]], ms=size(r), capsize=3, lw=0.8, alpha=0.7,
                    fillstyle=fills[scenarios.index(r["scenario"]) % len(fills)],
                    label=wrap(label, 45) if per_run else None)  # (alpha: coincident runs show)
    ax.set_xlabel(mx.header)
    ax.set_ylabel(wrap(my.header + (" [share of episodes]" if my.kind == "rate" else ""), 40))
    if my.percent:
        ax.set_ylim(-0.05, 1.05)
    lo, hi = ax.get_xlim()
    if lo > 0 and hi / lo > 10:  # a log axis where the runs span a decade, else ticks by them
        ax.set_xscale("log")
    ax.grid(alpha=0.3)
    ax.set_title(f"{my.label} against {mx.label}, 95 % intervals")
    if per_run:
        n = len(ax.get_legend_handles_labels()[1])
        legend_below(fig, ax, ncol=1 if n <= 4 else 2,
                     title=("policy / scenario / condition / filter (shape: policy, colour: "
                            "filter, fill: scenario, size: condition)") if several else
                     "policy / scenario / filter (shape: policy, colour: filter, fill: "
                     "scenario)")
    else:  # one column per key: filter colours, policy shapes, scenario fills, condition sizes
        def entry(label: str, **style: Any) -> Line2D:
            return Line2D([], [], ls="none", color=style.pop("color", "gray"), label=label,
                          **style)

        keys = [[entry("colour: filter", alpha=0)]
                + [entry(k, color=c, marker="s", ms=8) for k, c in colors.items()],
                [entry("shape: policy", alpha=0)]
                + [entry(wrap(p, 30), marker=markers[k % len(markers)], ms=8)
                   for k, p in enumerate(policies)],
                [entry("fill: scenario", alpha=0)]
                + [entry(sc, marker="o", ms=8, fillstyle=fills[k % len(fills)])
                   for k, sc in enumerate(scenarios)]]
        if several:
            keys.append([entry("size: condition", alpha=0)]
                        + [entry(c, marker="o", ms=7.0 + 3.0 * k)
                           for k, c in enumerate(conditions)])
        rows = max(len(k) for k in keys)
        handles = [h for k in keys for h in k + [entry("", alpha=0)] * (rows - len(k))]
        fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0),
                   ncol=len(keys), frameon=False)
    save_png(fig, path)


def _condition(run: dict) -> str:
    return run.get("condition", DEFAULT_CONDITION)


def _conditions_of(runs: list[dict]) -> list[str]:
    """The runs' sensing conditions, in order of appearance."""
    return list(dict.fromkeys(_condition(r) for r in runs))


def _bar(run: dict, several: bool, conditions: bool = False) -> str:
    text = f"{run['policy']}\n{run['shield']}" if several else run["policy"]
    return f"{text}\n{_condition(run)}" if conditions else text


def _plot_arrivals(folders: list[tuple[str, str]], path: Path, until: float,
                   name: str = "time_to_arrival") -> None:
    """The share of vehicles arrived against time up to the horizon ``until`` [s]
    (:mod:`unicycle_env.train.metrics`' ``time_to_arrival``, every vehicle of every episode), one
    line per run (policy × scenario × condition × shield), from the runs' ``episodes.csv``; nothing
    when that metric is not registered."""
    import math

    from .metrics import METRICS

    if name not in METRICS:
        return
    curves = []
    for label, folder in folders:
        with open(Path(folder) / "episodes.csv", newline="") as f:
            for r in csv.DictReader(f):
                curves.append(((label, r["scenario"], r["condition"], r["shield"]),
                               float(r[name]) if r[name] not in ("", "nan") else math.nan))
    runs = list(dict.fromkeys(k for k, _ in curves))
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    several = len({k[1] for k in runs}) > 1
    styles = ["-", "--", ":", "-."]
    for n, k in enumerate(runs):
        t = np.array([v for kk, v in curves if kk == k])
        done = np.sort(t[np.isfinite(t)])
        share = np.arange(1, done.size + 1) / max(t.size, 1)
        label = " / ".join([k[0]] + ([k[1]] if several else []) + [f"shield {k[3]}"]
                           + ([] if k[2] == DEFAULT_CONDITION else [k[2]]))
        ax.step(np.r_[0.0, done, until], np.r_[0.0, share, share[-1] if share.size else 0.0],
                where="post", ls=styles[n % len(styles)], lw=1.5,
                label=f"{label}: {100 * done.size / max(t.size, 1):.0f} % of vehicles")
    ax.set_xlabel("time to arrival [s] (tracking error below tolerance to the end)")
    ax.set_ylabel("vehicles arrived [share]")
    ax.set_xlim(0, until)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    legend_below(fig, ax, ncol=1 if len(runs) <= 4 else 2 if len(runs) <= 24 else 3)
    ax.set_title("Arrivals: the share of vehicles at their references, against time")
    save_png(fig, path)


def _plot_intervention(runs: list[dict], path: Path, name: str = "intervention_rate") -> None:
    """Metric ``name`` per policy × filter and scenario, for the runs with a filter."""
    metric = get_metric(name)
    plt = pyplot()
    on = [r for r in runs if r["shield"] != "none"]
    several = len({r["shield"] for r in on}) > 1
    conds = len(_conditions_of(on)) > 1
    policies = list(dict.fromkeys(_bar(r, several, conds) for r in on))
    fig, ax = plt.subplots(figsize=(min(MAX_WIDTH, max(8.0, 0.45 * len(policies) + 2.0)), 4.5))
    scenarios = list(dict.fromkeys(r["scenario"] for r in on))
    width = 0.8 / max(len(scenarios), 1)
    for k, sc in enumerate(scenarios):
        vals: list[float] = []
        errs: list[list[float]] = [[], []]
        for p in policies:
            r = next((r for r in on if _bar(r, several, conds) == p and r["scenario"] == sc),
                     None)
            m = (r or {}).get(metric.key) or {"value": np.nan, "ci95": [np.nan, np.nan]}
            vals.append(m["value"])
            e = _err(m)
            errs[0].append(e[0][0])
            errs[1].append(e[1][0])
        ax.bar(np.arange(len(policies)) + k * width, vals, width, yerr=errs, capsize=3,
               label=sc, color=f"C{k % 10}", edgecolor=f"C{k % 10}", linewidth=1.5)
    ax.set_xticks(np.arange(len(policies)) + 0.4 - width / 2)
    # a few bars: a label of stacked lines each; many: one line each (they are turned)
    ax.set_xticklabels(["\n".join(wrap(line, 18) for line in p.split("\n"))
                        if len(policies) <= 6 else p.replace("\n", " / ") for p in policies])
    ax.set_ylabel(wrap(metric.header + (f": {metric.doc}" if metric.doc else ""), 40))
    if metric.percent:  # a share: never below 0 (an all-zero plot shows [0, 1])
        top = ax.get_ylim()[1]
        ax.set_ylim(0.0, top if top > 0 else 1.0)
    ax.set_title(f"{metric.label} per policy (with a filter)")
    legend_below(fig, ax, title="scenario")
    save_png(fig, path)


def _plot_conditions(runs: list[dict], path: Path,
                     names: Sequence[str] = ("unsafe", "tracking_rmse")) -> None:
    """One row of panels per scenario, one column per metric of ``names`` (default: the
    unsafe-episode rate with its Wilson interval, the tracking RMSE with its bootstrap
    interval): x = sensing condition, one bar per shield (per policy and shield when the runs
    have several policies), 95 % intervals as error bars; the legend below. At most
    :data:`~unicycle_env.train.figures.MAX_WIDTH` inches wide, whatever the number of
    scenarios (they add rows)."""
    shown = [get_metric(n) for n in names]
    plt = pyplot()
    scenarios = list(dict.fromkeys(r["scenario"] for r in runs))
    conditions = _conditions_of(runs)
    several = len({r["policy"] for r in runs}) > 1

    def group(r: dict) -> str:
        return f"{r['policy']} / {r['shield']}" if several else r["shield"]

    groups = list(dict.fromkeys(group(r) for r in runs))
    colors = {} if several else _shield_colors(runs)
    width = 0.8 / max(len(groups), 1)
    nan = {"value": np.nan, "ci95": [np.nan, np.nan]}
    panel = min(MAX_WIDTH / len(shown), max(4.5, 0.9 * len(conditions) + 1.5))
    fig, axes = plt.subplots(len(scenarios), len(shown), squeeze=False, sharex=True,
                             figsize=(panel * len(shown), 2.8 * len(scenarios) + 0.8))
    x = np.arange(len(conditions))
    for row, sc in enumerate(scenarios):
        for col, metric in enumerate(shown):
            ax = axes[row][col]
            for k, g in enumerate(groups):
                ms = [next((r.get(metric.key) or nan for r in runs if r["scenario"] == sc
                            and _condition(r) == c and group(r) == g), nan)
                      for c in conditions]
                errs = np.array([e for m in ms for e in _err(m)]).reshape(-1, 2).T
                ax.bar(x + (k - (len(groups) - 1) / 2) * width, [m["value"] for m in ms],
                       width, yerr=errs, capsize=3, label=g, color=colors.get(g))
            if metric.percent:
                ax.set_ylim(0, 1.05)
            ax.set_ylabel(wrap(metric.header + (" [share of episodes]" if metric.kind == "rate"
                                                else ""), 28))
            ax.grid(axis="y", alpha=0.3)
            ax.set_title(f"{sc}: {metric.label}")
            if row == len(scenarios) - 1:
                ax.set_xticks(x)
                ax.set_xticklabels(conditions)
                ax.set_xlabel("sensing condition")
    legend_below(fig, axes[0][0], ncol=min(4, len(groups)),
                 title="policy / shield" if several else "shield")
    fig.suptitle(f"{' and '.join(m.label for m in shown)} per sensing condition, 95 % "
                 "intervals")
    save_png(fig, path)


def _plot_sweep(runs: list[dict], sweep: Sequence[Sequence], path: Path,
                columns: Sequence[Metric], fixed: dict | None = None) -> None:
    """The swept rates: one column of panels per rate among ``columns`` (the metrics shown in
    percent), one row per scenario and value of the other swept keys; x = the first swept
    key's values (a log axis for numbers spanning a decade or more), one line per policy,
    shield and sensing condition with its 95 % intervals, and the scenario's published curves
    of the metric against that key (:mod:`unicycle_env.scenarios.published`) in grey where the
    other keys and the ``fixed`` options (``--option``) are at their defaults; the legend
    below."""
    shown = [m for m in columns if m.percent] or [get_metric("unsafe")]
    plt = pyplot()
    first = sweep[0][0]
    xs = [v for v, _ in sweep[0][1]]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
    rest = [k for k, _ in sweep[1:]]
    rows = list(dict.fromkeys((r["scenario"], tuple(r["sweep"].get(k) for k in rest))
                              for r in runs if "sweep" in r))
    several = len({r["policy"] for r in runs}) > 1
    conditions = len({r.get("condition") for r in runs}) > 1  # one line per condition too
    lines = list(dict.fromkeys((r["policy"], r["shield"], r.get("condition")) for r in runs))
    colors = _shield_colors(runs)
    panel = min(MAX_WIDTH / len(shown), 4.5)
    fig, axes = plt.subplots(len(rows), len(shown), squeeze=False, sharex=True,
                             figsize=(panel * len(shown), 2.8 * len(rows) + 0.9))
    nan = {"value": np.nan, "ci95": [np.nan, np.nan]}
    styles = ["-", "--", ":", "-."]
    policies = sorted({p for p, _, _ in lines})
    markers = {c: "os^vDP*X"[n % 8] for n, c in enumerate(dict.fromkeys(c for *_, c in lines))}
    published = False
    for i, (sc, others) in enumerate(rows):
        for j, metric in enumerate(shown):
            ax = axes[i][j]
            for k, (pol, sh, cond) in enumerate(lines):
                ms = [next((r.get(metric.key) or nan for r in runs
                            if r["scenario"] == sc and r["policy"] == pol and r["shield"] == sh
                            and r.get("condition") == cond
                            and r.get("sweep", {}).get(first) == x
                            and tuple(r["sweep"].get(q) for q in rest) == others), nan)
                      for x in xs]
                pos = xs if numeric else list(range(len(xs)))
                errs = np.array([e for m in ms for e in _err(m)]).reshape(-1, 2).T
                label = " / ".join([pol] * several + [sh] + [str(cond)] * conditions)
                ax.errorbar(pos, [m["value"] for m in ms], yerr=errs, capsize=3,
                            marker=markers[cond], ms=max(3.0, 8.0 - 1.5 * k), alpha=0.85,
                            color=colors.get(sh),  # (sizes: coincident lines show)
                            ls=styles[policies.index(pol) % len(styles)] if several else "-",
                            label=label)
            curves = (_published(sc, metric.key, first,
                                 {**(fixed or {}), **dict(zip(rest, others, strict=True))})
                      if numeric else [])
            published |= bool(curves)
            for c, curve in enumerate(curves):  # within the swept range
                inside = [(x, y) for x, y in curve.points if min(xs) <= x <= max(xs)]
                if inside:
                    px, py = zip(*inside, strict=True)
                    ax.plot(px, py, ls=("--", ":", "-.")[c % 3], marker="x+d"[c % 3], ms=5,
                            color="0.5", lw=1.0, label=curve.label)
            if numeric and min(xs) > 0 and max(xs) / min(xs) >= 10:
                ax.set_xscale("log")
                ax.set_xticks(xs)
                ax.set_xticklabels([f"{v:g}" for v in xs])
                ax.minorticks_off()
            elif not numeric:
                ax.set_xticks(range(len(xs)))
                ax.set_xticklabels([str(v) for v in xs])
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            where = ", ".join(f"{q}={v}" for q, v in zip(rest, others, strict=True))
            if i == 0:
                ax.set_title(wrap(metric.label, 30))
            if i == len(rows) - 1:
                ax.set_xlabel(first)
            if j == 0:
                ax.set_ylabel(wrap(f"{sc}{', ' + where if where else ''}: share", 28))
    title = " / ".join(["policy"] * several + ["shield"] + ["condition"] * conditions)
    legend_below(fig, None, ncol=min(4, len(lines)),
                 title=title + ("; grey: published results" if published else ""))
    fig.suptitle(f"rates against {first}, 95 % intervals")
    save_png(fig, path)


def _published(scenario: str, metric: str, option: str,
               others: dict[str, Any]) -> list[PublishedCurve]:
    """The published curves of ``scenario``'s generator (its ``published``) of ``metric``
    against ``option``, when every other option given (``others``: swept or fixed) is at its
    default."""
    cls = GENERATORS.get(scenario)
    if cls is None:
        return []
    defaults = {o.name: o.default for o in scenario_options(scenario)}
    if any(not _same(v, defaults.get(k)) for k, v in others.items()):
        return []
    return [c for c in getattr(cls, "published", ()) if c.metric == metric and c.option == option]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return bool(np.isclose(a, b, rtol=1e-9, atol=0.0))
    return bool(a == b)


def build_parser(prog: str = "unicycle compare") -> argparse.ArgumentParser:
    parser = make_parser(prog, __doc__)
    add_dataclass_options(parser, CompareArgs)
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="scenario option (TOML value) for every scenario, repeatable")
    parser.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="a scenario option swept over its values (each value "
                             "optionally V:EPISODES, its own episode count), repeatable (the "
                             "runs cover every combination); writes sweep.png")
    parser.add_argument("--shield-of", action="append", default=[], metavar="POLICY=NAME1,...",
                        help="the safety filters of one policy of --policies, in place of "
                             "--shield (repeatable: the rows of a study that pairs policies "
                             "and filters, not all of them)")
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "unicycle compare") -> int:
    """Entry point of ``unicycle compare`` / ``python -m unicycle_env.train.compare``."""
    parser = build_parser(prog)
    args = parse_into(CompareArgs, parser, argv)

    def run() -> int:
        raw = parser.parse_args(argv)
        args.scenario_options = parse_assignments(raw.option, "--option")
        args.sweep = parse_sweep(raw.sweep)
        args.policy_shields = parse_policy_shields(raw.shield_of)
        runs = compare(args)
        print(markdown(runs, args.columns))
        out = Path(args.out)
        print(f"results: {out / 'compare.md'}, {out / 'compare.csv'}, {out / 'compare.json'} "
              f"and the figures beside them")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
