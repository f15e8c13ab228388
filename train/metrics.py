"""The metrics registry: every per-episode metric of
:func:`unicycle_env.train.rollout.run_episodes`, defined once, and used by ``unicycle eval``,
``unicycle compare`` and ``unicycle certify``.

A metric is a :class:`Metric`: its per-step update (from the world's step output ``out``, the
world ``w``, the mask ``live`` ``(B, 1)`` of the worlds whose episode still runs, and its own
state arrays ``(B, N)``), its per-episode value (a float, bool or int per world × vehicle), and
how it is summarised: ``kind`` over episodes (``"rate"``: a Wilson interval; ``"mean"``: a
seeded bootstrap; ``"min"``/``"max"``: the mean of the per-episode extremes with its bootstrap
interval, plus ``"worst"``; :func:`unicycle_env.train.stats.summarise`) after combining the vehicles
of an episode by ``vehicles`` (``any``, ``all``, ``min``, ``max`` or ``mean``). A label and a unit
head the tables and plots; ``doc`` says what it measures. A metric computed from others
(``unsafe``, ``success``) names them in ``depends`` and gets their values.

A new metric is one file::

    import numpy as np
    from unicycle_env.train.metrics import Metric, register_metric

    @register_metric
    class ShieldSteps(Metric):
        name, kind, label, unit = "shield_steps", "mean", "shield steps", "-"
        doc = "control periods on which the shield acted"

        def start(self, w: World) -> dict:
            return {"n": np.zeros((w.B, w.N))}

        def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
            s["n"] += out["shield_active"] & live

        def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
            return s["n"]

Importing it registers it: the rows of ``run_episodes``, ``episodes.csv``, ``summary.json``,
``compare.csv``/``compare.json`` and ``certify.json`` then hold it (the markdown tables too
with ``table = True``, or when named in ``--columns``). The registry is read when a run starts,
so a metric registered after import counts. :func:`unregister_metric` removes one.

The built-in metrics, per episode and vehicle (true positions, for measurement only):

* ``collision``: the bodies touched (the episode then ends).
* ``violation``: some step had a distance ‖z_i − z_e^c‖ inside the avoidance radius r.
* ``min_margin``: min over time and entities of ‖z_i − z_e^c‖ − r [m].
* ``tracking_rmse``: RMS of ‖z − z^d‖ over the steps with nothing sensed within R [m] (NaN
  when every step sensed something).
* ``intervention_rate``: share of steps on which the shield acted.
* ``peak_torque_ratio``: max |τ|/M over the episode of the wheel torques the controller asked
  for (before saturation at ±M, so > 1 means the torque limit was hit).
* ``deadlock``: stuck far from the reference — for 10 s without a break ‖z − z^d‖ > 0.3 m,
  the error never 0.05 m below its value at the stretch's start and the front point within
  0.3 m of where it was then (standing still or bouncing in place under delayed sensing counts;
  going round a roundabout does not).
* ``unsafe``: a collision or a violation.
* ``success``: no collision, no violation and no deadlock.
* ``return``: the sum of the reward terms over the episode.
* ``steps``: control periods the episode ran (the same for every vehicle of a world).
* ``episode_cost``: control periods with the step's ``cost`` flag (inside an avoidance radius
  r; also on contact in the envs' ``constrained=True`` configuration) over the episode — the
  undiscounted cost return J_c a constrained learner bounds; ``cost_rate``: its share of the
  steps.
* ``time_to_arrival`` [s]: when the vehicle arrived — the start of the stretch of time, lasting
  until the episode's end, over which ‖z − z^d‖ stayed below :data:`ARRIVAL_TOLERANCE` (the
  initial state counts, so a vehicle started at its set-point arrives at 0), provided that
  stretch lasted at least :data:`ARRIVAL_HOLD` and the vehicle's body touched nothing; NaN
  otherwise (an episode's value is the mean over its vehicles that arrived).
* ``arrival`` (``arrival_rate``): the vehicle arrived (a finite ``time_to_arrival``): it is at
  its reference when the episode ends, at the horizon or earlier. Arriving and being pushed off
  again does not count; an episode cut short by other vehicles' contact counts the vehicles
  that had been at their references for the hold by then; a vehicle in contact never arrived.
  An episode: every vehicle.
* ``makespan`` [s]: the last arrival of the episode, the largest ``time_to_arrival`` of its
  vehicles (all of them, also with ``agents="ego"``; the same in each of its rows); NaN when
  some vehicle did not arrive, so its summary is over the episodes in which every vehicle did
  (``n`` counts them) and is read with the arrival rate.
* ``path_length_ratio``: length of the front point's path over the episode divided by the
  ideal length ‖z(0) − z^d(0)‖ + ∫‖ż^d‖dt (the straight line for a set-point), both summed as
  chords at the control period; ≈ 1 for a direct motion, > 1 for detours, < 1 for a vehicle
  that stopped short (or cut across a moving reference); NaN when the ideal length is below
  :data:`PATH_MIN_LENGTH` (a vehicle started at its set-point). Every back-and-forth counts:
  a vehicle chattering in place under sensing noise adds path without progress, so it is read
  with ``arrival``, not as a measure of progress.

* ``uncertified_time``: the share of the vehicle's control periods spent outside what the
  design's certificate covers (:class:`UncertifiedTime`, the mean of the step's
  ``uncertified`` flag): condition (S) of Theorem M (:mod:`unicycle_env.safety.neighbours`)
  broken — an entity within its conflict radius r̄ (true distance) while another estimate lies
  within the rule's reach (h under ``most_urgent``, where the gradients of (17) would tie at
  full strength; R under the sums, whose direction every sensed gradient turns) — or an
  entity whose design, made at the world's control period, is not certified (or whose true
  sensing errors exceed the model the design assumed: ``AgentSpec.assumed_sensing``, the
  ``delta-2x``/``delay+0.5`` conditions), or it sensed something without a shield or under a
  filter other than the paper's law (the theorems are that law's; a CBF-QP's feasibility
  claim is measured by ``infeasible_rate``). A rate of violations is read with it: what part
  of the run the guarantee spoke for.
* ``unflagged_violation``: the vehicle entered an avoidance region without its flag having
  been raised at that period or before (:class:`UnflaggedViolation`): the violations Theorem M
  speaks for. Any above 0 would refute the theorem (or expose the sampled-data gap the design
  leaves uncharged, item 4 of :mod:`unicycle_env.safety.design`).

GCBF+'s per-agent rates (Zhang, So, Garg & Fan, IEEE T-RO 2025; ``test.py`` of
``MIT-REALM/gcbfplus``: ``safe_rate = 1 − is_unsafe.max(axis=0).mean()``, ``finish_rate =
is_finish.max(axis=0).mean()``, ``success_rate = ((1 − is_unsafe.max(axis=0)) ·
is_finish.max(axis=0)).mean()``, the maxima over the steps of the episode, the means over its
agents), for the ``goals`` scenario. Each is a per-vehicle flag whose episode value is the share
of its vehicles (``vehicles = "mean"``), summarised as a mean over the episodes with a bootstrap
interval (the vehicles of an episode are not independent draws) and shown in percent; they are
not default table columns (``--columns safety_rate,certified_rate,reach_rate,goal_success_rate``,
:data:`GOAL_COLUMNS`):

* ``safe`` (``safety_rate``): the vehicle's body touched nothing (not ``collision``; GCBF+'s
  ``collision_mask``: another agent's or an obstacle's body). The episode ends at the first
  contact, so the other vehicles are safe for the time it ran.
* ``certified`` (``certified_rate``): never inside the avoidance radius r (not ``violation``:
  the step's ``cost`` flag), the theorems' claim, stricter than ``safe``.
* ``reached`` (``reach_rate``): at some step within the horizon, the initial state included,
  ‖z − z^d‖ < :data:`GOAL_REACH_RADII` body radii, i.e. the body diameter d (GCBF+'s
  ``finish_mask``: ``‖p − goal‖ < 2 · car_radius``, and its maximum over the steps: reached
  once counts, being pushed off later does not undo it; ``arrival`` is the strict rule).
* ``goal_success`` (``goal_success_rate``): ``safe`` and ``reached`` (GCBF+'s
  ``success_rate``; the key ``success_rate`` is the episode-level ``success``'s).
"""

from __future__ import annotations

import types
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, TypeVar, overload

import numpy as np

from .stats import KINDS, summarise

if TYPE_CHECKING:
    from unicycle_env.world import World
    from unicycle_env.world.columns import StepOutput

__all__ = ["Metric", "METRICS", "KINDS", "VEHICLE_RULES", "RESERVED", "register_metric",
           "unregister_metric", "metrics", "get_metric", "select_metrics", "definitions",
           "MetricSet", "episode_values", "summarise_rows", "missing_metrics", "BUILTIN",
           "DEADLOCK_PROGRESS", "DEADLOCK_RADIUS", "DEADLOCK_ERROR", "DEADLOCK_TIME",
           "ARRIVAL_TOLERANCE", "ARRIVAL_HOLD", "PATH_MIN_LENGTH", "GOAL_REACH_RADII",
           "reach_radius",
           "GOAL_COLUMNS"]

DEADLOCK_RADIUS = 0.3
"""Motion [m]: a far vehicle whose front point moves this far from where its stall began is not
stuck in place (its stall time restarts there): a roundabout is not a deadlock."""
DEADLOCK_PROGRESS = 0.05
"""Progress [m]: a far vehicle whose tracking error falls this much below its value when it
became far, or at its last progress, is not stalled (its stall time restarts there).
Issue 14 replaced the former rule (speed below 0.01 m/s for 10 s), which missed vehicles that
jitter in place at 0.01–0.04 m/s under sensing noise and delay."""
DEADLOCK_ERROR = 0.3
"""Tracking error [m] above which a stalled vehicle counts as far from its reference."""
DEADLOCK_TIME = 10.0
"""Time [s] without progress, far from the reference, that makes a deadlock."""

ARRIVAL_TOLERANCE = 0.05
"""Tracking error ‖z − z^d‖ [m] below which a vehicle is at its reference: a sixth of the body
diameter d = 0.33 m, far inside the deadlock threshold :data:`DEADLOCK_ERROR` and any avoidance
radius r, and reached within seconds by law (10) once nothing is sensed (its error decays
exponentially), so it separates "there" from "stuck near it" without asking for numerical
convergence."""
ARRIVAL_HOLD = 1.0
"""Time [s] the tracking error must stay below :data:`ARRIVAL_TOLERANCE` for an arrival: a
vehicle passing through the 2·0.05 m wide disc around its reference at 0.1 m/s or faster
(about half the front-point speed bound η = mu_bar/k = 0.19 m/s of the iRobot Create) leaves
it sooner, so only a vehicle that has practically stopped at its reference arrives; short
against the episodes (60 s and more), and the time of arrival is the stretch's start, so the
hold does not delay it."""
PATH_MIN_LENGTH = 1e-9
"""Ideal path length [m] below which ``path_length_ratio`` is NaN (nothing to travel)."""
GOAL_REACH_RADII = 2.0
"""Tolerance of ``reached`` in body radii d/2 [-]: ‖z − z^d‖ < 2·(d/2) = d (0.33 m for the
iRobot Create), GCBF+'s ``finish_mask`` (``‖p − goal‖ < car_radius * 2``,
``gcbfplus/env/double_integrator.py`` and its other environments) in this paper's units."""
GOAL_COLUMNS = ("safe", "certified", "reached", "goal_success")
"""GCBF+'s four per-agent rates, the table columns of the ``goals`` benchmark (``--columns``
takes these names or their keys ``safety_rate``, ``certified_rate``, ``reach_rate``,
``goal_success_rate``)."""

VEHICLE_RULES = ("any", "all", "min", "max", "mean")
"""How the vehicles of one episode combine into the episode's value (``mean`` skips NaN;
``min`` and ``max`` propagate it: one NaN vehicle makes the episode NaN, which the summaries
of the ``mean``, ``min`` and ``max`` kinds then leave out, ``n`` counting the others)."""
_DEFAULT_RULE = {"rate": "any", "min": "min", "max": "max", "mean": "mean"}
RESERVED = ("episode", "agent", "policy", "scenario", "shield", "episodes")
"""Names no metric (nor its summary key) may take: the other columns of rows and runs."""
_DTYPES = (bool, int, float)
_FIELDS = ("name", "kind", "label", "unit", "doc", "key", "vehicles", "dtype", "percent",
           "table", "depends")
_METHODS = ("start", "update", "value")


class Metric:
    """One per-episode metric. Subclass it (class attributes and methods) or give the same
    names as keyword arguments (``Metric(name=..., kind=..., value=lambda s, deps: ...)``).

    Attributes:
        name: the row and CSV column; an identifier, not one of :data:`RESERVED`.
        kind: ``"rate"``, ``"mean"``, ``"min"`` or ``"max"``
            (:data:`unicycle_env.train.stats.KINDS`).
        label: its name in tables and plots (default: the name with spaces); unit: ``"-"`` for
            none; doc: one line on what it measures.
        key: its key in the summaries (``summary.json`` runs, ``compare.csv``; default the name).
        vehicles: how one episode's vehicles combine (:data:`VEHICLE_RULES`; default ``any``
            for rates, ``min``/``max`` for those kinds, else ``mean``).
        dtype: ``bool``, ``int`` or ``float``, the type of the per-episode values in the rows.
        percent: shown as a percentage (default: for rates).
        table: a default column of the markdown tables.
        depends: the metrics whose per-episode values :meth:`value` reads (registered first).
    """

    name: str = ""
    kind: str = "mean"
    label: str = ""
    unit: str = "-"
    doc: str = ""
    key: str = ""
    vehicles: str = ""
    dtype: type = float
    percent: bool | None = None
    table: bool = False
    depends: tuple[str, ...] = ()

    def __init__(self, **fields: Any) -> None:
        for k, v in fields.items():
            if k not in _FIELDS + _METHODS:
                raise TypeError(f"Metric got an unknown field {k!r}; fields: "
                                f"{', '.join(_FIELDS + _METHODS)}")
            if k in _METHODS and not callable(v):
                raise TypeError(f"Metric field {k!r} must be callable, got {v!r}")
            setattr(self, k, v)
        self.depends = (self.depends,) if isinstance(self.depends, str) else tuple(self.depends)
        self.label = self.label or self.name.replace("_", " ")
        self.key = self.key or self.name
        self.vehicles = self.vehicles or _DEFAULT_RULE.get(self.kind, "mean")
        if self.percent is None:
            self.percent = self.kind == "rate"
        self._check()

    def _check(self) -> None:
        what = f"metric {self.name!r}"
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"a metric's name must be an identifier, got {self.name!r}")
        for attr in ("name", "key"):
            if getattr(self, attr) in RESERVED:
                raise ValueError(f"{what}: {attr} {getattr(self, attr)!r} is reserved "
                                 f"({', '.join(RESERVED)})")
        if self.kind not in KINDS:
            raise ValueError(f"{what}: kind must be one of {', '.join(KINDS)}, got "
                             f"{self.kind!r}")
        if self.vehicles not in VEHICLE_RULES:
            raise ValueError(f"{what}: vehicles must be one of {', '.join(VEHICLE_RULES)}, got "
                             f"{self.vehicles!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"{what}: dtype must be bool, int or float, got {self.dtype!r}")
        if self.name in self.depends:
            raise ValueError(f"{what} depends on itself")

    # --- the three methods a metric defines -------------------------------------------------
    def start(self, w: World) -> dict:
        """The state at the start of a batch of ``w.B`` episodes of ``w.N`` vehicles: a dict of
        arrays, usually ``(B, N)`` (none for a metric computed from others)."""
        return {}

    def update(self, state: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        """Update ``state`` in place after one control period: ``out`` is the world's step
        output, ``w`` the world after the step, ``live`` ``(B, 1)`` the worlds whose episode
        ran this step (the others ended earlier and must not count)."""

    def value(self, state: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        """The per-episode values ``(B, N)`` (or broadcastable to it) at the end of the
        episodes; ``deps`` holds the values of the metrics in ``depends``."""
        raise NotImplementedError(f"metric {self.name!r} defines no value()")

    # --- presentation -----------------------------------------------------------------------
    @property
    def header(self) -> str:
        """The label with its unit, as tables and axes show it: ``"min margin [m]"``."""
        return self.label if self.unit in ("", "-") else f"{self.label} [{self.unit}]"

    def definition(self) -> dict:
        """What the summaries record of this metric."""
        return {"name": self.name, "key": self.key, "kind": self.kind,
                "vehicles": self.vehicles, "unit": self.unit, "label": self.label,
                "doc": self.doc, "depends": list(self.depends)}

    def __repr__(self) -> str:
        return f"<Metric {self.name} ({self.kind}, {self.unit})>"


_REGISTRY: dict[str, Metric] = {}
_M = TypeVar("_M", bound="Metric | type[Metric]")
METRICS = types.MappingProxyType(_REGISTRY)
"""The registered metrics by name, in registration order (a live, read-only view)."""


@overload
def register_metric(metric: None = None, *, replace: bool = False) -> Callable[[_M], _M]: ...


@overload
def register_metric(metric: _M, *, replace: bool = False) -> _M: ...


def register_metric(metric: Metric | type[Metric] | None = None, *,
                    replace: bool = False) -> Any:
    """Register a :class:`Metric` instance or subclass (instantiated with no arguments); as a
    decorator it returns the class. ``replace=True`` redefines a metric of the same name in
    its place; otherwise a taken name or summary key is a ``ValueError``, as are dependencies
    that are not registered (or that would make a cycle)."""
    if metric is None:
        return lambda m: register_metric(m, replace=replace)
    inst = metric() if isinstance(metric, type) and issubclass(metric, Metric) else metric
    if not isinstance(inst, Metric):
        raise TypeError(f"register_metric takes a Metric or a subclass, got {metric!r}")
    if inst.name in _REGISTRY and not replace:
        raise ValueError(f"a metric named {inst.name!r} is already registered (give "
                         "replace=True to redefine it)")
    missing = [d for d in inst.depends if d not in _REGISTRY]
    if missing:
        raise ValueError(f"metric {inst.name!r} depends on {', '.join(missing)}, which must be "
                         "registered first")
    for m in _REGISTRY.values():
        if m.name != inst.name and inst.key in (m.key, m.name):
            raise ValueError(f"metric {inst.name!r}: summary key {inst.key!r} is taken by "
                             f"metric {m.name!r}")
    _order({**_REGISTRY, inst.name: inst}.values())  # a ValueError on a cycle
    _REGISTRY[inst.name] = inst  # a replaced metric keeps its place
    return metric


def _order(selected: Iterable[Metric]) -> list[Metric]:
    """``selected`` with every metric after the metrics it depends on (otherwise in the given
    order); ``ValueError`` on a dependency cycle or one outside ``selected``."""
    by_name = {m.name: m for m in selected}
    done: dict[str, Metric] = {}
    visiting: list[str] = []

    def visit(m: Metric) -> None:
        if m.name in done:
            return
        if m.name in visiting:
            cycle = " -> ".join(visiting[visiting.index(m.name):] + [m.name])
            raise ValueError(f"metric dependencies make a cycle: {cycle}")
        visiting.append(m.name)
        for d in m.depends:
            if d not in by_name:
                raise ValueError(f"metric {m.name!r} depends on {d!r}, which is not among the "
                                 "metrics computed")
            visit(by_name[d])
        visiting.pop()
        done[m.name] = m

    for m in by_name.values():
        visit(m)
    return list(done.values())


def unregister_metric(name: str) -> Metric:
    """Remove a registered metric (``ValueError`` if another one depends on it)."""
    metric = get_metric(name)
    users = [m.name for m in _REGISTRY.values() if name in m.depends]
    if users:
        raise ValueError(f"metric {name!r} is used by {', '.join(users)}; unregister them first")
    del _REGISTRY[name]
    return metric


def metrics() -> tuple[Metric, ...]:
    """The registered metrics in registration order (dependencies before their users)."""
    return tuple(_REGISTRY.values())


def get_metric(name: str) -> Metric:
    """The registered metric ``name`` (``ValueError`` naming the known ones otherwise)."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown metric {name!r}; registered: {', '.join(_REGISTRY)}") \
            from None


def select_metrics(names: str | Sequence[str] | None = None, flag: str = "--columns",
                   default: Iterable[str] | None = None) -> tuple[Metric, ...]:
    """Metrics by name (a comma-separated string or a sequence; a metric's summary key works
    too); none given: ``default`` (names), or every metric with ``table=True``."""
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    if not names:
        if default is None:
            return tuple(m for m in _REGISTRY.values() if m.table)
        names = [n for n in default if n in _REGISTRY]
    by_key = {m.key: m for m in _REGISTRY.values()}
    out = []
    for n in names:
        m = _REGISTRY.get(n) or by_key.get(n)
        if m is None:
            raise ValueError(f"{flag}: unknown metric {n!r}; registered: "
                             f"{', '.join(_REGISTRY)}")
        if m not in out:
            out.append(m)
    return tuple(out)


def definitions(selected: Iterable[Metric] | None = None) -> list[dict]:
    """The definitions (:meth:`Metric.definition`) the summaries record."""
    return [m.definition() for m in (metrics() if selected is None else selected)]


# --- running them ------------------------------------------------------------------------------
class MetricSet:
    """The states of ``metrics`` over one batched world ``w``: :meth:`update` after every step,
    :meth:`rows` at the end."""

    def __init__(self, w: World, selected: Sequence[Metric] | None = None) -> None:
        self.metrics = tuple(metrics() if selected is None else selected)
        self._order = _order(self.metrics)
        self.B, self.N = w.B, w.N
        self.states = {m.name: m.start(w) for m in self.metrics}

    def update(self, out: StepOutput, w: World, live: np.ndarray) -> None:
        """Every metric's :meth:`Metric.update` after one step."""
        for m in self.metrics:
            m.update(self.states[m.name], out, w, live)

    def values(self) -> dict[str, np.ndarray]:
        """Every metric's per-episode values ``(B, N)`` (dependencies computed first)."""
        vals: dict[str, np.ndarray] = {}
        for m in self._order:
            v = np.asarray(m.value(self.states[m.name], {d: vals[d] for d in m.depends}))
            try:
                v = np.broadcast_to(v, (self.B, self.N))
            except ValueError:
                raise ValueError(f"metric {m.name!r} gave values of shape {v.shape}, not "
                                 f"({self.B}, {self.N})") from None
            vals[m.name] = v
        return vals

    def rows(self, first_episode: int = 0) -> list[dict]:
        """One row per episode and vehicle: ``episode``, ``agent`` and every metric."""
        vals = self.values()
        cols = {m.name: np.asarray(vals[m.name], dtype=m.dtype).tolist() for m in self.metrics}
        return [{"episode": first_episode + b, "agent": i,
                 **{name: col[b][i] for name, col in cols.items()}}
                for b in range(self.B) for i in range(self.N)]


# --- summaries ---------------------------------------------------------------------------------
def _combine(v: np.ndarray, rule: str) -> float:
    if rule == "any":
        return float(v.any())
    if rule == "all":
        return float(v.all())
    if rule == "min":
        return float(v.min())
    if rule == "max":
        return float(v.max())
    finite = v[np.isfinite(v)]
    return float(finite.mean()) if finite.size else float("nan")


def episode_values(rows: Sequence[dict], metric: Metric | str) -> list[float]:
    """The metric's value per episode (in the order the episodes first appear), its vehicles
    combined by ``metric.vehicles``."""
    metric = get_metric(metric) if isinstance(metric, str) else metric
    by_ep: dict[int, list] = {}
    for r in rows:
        by_ep.setdefault(r["episode"], []).append(r[metric.name])
    return [_combine(np.array(v, dtype=float), metric.vehicles) for v in by_ep.values()]


def summarise_rows(rows: Sequence[dict], selected: Iterable[Metric] | None = None) -> dict:
    """``{key: {"value", "ci95", "n", ...}}`` of every (selected) metric over the episodes of
    ``rows`` (:func:`unicycle_env.train.stats.summarise` of :func:`episode_values`)."""
    return {m.key: summarise(episode_values(rows, m), m.kind)
            for m in (metrics() if selected is None else selected)}


def missing_metrics(rows: Sequence[dict], selected: Iterable[Metric] | None = None) -> list[str]:
    """The (selected) metrics some row lacks (rows of a run started before they were
    registered)."""
    return [m.name for m in (metrics() if selected is None else selected)
            if any(m.name not in r for r in rows)]


# --- the built-in metrics ----------------------------------------------------------------------
class _Flag(Metric):
    """Whether ``out[field]`` was ever true while the episode ran."""

    kind, dtype, field = "rate", bool, ""

    def start(self, w: World) -> dict:
        return {"any": np.zeros((w.B, w.N), bool)}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["any"] |= out[self.field] & live

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["any"]


class Collision(_Flag):
    name, key, label, field, table = "collision", "collision_rate", "collisions", "contact", True
    doc = "the bodies touched (the episode then ends)"


class Violation(_Flag):
    name, key, label, field, table = ("violation", "avoidance_violation_rate",
                                      "avoidance violations", "cost", True)
    doc = "some step had a distance ‖z_i − z_e^c‖ inside the avoidance radius r"


class MinMargin(Metric):
    name, key, kind, label, unit, table = ("min_margin", "min_distance_margin", "min",
                                           "min margin", "m", True)
    doc = "min over time and entities of ‖z_i − z_e^c‖ − r"

    def start(self, w: World) -> dict:
        return {"min": np.full((w.B, w.N), np.inf)}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["min"] = np.where(live, np.minimum(s["min"], out["margin"]), s["min"])

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["min"]


class TrackingRMSE(Metric):
    name, label, unit, table = "tracking_rmse", "tracking RMSE", "m", True
    doc = "RMS of ‖z − z^d‖ over the steps with nothing sensed within R (NaN if none)"

    def start(self, w: World) -> dict:
        return {"sq": np.zeros((w.B, w.N)), "n": np.zeros((w.B, w.N))}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        free = live & ~w.sensed.any(axis=-1)
        s["sq"] += np.where(free, out["tracking_error"] ** 2, 0.0)
        s["n"] += free

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        n = s["n"]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(n > 0, np.sqrt(s["sq"] / np.where(n > 0, n, 1.0)), np.nan)


class InterventionRate(Metric):
    name, label, percent, table, depends = ("intervention_rate", "intervention", True, True,
                                            ("steps",))
    doc = "share of steps on which the shield acted"
    field = "shield_active"

    def start(self, w: World) -> dict:
        return {"n": np.zeros((w.B, w.N))}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["n"] += out[self.field] & live

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["n"] / np.maximum(deps["steps"], 1)


class PeakTorqueRatio(Metric):
    name, label, vehicles, table = "peak_torque_ratio", "peak τ/M", "max", True
    doc = ("max |τ|/M of the wheel torques the controller asked for, before saturation "
           "(> 1: the torque limit was hit)")

    def start(self, w: World) -> dict:
        return {"peak": np.zeros((w.B, w.N)), "M": np.asarray(w.params.M, dtype=float)}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        ratio = np.abs(out["requested_torques"]).max(-1) / s["M"]
        s["peak"] = np.where(live, np.maximum(s["peak"], ratio), s["peak"])

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["peak"]


class Deadlock(Metric):
    name, key, kind, dtype, label, table = ("deadlock", "deadlock_rate", "rate", bool,
                                            "deadlocks", True)
    doc = (f"stuck far from the reference: for {DEADLOCK_TIME:g} s without a break "
           f"‖z − z^d‖ > {DEADLOCK_ERROR:g} m, never {DEADLOCK_PROGRESS:g} m below its value at "
           f"the stretch's start, the front point within {DEADLOCK_RADIUS:g} m of where it was")

    def start(self, w: World) -> dict:
        return {"stall": np.zeros((w.B, w.N)), "err": np.full((w.B, w.N), np.inf),
                "at": np.zeros((w.B, w.N, 2)), "any": np.zeros((w.B, w.N), bool)}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        err, z = out["tracking_error"], w.front_points()
        far = (err > DEADLOCK_ERROR) & live
        restart = ((err < s["err"] - DEADLOCK_PROGRESS)
                   | (np.linalg.norm(z - s["at"], axis=-1) > DEADLOCK_RADIUS))
        s["err"] = np.where(far, np.where(restart, err, s["err"]), np.inf)
        s["at"] = np.where((far & restart)[..., None], z, s["at"])
        s["stall"] = np.where(far & ~restart, s["stall"] + w.dt, 0.0)
        s["any"] |= s["stall"] >= DEADLOCK_TIME - 1e-9

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["any"]


class Unsafe(Metric):
    name, key, kind, dtype, label = ("unsafe", "unsafe_rate", "rate", bool,
                                     "unsafe (collision or violation)")
    depends = ("collision", "violation")
    doc = "a collision or a violation"

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return deps["collision"] | deps["violation"]


class Success(Metric):
    name, key, kind, dtype, vehicles, table = "success", "success_rate", "rate", bool, "all", True
    depends = ("collision", "violation", "deadlock")
    doc = "no collision, no violation and no deadlock (an episode: every vehicle)"

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return ~(deps["collision"] | deps["violation"] | deps["deadlock"])


class Return(Metric):
    name = "return"
    doc = "sum of the reward terms over the episode"

    def start(self, w: World) -> dict:
        return {"sum": np.zeros((w.B, w.N))}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["sum"] += np.where(live, sum(w.rewards(out).values()), 0.0)

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["sum"]


class Steps(Metric):
    name, dtype, vehicles = "steps", int, "max"
    doc = "control periods the episode ran"

    def start(self, w: World) -> dict:
        return {"n": np.zeros((w.B, w.N), dtype=int)}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["n"] += live

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["n"]


class InfeasibleRate(Metric):
    name, label, percent, table, depends = ("infeasible_rate", "infeasible", True, False,
                                            ("steps",))
    doc = ("share of steps on which the filter's program was infeasible (solved with a slack; "
           "filters reporting an 'infeasible' diagnostic, such as cbf-qp; 0 for the others)")

    def start(self, w: World) -> dict:
        return {"n": np.zeros((w.B, w.N))}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        flag = out.get("shield_diagnostics", {}).get("infeasible")  # type: ignore[union-attr]
        if flag is not None:
            s["n"] += (np.asarray(flag) > 0) & live

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["n"] / np.maximum(deps["steps"], 1)


def reach_radius(w: World) -> np.ndarray:
    """``(N,)`` the distance [m] from its reference within which a vehicle has reached it:
    :data:`GOAL_REACH_RADII` body radii (``reached``, GCBF+'s ``finish_mask``)."""
    return 0.5 * GOAL_REACH_RADII * np.asarray(w.params.d, dtype=float) * np.ones(w.N)


def _tracking_errors(w: World) -> np.ndarray:
    """``(B, N)`` ‖z − z^d‖ [m] of the world's present state (the step output's
    ``tracking_error``, for the state before the first step)."""
    return np.linalg.norm(w.front_points() - w.references()[0], axis=-1)


class CostRate(InterventionRate):
    name, label, percent, table, depends = "cost_rate", "cost rate", True, False, ("steps",)
    doc = ("share of the vehicle's control periods with the safety cost flag (inside an "
           "avoidance radius r; also on contact in the envs' constrained configuration)")
    field = "cost"  # (the share of steps with the flag, as InterventionRate's)


class EpisodeCost(Metric):
    name, label, table = "episode_cost", "episode cost", False
    doc = ("control periods with the safety cost flag over the episode (the undiscounted cost "
           "return J_c of constrained RL, per vehicle)")

    def start(self, w: World) -> dict:
        return {"n": np.zeros((w.B, w.N))}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["n"] += out["cost"] & live

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["n"]


class UncertifiedTime(InterventionRate):
    name, label, percent, table, depends = ("uncertified_time", "outside the certificate",
                                            True, False, ("steps",))
    doc = ("share of the vehicle's control periods outside its certificate (the step's "
           "'uncertified' flag): condition (S) of the several-neighbour theorem broken (an "
           "entity within its conflict radius while another is within the rule's reach: h "
           "under most_urgent, R under the sums; Theorems 4.1/4.2 themselves are pairwise), "
           "an entity whose design at the world's control period is not certified or assumes "
           "smaller sensing errors than the real ones, or anything sensed unshielded or under "
           "a filter other than the paper's law")
    field = "uncertified"  # (the share of steps with the flag, as InterventionRate's)


class UnflaggedViolation(Metric):
    name, label, percent, table, depends = ("unflagged_violation", "violations inside (S)",
                                            True, False, ())
    doc = ("the vehicle entered an avoidance region without having been outside its "
           "certificate (the 'uncertified' flag) at that period or before: what Theorem M "
           "excludes (a count above 0 refutes it, or the sampled-data gap of the design)")

    def start(self, w: World) -> dict:
        return {"flagged": np.zeros((w.B, w.N), bool), "bad": np.zeros((w.B, w.N), bool)}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["flagged"] |= out["uncertified"] & live
        s["bad"] |= out["cost"] & live & ~s["flagged"]

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["bad"]


class TimeToArrival(Metric):
    name, label, unit, depends = "time_to_arrival", "time to arrival", "s", ("collision",)
    doc = (f"start of the final stretch, lasting until the episode's end and at least "
           f"{ARRIVAL_HOLD:g} s, with ‖z − z^d‖ < {ARRIVAL_TOLERANCE:g} m (NaN: not arrived, "
           "or the body touched something)")

    def start(self, w: World) -> dict:
        t = np.broadcast_to(np.asarray(w.t, float)[:, None], (w.B, w.N))
        below = _tracking_errors(w) < ARRIVAL_TOLERANCE
        return {"since": np.where(below, t, np.nan), "end": t.copy()}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        t = np.broadcast_to(np.asarray(w.t, float)[:, None], s["end"].shape)
        below = out["tracking_error"] < ARRIVAL_TOLERANCE
        since = np.where(below, np.where(np.isnan(s["since"]), t, s["since"]), np.nan)
        s["since"] = np.where(live, since, s["since"])
        s["end"] = np.where(live, t, s["end"])

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        held = np.isfinite(s["since"])
        held[held] = s["end"][held] - s["since"][held] >= ARRIVAL_HOLD - 1e-9
        return np.where(held & ~deps["collision"], s["since"], np.nan)


class Arrival(Metric):
    name, key, kind, dtype, vehicles, table = ("arrival", "arrival_rate", "rate", bool, "all",
                                               True)
    label, depends = "arrivals", ("time_to_arrival",)
    doc = ("at its reference when the episode ends: a finite time_to_arrival (an episode: every "
           "vehicle)")

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return np.isfinite(deps["time_to_arrival"])


class Makespan(Metric):
    name, kind, unit, vehicles, table = "makespan", "max", "s", "max", True
    depends = ("time_to_arrival",)
    doc = ("the last arrival of the episode, max of time_to_arrival over its vehicles (NaN: one "
           "did not arrive)")

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        t = deps["time_to_arrival"]  # NaN propagates: the episode has no makespan
        return np.broadcast_to(t.max(axis=-1, keepdims=True), t.shape)


class PathLengthRatio(Metric):
    name = "path_length_ratio"
    doc = (f"front-point path length over ‖z(0) − z^d(0)‖ + ∫‖ż^d‖dt (NaN when that is below "
           f"{PATH_MIN_LENGTH:g} m)")

    def start(self, w: World) -> dict:
        return {"z": w.front_points().copy(), "ref": w.references()[0].copy(),
                "path": np.zeros((w.B, w.N)), "ideal": _tracking_errors(w)}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        z, ref = w.front_points(), w.references()[0]
        s["path"] += np.where(live, np.linalg.norm(z - s["z"], axis=-1), 0.0)
        s["ideal"] += np.where(live, np.linalg.norm(ref - s["ref"], axis=-1), 0.0)
        s["z"], s["ref"] = z.copy(), ref.copy()

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        ok = s["ideal"] >= PATH_MIN_LENGTH
        return np.where(ok, s["path"] / np.where(ok, s["ideal"], 1.0), np.nan)


class _AgentShare(Metric):
    """A per-vehicle flag read as the share of an episode's vehicles (GCBF+'s per-agent rates):
    a mean over the vehicles, then over the episodes (bootstrap), in percent."""

    kind, dtype, vehicles, percent, table = "mean", bool, "mean", True, False


class _Never(_AgentShare):
    """The vehicle never had the flag of the one metric it depends on."""

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return ~deps[self.depends[0]]


class Safe(_Never):
    name, key, label, depends = "safe", "safety_rate", "safe", ("collision",)
    doc = ("the vehicle's body touched nothing (GCBF+'s safety rate, per agent: the share of "
           "an episode's vehicles)")


class Certified(_Never):
    name, key, label, depends = "certified", "certified_rate", "certified", ("violation",)
    doc = ("never inside the avoidance radius r (no cost flag; per agent: the share of an "
           "episode's vehicles)")


class Reached(_AgentShare):
    name, key, label = "reached", "reach_rate", "reached"
    doc = (f"at some step ‖z − z^d‖ < {GOAL_REACH_RADII:g} body radii (d), the initial state "
           "included (GCBF+'s goal-reaching rate, per agent: the share of an episode's "
           "vehicles)")

    def start(self, w: World) -> dict:
        tol = np.broadcast_to(reach_radius(w), (w.B, w.N)).copy()
        return {"tol": tol, "hit": _tracking_errors(w) < tol}

    def update(self, s: dict, out: StepOutput, w: World, live: np.ndarray) -> None:
        s["hit"] |= (out["tracking_error"] < s["tol"]) & live

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return s["hit"]


class GoalSuccess(_AgentShare):
    name, key, label, depends = ("goal_success", "goal_success_rate", "safe and reached",
                                 ("safe", "reached"))
    doc = ("safe and reached (GCBF+'s success rate, per agent: the share of an episode's "
           "vehicles)")

    def value(self, s: dict, deps: dict[str, np.ndarray]) -> np.ndarray:
        return deps["safe"] & deps["reached"]


for _cls in (Collision, Violation, MinMargin, TrackingRMSE, InterventionRate, PeakTorqueRatio,
             Deadlock, Unsafe, Success, Return, Steps, InfeasibleRate, UncertifiedTime,
             UnflaggedViolation, TimeToArrival, Arrival, Makespan, PathLengthRatio):
    _REGISTRY[_cls.name] = _cls()
for _goal_cls in (Safe, Certified, Reached, GoalSuccess):  # GCBF+'s per-agent rates
    _REGISTRY[_goal_cls.name] = _goal_cls()
for _cost_cls in (EpisodeCost, CostRate):  # constrained RL's
    _REGISTRY[_cost_cls.name] = _cost_cls()
_order(_REGISTRY.values())
BUILTIN = tuple(_REGISTRY)
"""The names of the built-in metrics (in the order of the rows' columns)."""
