"""The batched world: B independent worlds × N vehicles, M static obstacles, P scripted movers.

Every environment of the package (single-agent, multi-agent, vector) is a view of a
:class:`World`. All per-step work is array work over ``(B, N, ...)``; the physics is
:mod:`unicycle_env.dynamics`, the shield :mod:`safety.avoidance`, the tracking law
:mod:`agents.tracking` — nothing here re-implements an equation.

Entities. Each vehicle senses the *entities* ``e = 0 … E−1``: the N vehicles (itself excluded),
then the M obstacles, then the P movers. Distances are measured as in the paper, from the
sensing vehicle's front point ``z_i`` to the entity's centre ``z_e^c`` (notes §5).

Sensing (Assumption 4.2). At every control instant vehicle i receives, for each entity within
its detection radius ``R_i`` (the region D_ij of the paper), an estimate
``ẑ_e = z_e^c(t − T_i) + noise``, quantised, possibly lost (dropout: the last estimate is held).
"Within R_i" is judged on the position the measurement reports: entity e is sensed iff
``‖z_i(t) − z_e^c(t − T_i)‖ <= R_i`` (the delayed, noise-free centre against the present front
point; with ``T_i = 0`` the true distance). The law (16)–(17) is zero beyond R in the
*estimated* distance, so this gate and the law's support coincide up to the noise: the
avoidance input never drops out while the delayed estimate is still inside h, as a gate on the
present true distance did (Experiment 3, 1 s delay: off for 0.44 s from t ≈ 10.4 s with the
estimate inside h; peak torque in the conflict 0.37 M against 0.24 M with this gate from
diagonal headings, 0.47 M against 0.25 M from the scenario's edge headings). The
interpolated centre is within ``T_i·η_e^c`` of the true one (24), so an entity truly within
``R_i − T_i·η_e^c`` is sensed and (20)'s ``r̄ < R − Δ`` still puts the conflict region inside
the gate.
Entities out of range are not measured and their track is dropped, so the first sample after
an entity enters range is always received. Random numbers are drawn for every pair each step
(:meth:`_draws`), so the generator's stream does not depend on the geometry.
The delay uses linear interpolation in a history buffer of past centres, so the delay error is
bounded by ``T_i ·`` (speed bound) exactly as in (24). The shield uses only these estimates.

Time. Control runs at ``1/control_dt`` (default 50 Hz); wheel torques are held over the control
period (zero-order hold) and (1) is integrated by RK4 with ``substeps`` steps (default 4);
states agree to 1e-6 between 1 and 8 substeps over 10 s (tested).

Safety filters. The world has one :class:`safety.SafetyFilter` (``shield=``; the paper's law
by default) that the vehicles of ``shielded_agents`` run; see :mod:`safety.base` for what a
filter sees and what the world enforces around it.

Backends. The numpy stages of :meth:`World.step` are the specification. With numba installed
the whole step runs as one compiled call (:mod:`unicycle_env._accel`, built from the same
elementwise functions) when :meth:`World.fused` allows it: the filter is a built-in
(:data:`COMPILED_FILTERS`) and no stage of :data:`FUSED_METHODS` is overridden; a user's
filter, a subclass's sensing or reward change runs in numpy, never bypassed.
``UNICYCLE_BACKEND=numpy`` forces the numpy path. The two agree to 1e-12 on the tested
rollouts, and golden trajectories of the paper's scenarios guard both.

Generators. :meth:`reset` and :meth:`step` take one ``numpy.random.Generator`` for all worlds
or one per world (then world b equals a B = 1 world given that generator; the vector env
uses this).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import operator
import warnings
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from agents.tracking import tracking_law
from safety.avoidance import RULES, UNSAFE_RULES, clip_to_disc, disc_scale
from safety.avoidance_filter import AvoidanceFilter
from safety.base import FilterInputs, NoFilter, SafetyFilter, is_no_filter, make_filter
from safety.cbf import CBFQPFilter
from safety.design import AvoidanceDesign, agent_designs, check_control_period, max_control_dt

from . import _accel
from . import dynamics as dyn
from .actions import acceleration_action, disc_to_square, square_to_disc
from .params import VehicleParams
from .rewards import REWARD_TERMS, reward_terms
from .scenarios import make_scenario
from .scenarios.base import Scenario
from .trajectories import lissajous

__all__ = ["RewardWeights", "World", "StepFlags", "STATIC", "MOVING", "MAX_SUBSTEPS",
           "MAX_WORLD_BYTES", "world_bytes", "COMPILED_FILTERS", "FUSED_METHODS",
           "FUSED_FILTER_METHODS"]


FUSED_METHODS = ("nominal_inputs", "shield_inputs", "filter_inputs", "shield_actions",
                 "tracking_actions", "tracking_inputs", "_sense", "_diagnostics", "rewards",
                 "entity_positions", "references", "front_points", "front_velocities",
                 "true_offsets", "estimated_offsets", "nearest_estimates", "_delayed_positions",
                 "ref", "mover", "_check_state")
"""The :class:`World` stages the compiled step fuses: a subclass, an instance or a patch of
``World`` itself that replaces any of them steps in numpy, so the change takes effect
(checked at every step against the functions of this module)."""
OBSERVE_STAGES = ("front_points", "front_velocities", "references", "ref")
"""The stages the compiled observation fuses (:meth:`World.observe_fused`)."""
_FUSED_SET = frozenset(FUSED_METHODS)
FUSED_FILTER_METHODS = {NoFilter: ("filter",), AvoidanceFilter: ("filter",),
                        CBFQPFilter: ("filter", "constraints", "distances", "check_options")}
"""Per compiled filter class, the methods the fused step implements: one replaced on the class
or the instance sends the step down the numpy path, which calls it."""
COMPILED_FILTERS = tuple(FUSED_FILTER_METHODS)
"""The filter classes the fused compiled step implements (exact classes: a subclass, like any
other filter, runs the numpy path, which is the specification)."""
_BUILTIN_FILTER_FN = {cls: {m: getattr(cls, m) for m in ms}
                      for cls, ms in FUSED_FILTER_METHODS.items()}
_METHOD_GETTERS = {cls: operator.attrgetter(*ms) for cls, ms in FUSED_FILTER_METHODS.items()}
_FILTER_GETTER = operator.attrgetter("filter")
PACKED = frozenset({"params", "G", "kappa", "noise_radius", "noise_std", "noise_clip", "quant",
                    "dropout", "R", "max_drops", "_lag_lo", "_lag_frac", "gain_r", "gain_R",
                    "gain_h", "gain_K", "not_self", "diam", "bounds", "v_limit", "omega_limit",
                    "mu_bar", "k", "L", "H", "Delta", "Delta_hold", "speed_bounds", "kind",
                    "cooperative"})
"""Attributes packed into the compiled step's constants: assigning one rebuilds them."""


class _StageWatch(type):
    """The metaclass of :class:`World`: counts every change of a class attribute (a patch of
    ``World`` or of a subclass, even after stepping), so that :meth:`World.fused` can cache its
    class check and still see the change."""

    version = 0

    def __setattr__(cls, name, value):
        _StageWatch.version += 1
        super().__setattr__(name, value)

    def __delattr__(cls, name):
        _StageWatch.version += 1
        super().__delattr__(name)


_CLASS_OK: dict[tuple, bool] = {}  # (class, stages, version) -> none replaced

STATIC, MOVING = 0, 1
_LISSAJOUS_KEYS = ("center", "amp", "freq", "phase")
_NONE3, _NONE4 = np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 2))  # a noise source that is off
SPEED_LIMIT_FACTOR = 2.0
"""Over-speed termination: |v| > 2 F/k or |ω| > 2 tau_max/k. Under the bounded law (‖u‖ <=
mu_bar, acceleration actions, or the shield acting) and ``k·control_dt <= 1`` Lemma 2.1 holds
exactly under the torque hold (:mod:`safety.design`), so |v| <= F/k and the limit is never
reached. It is reached by raw wheel-torque actions — (1) has no friction, so held torques
accelerate without bound, shielded or not while nothing is sensed — and by control periods
beyond ``1/k`` (the worlds refuse a shield there; unshielded vehicles at ``k·dt > 1`` can
over-speed under law (10) too)."""


@dataclasses.dataclass(frozen=True)
class RewardWeights:
    """Weights of the named reward terms (each term is ``−weight · quantity``).

    Attributes:
        tracking: per metre of tracking error ‖z − z^d‖ [1/m].
        effort: per unit of ``(‖u‖/mu_bar)²`` [-].
        safety: per step with the cost flag set (inside an avoidance radius r) [-].
        contact: once, on physical contact (bodies overlap) [-].

    Each weight is a real number (``int``, ``float``, numpy scalar; not ``bool`` or ``str``:
    ``TypeError``) that is finite and >= 0 (``ValueError``); it is stored as a float.
    :meth:`coerce` also takes a dict of some of the names.
    """

    tracking: float = 1.0
    effort: float = 0.01
    safety: float = 1.0
    contact: float = 10.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise TypeError(f"RewardWeights.{f.name} must be a real number (int or float, "
                                f"not bool or str), got {v!r} ({type(v).__name__})")
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RewardWeights.{f.name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, f.name, float(v))

    @classmethod
    def coerce(cls, value) -> RewardWeights:
        """The weights ``value`` asks for: ``None`` (the defaults), a :class:`RewardWeights`,
        or a mapping of some of the term names to weights (the others keep their defaults).

        Raises:
            TypeError: another type. ValueError: an unknown term name (listing the allowed).
        """
        names = [f.name for f in dataclasses.fields(cls)]
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            unknown = [k for k in value if k not in names]
            if unknown:
                raise ValueError(f"reward_weights has unknown key(s) "
                                 f"{', '.join(sorted(map(repr, unknown)))}; allowed: "
                                 f"{', '.join(names)}")
            return cls(**value)
        raise TypeError(f"reward_weights must be None, a RewardWeights or a dict of "
                        f"{', '.join(names)} -> weight, got {type(value).__name__}")


def _as_lissajous(refs) -> dict[str, np.ndarray]:
    """Stack references into Lissajous parameters ``(len(refs), 2)``; ValueError otherwise."""
    params = []
    for ref in refs:
        if not hasattr(ref, "lissajous"):
            raise ValueError(
                f"references must be circles, figure-eights or set-points in the world, got "
                f"{type(ref).__name__}"
            )
        params.append({k: np.broadcast_to(v, (2,)) for k, v in ref.lissajous().items()})
    return {k: np.stack([p[k] for p in params]) if params else np.zeros((0, 2))
            for k in ("center", "amp", "freq", "phase")}



MAX_SUBSTEPS = 1000
"""Largest ``substeps`` (RK4 steps per control period) a :class:`World` takes. States agree to
1e-6 between 1 and 8 substeps (module docstring); 1000 (a 20 µs step at 50 Hz) is far beyond
any use, and a larger count only makes a step slower (``substeps=10**9`` never returned)."""

MAX_WORLD_BYTES = 4 * 2**30
"""Largest estimated memory of a :class:`World`'s arrays (:func:`world_bytes`): 4 GiB. Enough
for 8192 worlds of 4 vehicles or about 200 worlds of 256 vehicles; a larger request (many
worlds, vehicles or obstacles, or a long sensing delay over a short control period) is refused
with the estimate instead of exhausting the machine's memory."""


def world_bytes(n_worlds: int, n_vehicles: int, n_entities: int, history: float) -> float:
    """Estimated peak memory [bytes] of a world: 8-byte floats ``B·(2·H·E + 40·N·E + 64·N)``
    for B worlds, N vehicles, E entities and H history steps (the delayed centres ``(B, H, E,
    2)``, then the per-pair estimates, masks and step temporaries: peaks of about 35 floats per
    vehicle-entity pair were measured)."""
    B, N, E = (float(min(n, 2**62)) for n in (n_worlds, n_vehicles, n_entities))
    return 8.0 * B * (2.0 * min(float(history), 1e30) * E + 40.0 * N * E + 64.0 * N)


def _fixed(attr: str, doc: str, what: str) -> property:
    """A read-only property over ``attr``: assigning it raises ``AttributeError`` (the value is
    baked into the designs and the compiled step's packed constants)."""

    def set_(self, value):
        raise AttributeError(f"World.{what} is fixed at construction: build a new World")

    return property(lambda self: getattr(self, attr), set_, doc=doc)


class StepFlags(NamedTuple):
    """The switches of one kind of step, checked once (:meth:`World.step_flags`)."""

    on: np.ndarray                 # (N,) or (B, N) the vehicles whose filter is on (read-only)
    torque: np.ndarray | None      # (N,) wheel-torque actions (not the background's), or None
    background: np.ndarray | None  # (N,) vehicles on law (10), or None (none)
    filter: SafetyFilter           # the world's filter they were made for
    kernel_on: np.ndarray          # on as (1, N) or (B, N), contiguous
    kernel_torque: np.ndarray      # torque, all False for None
    kernel_background: np.ndarray  # background, all False for None
    any_on: bool                   # some filter is on
    given: tuple                   # (torque, shielded, background) as given


class World(metaclass=_StageWatch):
    """B worlds of one scenario family, stepped together.

    Args:
        scenario: a registered scenario name (with its default options), a
            :class:`~unicycle_env.scenarios.Scenario` or a generator with ``sample``.
        n_worlds: B (an int >= 1; the arrays must fit :data:`MAX_WORLD_BYTES`).
        control_dt: control period [s] (> 0).
        substeps: RK4 steps per control period (an int in ``[1, MAX_SUBSTEPS]``).
        shield: the safety filter (:func:`safety.base.make_filter`): ``True``/
            ``"avoidance"`` (the paper's law (16), the default), ``False``/``"none"`` (no
            filter: nobody shields), another registered name or a
            :class:`safety.SafetyFilter` instance.
        shielded_agents: which vehicles run the filter: ``None`` (the scenario's shielding
            vehicles), ``(N,)`` booleans, or vehicle indices.
        rule: composition rule for several sensed entities, see :data:`safety.avoidance.RULES`
            (used by the paper's law; other filters may read it from ``inputs.rule``).
        reward_weights: :class:`RewardWeights`, a dict of some of its names (see
            :meth:`RewardWeights.coerce`) or None (the defaults).

    Wrong types raise ``TypeError``, wrong values ``ValueError``, each naming the argument.
    The structure (N, M, P, vehicle parameters, designs, sensing) is fixed at construction from
    ``scenario.sample(default_rng(0))``; every reset samples a new episode of the same shape.
    """

    def __init__(self, scenario, n_worlds: int = 1, *, control_dt: float = 0.02,
                 substeps: int = 4, shield="avoidance", shielded_agents=None,
                 rule: str = "most_urgent", reward_weights: RewardWeights | None = None):
        for name, value, hi in (("n_worlds", n_worlds, None), ("substeps", substeps,
                                                               MAX_SUBSTEPS)):
            allowed = f"an int >= 1{'' if hi is None else f' and <= {hi} (MAX_SUBSTEPS)'}"
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise TypeError(f"{name} must be {allowed}, got {value!r} "
                                f"({type(value).__name__})")
            if value < 1 or (hi is not None and value > hi):
                raise ValueError(f"{name} must be {allowed}, got {value!r}")
        if isinstance(control_dt, bool) or not isinstance(control_dt, numbers.Real):
            raise TypeError(f"control_dt must be a real number (int or float) > 0 [s], got "
                            f"{control_dt!r} ({type(control_dt).__name__})")
        if not (math.isfinite(control_dt) and control_dt > 0):
            raise ValueError(f"control_dt must be a finite number > 0 [s], got {control_dt!r}")
        if isinstance(scenario, str):  # a registered name, with its default options
            scenario = make_scenario(scenario)
        if not hasattr(scenario, "sample"):
            raise TypeError(f"scenario must be a name, a Scenario or a generator with "
                            f"sample(rng), got {type(scenario).__name__}")
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        self.family = scenario
        self.template: Scenario = scenario.sample(np.random.default_rng(0))
        tpl = self.template
        self.B, self.N = int(n_worlds), len(tpl.agents)
        self.M, self.P = len(tpl.obstacles), len(tpl.movers)
        self.E = self.N + self.M + self.P
        if self.N == 0:
            raise ValueError("a scenario needs at least one vehicle")
        self._dt, self._substeps, self._rule = float(control_dt), int(substeps), rule
        self._weights = RewardWeights.coerce(reward_weights)
        self.params: VehicleParams = VehicleParams.stack([a.params for a in tpl.agents])
        p = self.params
        self.k, self.mu_bar, self.L = p.k, p.mu_bar, p.L
        # Over-speed termination limits [m/s], [rad/s] (SPEED_LIMIT_FACTOR).
        self.v_limit = SPEED_LIMIT_FACTOR * np.asarray(p.v_max, float) * np.ones(self.N)
        self.omega_limit = SPEED_LIMIT_FACTOR * np.asarray(p.omega_max, float) * np.ones(self.N)
        self.G = np.array([a.G for a in tpl.agents])
        self.kappa = np.array([a.kappa for a in tpl.agents])
        self.__dict__.update(_fused_cache=(None, False), _observe_cache=(None, False))
        self.filter: SafetyFilter = make_filter(shield)
        self.shielded_agents = self._agent_mask(shielded_agents,
                                                np.array([a.shield for a in tpl.agents]))
        self.shielded_agents.flags.writeable = False  # fixed: the default per-step switches
        self._no_flags = np.zeros(self.N, dtype=bool)  # (N,) all False, for the kernel
        self._no_flags.flags.writeable = False
        self.cooperating = np.zeros(self.N, dtype=bool)
        """(N,) vehicles that run a safety filter in this env even where a step switches them
        off, because something else filters them (``ShieldWrapper`` over other wrappers filters
        the ego before the env's step, which then shields only the others): the filters'
        ``shielding`` input is ``on | cooperating``. Assigned as a whole (it is kept as a
        read-only copy)."""

        # Entities and their kinds.
        self.kind = np.array([MOVING] * self.N + [STATIC] * self.M + [MOVING] * self.P)
        self.cooperative = np.arange(self.E) < self.N
        self.diam = np.concatenate([np.asarray(p.d, dtype=float) * np.ones(self.N),
                                    [o.diameter for o in tpl.obstacles],
                                    [m.diameter for m in tpl.movers]])
        self.speed_bounds = np.concatenate([np.asarray(p.v_max, dtype=float) * np.ones(self.N),
                                            np.zeros(self.M),
                                            [m.speed_bound for m in tpl.movers]])
        self.not_self = np.ones((self.N, self.E), dtype=bool)
        self.not_self[np.arange(self.N), np.arange(self.N)] = False

        # Designs: per vehicle and kind, broadcast to (N, E) gain tables.
        self.designs: list[dict[str, AvoidanceDesign]] = agent_designs(tpl, self.dt)
        # Sampled data: a shield needs k·control_dt <= 1 (safety.design, Lemma 2.1 under the
        # torque hold); checked here for the scenario's shields and at every step for others.
        self._period_ok = np.atleast_1d(self.dt <= max_control_dt(self.params) * (1 + 1e-12))
        self._all_periods_ok = bool(self._period_ok.all())
        self._warned = False  # the unsafe-rule warning, once per world
        self.check_shield_period(self.shielded)
        names = {STATIC: "static", MOVING: "moving"}
        table = {key: np.zeros((self.N, self.E))
                 for key in ("r", "R", "h", "K_a", "Delta", "Delta_hold")}
        for i, ds in enumerate(self.designs):
            fallback = next(iter(ds.values()))  # for pairs that never occur (itself)
            for e in range(self.E):
                d = ds.get(names[self.kind[e]], fallback)
                for key in table:
                    table[key][i, e] = getattr(d, key)
        self.gain_r, self.gain_R, self.gain_h = table["r"], table["R"], table["h"]
        self.gain_K, self.Delta = table["K_a"], table["Delta"]
        self.Delta_hold = table["Delta_hold"]  # (η_z + η_j^c)·control_dt of each design
        self.R = np.array([a.R for a in tpl.agents])

        # Sensing parameters per vehicle.
        self.sensing = sens = [a.sensing for a in tpl.agents]
        self.delay = np.array([s.delay for s in sens])
        self.noise_radius = np.array([s.noise_radius for s in sens])
        self.noise_std = np.array([s.noise_std for s in sens])
        self.noise_clip = np.array([s.noise_clip for s in sens])
        self.quant = np.array([s.quantization for s in sens])
        self.dropout = np.array([s.dropout_prob for s in sens])
        self.max_drops = np.array([
            np.iinfo(np.int64).max if s.max_dropout_time is None
            else int(math.floor(s.max_dropout_time / self.dt + 1e-9)) for s in sens])
        self._sources = (bool(np.any(self.noise_radius > 0)), bool(np.any(self.noise_std > 0)),
                         bool(np.any(self.dropout > 0)))
        need = world_bytes(self.B, self.N, self.E, float(np.max(self.delay)) / self.dt + 2)
        if need > MAX_WORLD_BYTES:
            raise ValueError(
                f"n_worlds = {self.B} worlds of {self.N} vehicles and {self.E} entities with a "
                f"{float(np.max(self.delay)):.3g} s sensing delay at control_dt = {self.dt:g} s "
                f"need about {need / 2**30:.3g} GiB of arrays (world_bytes), more than "
                f"MAX_WORLD_BYTES = {MAX_WORLD_BYTES / 2**30:g} GiB; use fewer worlds, vehicles "
                "or obstacles, or a shorter delay")
        steps = self.delay / self.dt
        self._lag_lo = np.floor(steps + 1e-12).astype(int)
        self._lag_frac = steps - self._lag_lo
        self.H = int(self._lag_lo.max()) + 2

        self.bounds = scenario.bounds()
        self._allocate()

    dt = _fixed("_dt", "The control period [s], fixed at construction (the designs, the hold "
                "check and the compiled step's packed constants depend on it).", "dt (control_dt)")
    substeps = _fixed("_substeps", "RK4 steps per control period, fixed at construction.",
                      "substeps")
    rule = _fixed("_rule", "The composition rule, fixed at construction.", "rule")
    weights = _fixed("_weights", "The reward weights, fixed at construction (packed into the "
                     "compiled step).", "weights (reward_weights)")

    @property
    def shielded(self) -> np.ndarray:
        """``(N,)`` the vehicles that run the world's filter by default (none with
        :class:`~safety.base.NoFilter`); :meth:`step`'s ``shielded`` overrides it per step."""
        return self._default_on().copy()

    def _default_on(self) -> np.ndarray:
        """:attr:`shielded` without the copy (cached per filter; read-only)."""
        cached = getattr(self, "_on_cache", None)
        if cached is None or cached[0] is not self.filter or cached[1] is not self.shielded_agents:
            on = (np.zeros(self.N, dtype=bool) if is_no_filter(self.filter)
                  else self.shielded_agents.copy())
            on.flags.writeable = False
            cached = self._on_cache = (self.filter, self.shielded_agents, on)
        return cached[2]

    def _agent_mask(self, agents, default: np.ndarray) -> np.ndarray:
        """``(N,)`` bools from ``None`` (``default``), N booleans or vehicle indices."""
        if agents is None:
            return default.astype(bool)
        items = list(agents) if isinstance(agents, (set, frozenset, list, tuple)) else None
        allowed = (f"shielded_agents must be None, {self.N} booleans or vehicle indices in "
                   f"[0, {self.N})")
        if items is not None and len({isinstance(x, (bool, np.bool_)) for x in items}) > 1:
            raise TypeError(f"{allowed}, not a mix of both: got {agents!r}")
        arr = np.asarray(items if items is not None else agents)
        if arr.dtype == bool:
            if arr.shape != (self.N,):
                raise ValueError(f"{allowed}, got {arr.size} booleans")
            return arr.copy()
        if arr.size and (arr.dtype.kind not in "iu" or arr.ndim != 1):
            raise TypeError(f"{allowed}, got {agents!r}")
        if arr.size and (arr.min() < 0 or arr.max() >= self.N):
            raise ValueError(f"{allowed}, got {arr.tolist()}")
        mask = np.zeros(self.N, dtype=bool)
        mask[arr.astype(np.intp)] = True
        return mask

    def set_filter(self, shield) -> None:
        """Replace the world's safety filter (a spec of :func:`safety.base.make_filter`); the
        shielded vehicles stay. Checked like the constructor's (``k·control_dt <= 1``)."""
        self.filter = make_filter(shield)
        self.check_shield_period(self.shielded)

    def fused(self) -> bool:
        """Whether :meth:`step` runs the compiled kernel: numba in use, the filter one of
        :data:`COMPILED_FILTERS` (exact class) and no stage of :data:`FUSED_METHODS`
        overridden (by a subclass, or on the instance; checked when the filter is set).
        Otherwise the numpy path runs, so a user's filter, reward or sensing change is never
        bypassed."""
        if not _accel.enabled():
            return False
        f = self.filter
        ft = type(f)
        d = self.__dict__
        # Cached until the filter, its method or attributes, the instance's attributes (an
        # instance patch adds one) or any World class attribute (_StageWatch) change.
        key = (f, _METHOD_GETTERS.get(ft, _FILTER_GETTER)(ft), len(f.__dict__), len(d),
               _StageWatch.version)
        cached = d["_fused_cache"]
        if cached[0] == key:
            return cached[1]
        ok = (ft in COMPILED_FILTERS
              and all(getattr(ft, m) is fn and m not in f.__dict__
                      for m, fn in _BUILTIN_FILTER_FN[ft].items())
              and self._stages_ok(FUSED_METHODS))
        d["_fused_cache"] = (key, ok)
        return ok

    def observe_fused(self) -> bool:
        """Whether :class:`~unicycle_env.observations.ObservationLayout` may build the
        observations compiled: numba in use and none of :data:`OBSERVE_STAGES` replaced."""
        if not _accel.enabled():
            return False
        d = self.__dict__
        key = (len(d), _StageWatch.version)
        cached = d["_observe_cache"]
        if cached[0] == key:
            return cached[1]
        ok = self._stages_ok(OBSERVE_STAGES)
        d["_observe_cache"] = (key, ok)
        return ok

    def _stages_ok(self, stages) -> bool:
        """None of ``stages`` replaced on the instance, its class or ``World`` itself."""
        if not _FUSED_SET.isdisjoint(vars(self)):
            return False
        key = (type(self), stages, _StageWatch.version)
        ok = _CLASS_OK.get(key)
        if ok is None:
            if len(_CLASS_OK) > 256:
                _CLASS_OK.clear()
            ok = _CLASS_OK[key] = all(getattr(key[0], m) is _ORIGINAL[m] for m in stages)
        return ok

    def __setattr__(self, name, value):
        if name == "cooperating":  # read-only (N,) bools; whether any is set, for the step
            value = np.array(value, dtype=bool)
            if value.shape != (self.N,):
                raise ValueError(f"cooperating must be {self.N} booleans, got shape "
                                 f"{value.shape}")
            value.flags.writeable = False
            self.__dict__["_any_cooperating"] = bool(value.any())
        if name in PACKED and "_step_consts" in self.__dict__:  # rebuild the packed tables
            self.__dict__.pop("_step_consts", None)
            self.__dict__.pop("_step_consts_tuple", None)
            self.__dict__.pop("_step_filter", None)
        object.__setattr__(self, name, value)

    def check_shield_period(self, on) -> None:
        """``ValueError`` when a vehicle switched on in ``on`` (``(N,)`` or ``(B, N)``) cannot
        shield at this control period (``k·control_dt > 1``, :func:`safety.design.
        check_control_period`); a ``UserWarning`` (once) when shields are on under an unsafe
        composition rule with several entities (:data:`safety.avoidance.UNSAFE_RULES`)."""
        on = np.asarray(on, dtype=bool)
        flags = on.any(axis=0) if on.ndim == 2 else on
        if (self.rule in UNSAFE_RULES and self.E - 1 >= 2 and flags.any() and not self._warned
                and isinstance(self.filter, AvoidanceFilter)):
            self._warned = True
            warnings.warn(
                f"rule={self.rule!r} is unsafe when a vehicle senses several entities (their "
                "gradients cancel; measured on crossing N = 8: 96.6 % of episodes inside the "
                "avoidance region, see safety.avoidance.RULES); use 'most_urgent'",
                UserWarning, stacklevel=3)
        if self._all_periods_ok:
            return
        check_control_period(self.params, self.dt, flags,
                             names=[f"vehicle {i} ({self.template.name})" for i in range(self.N)])

    # --- state ---------------------------------------------------------------------------
    def _allocate(self) -> None:
        B, N, M, P, E = self.B, self.N, self.M, self.P, self.E
        self.state = np.zeros((B, N, 5))
        self.t = np.zeros(B)
        # Lissajous parameters of references and movers, ``(B, ·, 4, 2)`` (see ``ref``).
        self._ref = np.zeros((B, N, 4, 2))
        self._mover = np.zeros((B, P, 4, 2))
        self.obstacles = np.zeros((B, M, 2))
        self.hist = np.zeros((B, self.H, E, 2))
        self.ptr = 0
        self.est = np.zeros((B, N, E, 2))
        self.has_est = np.zeros((B, N, E), dtype=bool)
        self.drops = np.zeros((B, N, E), dtype=np.int64)
        self.sensed = np.zeros((B, N, E), dtype=bool)

    @property
    def ref(self) -> dict[str, np.ndarray]:
        """The references' Lissajous parameters ``center, amp, freq, phase``, each
        ``(B, N, 2)``: views into one array (built on access, so copies of a world keep them
        linked)."""
        return {k: self._ref[:, :, j] for j, k in enumerate(_LISSAJOUS_KEYS)}

    @property
    def mover(self) -> dict[str, np.ndarray]:
        """The movers' Lissajous parameters, each ``(B, P, 2)`` (views, as :attr:`ref`)."""
        return {k: self._mover[:, :, j] for j, k in enumerate(_LISSAJOUS_KEYS)}

    def _check_rng(self, rng):
        """``rng`` as given: one ``numpy.random.Generator`` for all worlds, or a list/tuple of
        :attr:`B` generators, one per world (world b then draws from ``rng[b]`` alone, so it
        equals a B = 1 world stepped with that generator); ``TypeError`` otherwise."""
        if isinstance(rng, np.random.Generator):
            return rng
        if (isinstance(rng, (list, tuple)) and len(rng) == self.B
                and all(isinstance(g, np.random.Generator) for g in rng)):
            return rng
        raise TypeError(f"rng must be a numpy.random.Generator (numpy.random.default_rng("
                        f"seed)) or a list of n_worlds = {self.B} of them, got {rng!r} "
                        f"({type(rng).__name__})")

    def _step_draws(self, rng, idx) -> tuple[np.ndarray, ...]:
        """The draws (:meth:`_draws`) of one sensing update of worlds ``idx``: from the one
        generator, or world by world from each world's own generator."""
        if isinstance(rng, np.random.Generator):
            return self._draws(rng, len(idx))
        parts = [self._draws(rng[b], 1) for b in idx]
        return tuple(np.concatenate([p[j] for p in parts]) if parts[0][j].size else parts[0][j]
                     for j in range(4))

    def reset(self, rng, worlds=None) -> None:
        """Sample new episodes for ``worlds`` (indices; default all) from ``rng`` (one
        generator, or one per world: see :meth:`_check_rng`).

        Raises:
            TypeError: ``rng`` is not a ``numpy.random.Generator`` (or a list of B of them), or
                ``worlds`` is not None or integer indices. ValueError: an index outside
                ``[0, n_worlds)``.
        """
        rng = self._check_rng(rng)
        idx = np.arange(self.B) if worlds is None else np.atleast_1d(np.asarray(worlds))
        if idx.size and (idx.dtype.kind not in "iu" or idx.ndim != 1):
            raise TypeError(f"worlds must be None or 1-D integer indices in [0, {self.B}), got "
                            f"dtype {idx.dtype} and shape {idx.shape}")
        idx = idx.astype(np.intp)
        if idx.size and (idx.min() < 0 or idx.max() >= self.B):
            raise ValueError(f"worlds must be indices in [0, {self.B}), got {idx.tolist()}")
        for b in idx:
            ep = self.family.sample(rng if isinstance(rng, np.random.Generator) else rng[b])
            self._check_structure(ep)
            self.state[b] = np.array([a.initial_state for a in ep.agents], dtype=float)
            ref = self.ref
            for key, val in _as_lissajous([a.reference for a in ep.agents]).items():
                ref[key][b] = val
            if self.M:
                self.obstacles[b] = np.array([o.center for o in ep.obstacles], dtype=float)
            if self.P:
                mover = self.mover
                for key, val in _as_lissajous([m.path for m in ep.movers]).items():
                    mover[key][b] = val
        self.t[idx] = 0.0
        for name, arr in (("initial state", self.state), ("reference", self._ref),
                          ("obstacle centre", self.obstacles), ("mover path", self._mover)):
            if not np.isfinite(arr[idx]).all():  # never a NaN that a minimum reads as "far"
                raise ValueError(f"scenario {self.template.name!r} sampled a non-finite {name}: "
                                 "every position, reference and path parameter must be finite")
        pos = self.entity_positions()[idx]
        self.hist[idx] = pos[:, None]
        self.has_est[idx] = False
        self.drops[idx] = 0
        self._sense(rng, idx)

    def _check_structure(self, ep: Scenario) -> None:
        tpl = self.template
        same = (len(ep.agents) == self.N and len(ep.obstacles) == self.M
                and len(ep.movers) == self.P
                and all(a.params.as_dict() == b.params.as_dict() and a.sensing == b.sensing
                        and a.R == b.R
                        for a, b in zip(ep.agents, tpl.agents, strict=True)))
        if not same:
            raise ValueError(f"scenario {tpl.name!r} sampled an episode of another structure "
                             "(counts, vehicles or sensing changed)")

    # --- geometry ------------------------------------------------------------------------
    def front_points(self) -> np.ndarray:
        """``(B, N, 2)`` front points z_i (4) [m]."""
        return dyn.front_point(self.state, self.L)

    def front_velocities(self) -> np.ndarray:
        """``(B, N, 2)`` front-point velocities ż_i [m/s]."""
        return dyn.front_velocity(self.state, self.L)

    def entity_positions(self) -> np.ndarray:
        """``(B, E, 2)`` true centres of vehicles, obstacles and movers [m]."""
        parts = [self.state[..., :2], self.obstacles]
        if self.P:
            parts.append(lissajous(self.t[:, None], **self.mover)[0])
        return np.concatenate(parts, axis=1)

    def references(self):
        """``(z_d, zd_d, zdd_d)``, each ``(B, N, 2)``, at the current time."""
        return lissajous(self.t[:, None], **self.ref)

    def true_offsets(self, z=None, pos=None) -> np.ndarray:
        """``(B, N, E, 2)`` vectors ``z_i − z_e^c`` from each entity's true centre [m]
        (``z``, ``pos``: the front points and entity positions, when already at hand)."""
        z = self.front_points() if z is None else z
        pos = self.entity_positions() if pos is None else pos
        return z[:, :, None, :] - pos[:, None, :, :]

    # --- sensing -------------------------------------------------------------------------
    def _delayed_positions(self, idx) -> np.ndarray:
        """``(b, N, E, 2)`` entity centres at ``t − T_i`` by linear interpolation (24)."""
        lo = (self.ptr - self._lag_lo) % self.H
        hi = (self.ptr - self._lag_lo - 1) % self.H
        f = self._lag_frac[None, :, None, None]
        rows = np.asarray(idx)[:, None]
        return (1.0 - f) * self.hist[rows, lo[None, :]] + f * self.hist[rows, hi[None, :]]

    def _draws(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
        """The random numbers of one sensing update of ``n`` worlds, in a fixed order: disc
        radii and angles, Gaussian pairs, dropout draws (empty when the source is off)."""
        shape = (n, self.N, self.E)
        src = self._sources
        if src[0]:  # the angles: rng.uniform(-pi, pi, shape) bit for bit, in the same call
            raw = rng.random((2,) + shape)
            u, ang = raw[0], -np.pi + (2.0 * np.pi) * raw[1]
        else:
            u, ang = _NONE3, _NONE3
        gauss = rng.standard_normal(shape + (2,)) if src[1] else _NONE4
        drop = rng.random(shape) if src[2] else _NONE3
        return u, ang, gauss, drop

    def _sense(self, rng: np.random.Generator, idx, z=None, pos=None, draws=None) -> None:
        """Measure the entities of worlds ``idx`` (module docstring, "Sensing"): ``z`` the
        front points ``(B, N, 2)`` when at hand, ``draws`` those of :meth:`_draws`; ``pos`` (the
        present centres) is not needed, the gate and the measurement read the history."""
        from .sensing import clip_norm_terms, disc_noise_terms, quantize_terms

        u, ang, gauss, drop = self._step_draws(rng, idx) if draws is None else draws
        z = self.front_points() if z is None else z
        meas = self._delayed_positions(idx)
        # The gate: the delayed noise-free centre z_e^c(t − T_i) within R_i of z_i(t), the
        # position the measurement reports (module docstring, "Sensing").
        dist = np.linalg.norm(z[idx][:, :, None, :] - meas, axis=-1)
        sensed = (dist <= self.R[None, :, None]) & self.not_self[None]
        if u.size:
            nx, ny = disc_noise_terms(self.noise_radius[None, :, None], u, ang)
            meas = meas + np.stack([nx, ny], axis=-1)
        if gauss.size:
            std = self.noise_std[None, :, None]
            gx, gy = clip_norm_terms(gauss[..., 0] * std, gauss[..., 1] * std,
                                     self.noise_clip[None, :, None] * std)
            meas = meas + np.stack([gx, gy], axis=-1)
        meas = quantize_terms(meas, self.quant[None, :, None, None])
        fresh = np.ones(meas.shape[:-1], dtype=bool)
        if drop.size:
            lost = drop < self.dropout[None, :, None]
            forced = self.drops[idx] >= self.max_drops[None, :, None]
            fresh = ~lost | forced | ~self.has_est[idx]
        # Only entities in range are measured; out of range a track is dropped, so the first
        # sample after entering range is always received.
        self.est[idx] = np.where((fresh & sensed)[..., None], meas, self.est[idx])
        self.drops[idx] = np.where(sensed & ~fresh, self.drops[idx] + 1, 0)
        self.has_est[idx] = sensed
        self.sensed[idx] = sensed

    def estimated_offsets(self) -> np.ndarray:
        """``(B, N, E, 2)`` vectors ``z_i − ẑ_e`` from each estimate (what the shield uses)."""
        return self.front_points()[:, :, None, :] - self.est

    def nearest_estimates(self) -> np.ndarray:
        """``(B, N)`` nearest estimated distance ‖z_i − ẑ_e‖ over sensed entities [m] (inf when
        nothing is sensed)."""
        rel = np.linalg.norm(self.estimated_offsets(), axis=-1)
        return np.where(self.sensed, rel, np.inf).min(axis=-1)

    def error_bounds(self, speeds) -> np.ndarray:
        """``(N, E)`` sensing error bounds Δ [m] given per-entity centroid speed bounds [m/s]."""
        speeds = np.asarray(speeds, dtype=float)
        return np.array([[s.error_bound(float(v)) for v in speeds] for s in self.sensing])

    # --- control -------------------------------------------------------------------------
    def tracking_inputs(self) -> np.ndarray:
        """``(B, N, 2)`` nominal inputs of the analytic law (10) with g = (23) [m/s^2]."""
        z_d, zd_d, zdd_d = self.references()
        return tracking_law(self.front_points(), z_d, zd_d, zdd_d, self.k, self.G,
                            kappa=self.kappa)

    def tracking_actions(self) -> np.ndarray:
        """``(B, N, 2)`` acceleration actions of the analytic law (10) (see
        :func:`unicycle_env.actions.acceleration_action`)."""
        return acceleration_action(self.tracking_inputs(), self.mu_bar)

    def filter_inputs(self, u_nominal: np.ndarray, on: np.ndarray) -> FilterInputs:
        """The :class:`~safety.base.FilterInputs` of the current state for nominal inputs
        ``u_nominal`` ``(B, N, 2)`` (within the disc) and switches ``on`` ``(B, N)``: read-only
        copies, so a filter cannot change the world through them (not even by setting the
        flag back)."""

        def ro(a):
            v = np.array(a, copy=True)
            v.flags.writeable = False
            return v

        ones = np.ones(self.N)
        return FilterInputs(
            u_nominal=ro(np.asarray(u_nominal, dtype=float)), z=ro(self.front_points()),
            z_dot=ro(self.front_velocities()), estimates=ro(self.est), sensed=ro(self.sensed),
            on=ro(np.asarray(on, dtype=bool)),
            shielding=ro(np.asarray(on, dtype=bool) | self.cooperating), kinds=ro(self.kind),
            cooperative=ro(self.cooperative), radii=ro(0.5 * self.diam),
            speed_bounds=ro(self.speed_bounds), mu_bar=ro(np.asarray(self.mu_bar, float) * ones),
            k=ro(np.asarray(self.k, float) * ones), L=ro(np.asarray(self.L, float) * ones),
            r=ro(self.gain_r), R=ro(self.gain_R), h=ro(self.gain_h), K_a=ro(self.gain_K),
            Delta=ro(self.Delta), Delta_hold=ro(self.Delta_hold), rule=self.rule, dt=self.dt,
            t=ro(self.t))

    def shield_inputs(self, u_nominal: np.ndarray, on: np.ndarray):
        """The world's safety filter on ``u_nominal`` ``(B, N, 2)`` (within ‖u‖ <= mu_bar) for
        the vehicles switched on in ``on`` ``(B, N)``.

        Returns ``(u, active, diagnostics)``: the filtered input bounded to ‖u‖ <= mu_bar,
        ``(B, N)`` flags of the vehicles whose filter acted, and the filter's named ``(B, N)``
        diagnostics. Where ``active`` is False the input is ``u_nominal`` bit for bit. The
        paper's law runs compiled when :meth:`fused` allows it; every other filter runs as
        written.

        Raises:
            ValueError: the filter returned something else than ``u`` or ``(u, dict)``, a u
                of a wrong shape, complex or non-finite, ``active`` not booleans of shape
                ``(B, N)``, or diagnostics other than its declared ones, of a wrong shape or
                non-finite.
        """
        on = np.broadcast_to(np.asarray(on, dtype=bool), (self.B, self.N))
        f = self.filter
        if type(f) is AvoidanceFilter and self.fused():
            mask = self.sensed & on[..., None]
            u, active, values = _accel.shield_inputs(
                u_nominal, self.estimated_offsets(), mask, self.gain_r, self.gain_R,
                self.gain_h, self.mu_bar, self.gain_K, self.rule)
            return u, active, {"V": values.max(axis=-1) if self.E else np.zeros(active.shape)}
        u_nominal = np.array(u_nominal, dtype=float)  # the world's own copy
        res = f.filter(self.filter_inputs(u_nominal, on))
        who = f"safety filter {f.name!r} ({type(f).__name__})"
        shape = (self.B, self.N)
        if isinstance(res, tuple):
            if len(res) != 2 or not isinstance(res[1], Mapping):
                raise ValueError(f"{who} must return u or (u, dict of diagnostics), got a "
                                 f"tuple of {len(res)}" + ("" if len(res) != 2 else
                                                           f" with a {type(res[1]).__name__}"))
            u, diag = res
        else:
            u, diag = res, {}
        u = np.asarray(u)
        real = u.dtype.kind in "fiu"
        if real:
            with np.errstate(over="ignore"):
                u = u.astype(float)  # float64; a long double beyond its range is then inf
        if not real or u.shape != shape + (2,) or not np.isfinite(u).all():
            raise ValueError(f"{who} must return finite real inputs of shape {shape + (2,)}, "
                             f"got dtype {u.dtype} and shape {u.shape}"
                             + ("" if u.shape != shape + (2,) or not real
                                else " with non-finite entries (as float64)"))
        big = np.abs(u).max(axis=-1, keepdims=True)
        huge = big > 1e150
        u = np.where(huge, u * (1e150 / np.where(huge, big, 1.0)), u)  # a finite norm
        diag = dict(diag)
        active = diag.pop("active", None)
        if set(diag) != set(f.diagnostics):
            missing, extra = set(f.diagnostics) - set(diag), set(diag) - set(f.diagnostics)
            raise ValueError(f"{who} must return exactly its declared diagnostics "
                             f"{tuple(f.diagnostics)} (and optionally 'active'); missing "
                             f"{sorted(missing)}, undeclared {sorted(extra)}")
        u = clip_to_disc(u, self.mu_bar)
        if active is None:
            active = np.any(u != u_nominal, axis=-1)
        active = np.asarray(active)
        if active.dtype != bool or active.shape != shape:
            raise ValueError(f"{who}: 'active' must be booleans of shape {shape}, got dtype "
                             f"{active.dtype} and shape {active.shape}")
        active = active & on
        for name, val in diag.items():
            val = np.asarray(val)
            ok = val.dtype.kind in "biuf"
            if ok:
                with np.errstate(over="ignore"):
                    val = val.astype(float)
            if not ok or val.shape != shape or not np.isfinite(val).all():
                raise ValueError(f"{who}: diagnostic {name!r} must be finite real numbers of "
                                 f"shape {shape}, got dtype {val.dtype} and shape {val.shape}")
            diag[name] = val
        return np.where(active[..., None], u, u_nominal), active, diag

    def nominal_inputs(self, action: np.ndarray, torque=None):
        """The linearised inputs u^o ``(B, N, 2)`` [m/s^2] that actions in ``[-1, 1]`` ask for.

        Acceleration actions map radially onto ‖u‖ <= mu_bar; torque actions (``torque`` True)
        ``a·M`` go through the exact inverses of (2) and (5). Also returns the torques
        ``(B, N, 2)`` [N m] of torque actions (zeros elsewhere).
        """
        u_nom = self.mu_bar[..., None] * square_to_disc(action)
        torques = np.zeros_like(u_nom)
        tq = None if torque is None else np.asarray(torque, dtype=bool)[:, None]
        if tq is not None and tq.any():
            torques = np.where(tq, action * np.asarray(self.params.M)[..., None], 0.0)
            f_nom, tau_nom = dyn.force_torque(self.state, torques, self.params)
            u_nom = np.where(tq, dyn.linearised_input(self.state, f_nom, tau_nom, self.L), u_nom)
        return u_nom, torques

    def shield_actions(self, action: np.ndarray, on, torque=None) -> tuple[np.ndarray, dict]:
        """The world's safety filter on actions: the one implementation behind the world and the
        wrappers.

        Args:
            action: ``(B, N, 2)`` in ``[-1, 1]``.
            on: ``(N,)`` or ``(B, N)`` switches of the vehicles that shield.
            torque: ``(N,)`` True where actions are wheel torques (default: accelerations).

        The nominal input u^o (:meth:`nominal_inputs`) is bounded to ‖u^o‖ <= mu_bar, filtered
        from the estimates only (:meth:`shield_inputs`) and mapped back to an action.
        Where the filter does not act (off, or, for the paper's law, nothing sensed within R;
        and for torque actions a request within ‖u^o‖ <= mu_bar) the action is returned bit for
        bit. A torque action beyond the admissible set is bounded even when the filter does not
        act (``active``): the theorems need Lemma 2.1's speed bounds, which raw torques break. A
        mapped-back torque action lies in ``[-1, 1]`` whenever the state obeys Lemma 2.1
        (Theorem 5.1); otherwise the env's clipping saturates it.

        Returns:
            ``(action, diagnostics)`` with ``u_nominal``, ``u``, ``active`` ``(B, N)``, the
            filter's named per-vehicle ``diagnostics``, ``nearest`` (the nearest estimated
            distance [m]) and ``requested_torques`` ``(B, N, 2)`` [N m]: the wheel torques the
            shield asks for where it acts on a torque action (NaN elsewhere; ``None`` without
            torque actions). A request beyond ±M is saturated by the env; the world reports it
            (``saturated``).
        """
        on = np.broadcast_to(np.asarray(on, dtype=bool), (self.B, self.N))
        u_nom, _ = self.nominal_inputs(action, torque)
        u_in = clip_to_disc(u_nom, self.mu_bar)
        u, active, filt = self.shield_inputs(u_in, on)
        if torque is not None and np.any(torque):
            # A torque action asking for more than the admissible ‖u°‖ <= mu_bar is bounded
            # even with nothing in range: the guarantee rests on Lemma 2.1, which raw torques
            # break ((1) has no friction; the adversary found it).
            n = np.linalg.norm(u_nom, axis=-1)
            over = on & np.asarray(torque, dtype=bool)[None] & (
                disc_scale(n, self.mu_bar) < 1.0)
            active = active | over
        mapped = disc_to_square(u / self.mu_bar[..., None])
        requested = None
        if torque is not None and np.any(torque):
            force, tau = dyn.linearising_input(self.state, u, self.L)
            torques = dyn.wheel_torques(self.state, force, tau, self.params)
            tq = np.asarray(torque, dtype=bool)[:, None]
            mapped = np.where(tq, torques / np.asarray(self.params.M)[..., None], mapped)
            requested = np.where(active[..., None] & tq, torques, np.nan)
        out = np.where(active[..., None], mapped, action)
        return out, {"u_nominal": u_nom, "u": np.where(active[..., None], u, u_nom),
                     "active": active, "diagnostics": filt, "nearest": self.nearest_estimates(),
                     "requested_torques": requested}

    def step_flags(self, *, torque=None, shielded=None, background=None) -> StepFlags:
        """The switches of :meth:`step` checked once, for steps that reuse them
        (:meth:`step_columns`); ``TypeError``/``ValueError`` as :meth:`step` raises them.

        Made for the world's current filter: with :class:`~safety.base.NoFilter` nobody
        shields, and a vehicle switched on at a control period it cannot shield at raises here.
        :meth:`step_columns` remakes them when the filter has changed since."""
        given = (torque, shielded, background)
        on = self._default_on() if shielded is None else shielded
        if np.shape(on) not in ((self.N,), (self.B, self.N)):
            raise ValueError(f"shielded must have shape {(self.N,)} or {(self.B, self.N)}, got "
                             f"{np.shape(on)}")
        for name, flags in (("shielded", on), ("torque", torque), ("background", background)):
            if flags is not None and np.asarray(flags).dtype != bool:
                raise TypeError(f"{name} must be booleans (numpy bool array), got dtype "
                                f"{np.asarray(flags).dtype}")
            if name != "shielded" and flags is not None and np.shape(flags) != (self.N,):
                raise ValueError(f"{name} must have shape {(self.N,)}, got {np.shape(flags)}")
        f = self.filter
        if is_no_filter(f):
            on = np.zeros(self.N, dtype=bool)
        elif not self._all_periods_ok:
            self.check_shield_period(on)
        on = np.array(on, dtype=bool)  # a copy: later changes of the caller's array stay out
        if background is not None and np.any(background):  # they act in accelerations
            bg = np.array(background, dtype=bool)
            torque = None if torque is None else np.asarray(torque, dtype=bool) & ~bg
        else:
            bg = None
        torque = None if torque is None else np.array(torque, dtype=bool)
        none = self._no_flags
        for a in (on, bg, torque):
            if a is not None:
                a.flags.writeable = False
        return StepFlags(on=on, torque=torque, background=bg, filter=f,
                         kernel_on=np.ascontiguousarray(on.reshape(1, self.N) if on.ndim == 1
                                                        else on),
                         kernel_torque=none if torque is None else torque,
                         kernel_background=none if bg is None else bg,
                         any_on=bool(on.any()),
                         given=given)

    def columns_ok(self) -> bool:
        """Whether :meth:`step_columns` may stand for :meth:`step`: the compiled step runs
        (:meth:`fused`) and ``step`` itself is this module's (not replaced on a subclass, the
        instance or ``World``)."""
        return (self.fused() and "step" not in self.__dict__
                and type(self).step is _ORIGINAL_STEP)

    def step_columns(self, action: np.ndarray, rng: np.random.Generator, flags: StepFlags,
                     layout=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """:meth:`step` through the compiled kernel, for callers that checked the action and
        made the switches once (:meth:`step_flags`); None when :meth:`columns_ok` is False (the
        caller then calls :meth:`step`, the specification).

        ``action``: ``(B, N, 2)`` float64, C-contiguous (``ValueError`` otherwise), finite
        (checked by the caller: a non-finite action ends in the state check's
        ``FloatingPointError``), clipped to ``[-1, 1]`` here.

        Returns the kernel's fresh arrays ``(out_f, out_b)``, whose named columns
        (:data:`~unicycle_env._accel.FLOAT_COLUMNS`, :data:`~unicycle_env._accel.BOOL_COLUMNS`)
        hold what :meth:`step` returns (:func:`~unicycle_env._accel.unpack` names them; the
        envs read their infos from the rows without building the dict), and the observations
        of ``layout`` (an :class:`~unicycle_env.observations.ObservationLayout`) when it is
        this world's and its build is compiled
        (:meth:`~unicycle_env.observations.ObservationLayout.compiled`; built in the same
        compiled call), else None (the caller builds them)."""
        if not self.columns_ok():
            return None
        if (type(action) is not np.ndarray or action.shape != (self.B, self.N, 2)
                or action.dtype != np.float64 or not action.flags.c_contiguous):
            raise ValueError(f"action must be a C-contiguous float64 array of shape "
                             f"{(self.B, self.N, 2)}, got {type(action).__name__} "
                             f"{getattr(action, 'dtype', '')} {np.shape(action)}")
        if layout is not None and not (layout.world is self and layout.compiled()):
            layout = None
        return self._step_columns(action, rng, flags, layout)

    def _step_columns(self, action, rng, flags, layout=None):
        """:meth:`step_columns` after its checks."""
        if flags.filter is not self.filter:  # set_filter since: the switches depend on it
            t, s, b = flags.given
            flags = self.step_flags(torque=t, shielded=s, background=b)
        draws = (self._draws(rng, self.B) if isinstance(rng, np.random.Generator)
                 else self._step_draws(self._check_rng(rng), range(self.B)))
        out_f, out_b, bad, obs = _accel.world_step(self, action, draws, flags, layout)
        if bad:  # the kernel counted the non-finite states (a replaced check: the numpy path)
            self._check_state()
        return out_f, out_b, obs

    def step(self, action: np.ndarray, rng: np.random.Generator, *, torque=None,
             shielded=None, background=None) -> dict[str, np.ndarray]:
        """Advance every world by one control period.

        Args:
            action: ``(B, N, 2)``, validated by the caller; clipped here to ``[-1, 1]``.
            rng: the env's generator (sensing noise and dropouts), or one per world.
            torque: ``(N,)`` bools, True where the action is ``"wheel_torque"`` (``a·M``), else
                ``"acceleration"`` (see :mod:`.actions`); default all acceleration.
            shielded: ``(N,)`` or ``(B, N)`` switches of the world's filter; default
                :attr:`shielded`. Filtering is :meth:`shield_actions`, the same function the
                wrappers of ``safety.shield`` call.
            background: ``(N,)`` bools, True for vehicles whose action is replaced by the
                analytic law's (:meth:`tracking_actions`) — the envs' non-learning vehicles.

        Returns:
            Per-vehicle arrays of the step: the measurements of :meth:`_diagnostics`, and
            ``u_nominal``, ``u``, ``shield_active``, ``saturated`` (True whenever a requested
            torque exceeded ±M, the shield's request on a torque action included),
            ``torques`` (applied, within ±M), ``requested_torques`` (before saturation: what
            the action, or the shield where it acts, asked for), ``shield_diagnostics`` (the
            filter's named ``(B, N)`` diagnostics, such as ``V``).

        The compiled kernel runs when :meth:`fused` says so; otherwise the numpy stages, which
        are the specification (both agree to 1e-12 on the tested rollouts).

        Raises:
            ValueError: a wrong shape, a non-finite action, or a shield switched on for a
                vehicle whose ``k·control_dt > 1``. FloatingPointError: a non-finite state.
        """
        if np.shape(action) != (self.B, self.N, 2):
            raise ValueError(f"action must have shape {(self.B, self.N, 2)} (worlds, vehicles, "
                             f"2), got {np.shape(action)}")
        flags = self.step_flags(torque=torque, shielded=shielded, background=background)
        rng = self._check_rng(rng)
        action = np.asarray(action)
        if action.dtype.kind not in "fiu":
            raise ValueError(f"action must be an array of real numbers, got dtype {action.dtype}")
        if not np.isfinite(action).all():
            b, i = np.argwhere(~np.isfinite(action).all(axis=-1))[0]
            raise ValueError(f"action must be finite: world {b}, vehicle {i} has "
                             f"{action[b, i].tolist()}")
        if self.fused():
            action = (action if action.dtype == np.float64 and action.flags.c_contiguous
                      else np.ascontiguousarray(action, dtype=np.float64))
            return _accel.unpack(self, *self._step_columns(action, rng, flags)[:2])
        on, torque, bg = flags.on, flags.torque, flags.background
        action = np.clip(action, -1.0, 1.0)
        if bg is not None:
            action = np.where(bg[:, None], self.tracking_actions(), action)
        if np.any(on):
            action, diag = self.shield_actions(action, on, torque)
            action = np.clip(action, -1.0, 1.0)
        else:
            diag, nearest = None, self.nearest_estimates()
        x = self.state
        u_nom, torques_nom = self.nominal_inputs(action, torque)
        force, tau = dyn.linearising_input(x, u_nom, self.L)
        torques = dyn.wheel_torques(x, force, tau, self.params)
        if torque is not None and np.any(torque):
            torques = np.where(np.asarray(torque, dtype=bool)[:, None], torques_nom, torques)
        requested = torques
        if diag is not None and diag["requested_torques"] is not None:
            # A shield request beyond ±M on a torque action: the clipped action hides it, the
            # report does not (saturated, requested_torques).
            asked = diag["requested_torques"]
            requested = np.where(np.isnan(asked), torques, asked)
        self.state, applied, _ = dyn.step_torque_hold(x, torques, self.params, self.dt,
                                                      self.substeps)
        # Saturated: a request beyond ±M (not the round trip of a request through the action).
        saturated = np.any(np.abs(requested) > np.asarray(self.params.M)[..., None], axis=-1)
        self._check_state()
        self.t = self.t + self.dt
        self.ptr = (self.ptr + 1) % self.H
        z, pos = self.front_points(), self.entity_positions()
        self.hist[:, self.ptr] = pos
        self._sense(rng, np.arange(self.B), z, pos, self._step_draws(rng, range(self.B)))
        out = self._diagnostics(z, pos)
        if diag is None:
            zero = np.zeros((self.B, self.N))
            diag = {"u_nominal": u_nom, "u": u_nom, "active": np.zeros((self.B, self.N), bool),
                    "diagnostics": {name: zero for name in self.filter.diagnostics},
                    "nearest": nearest}
        out.update(u_nominal=diag["u_nominal"], u=u_nom, shield_active=diag["active"],
                   saturated=saturated, torques=applied, requested_torques=requested,
                   shield_diagnostics=diag["diagnostics"],
                   nearest_estimate=diag["nearest"], action=action)
        return out

    def _check_state(self) -> None:
        """``FloatingPointError`` naming the world and vehicle when the state is not finite
        (never silently reported as safe)."""
        if not np.isfinite(self.state).all():
            b, i = np.argwhere(~np.isfinite(self.state).all(axis=-1))[0]
            raise FloatingPointError(f"the state of world {b}, vehicle {i} is not finite: "
                                     f"{self.state[b, i].tolist()}")

    # --- measurements --------------------------------------------------------------------
    def _diagnostics(self, z: np.ndarray, centres: np.ndarray) -> dict[str, np.ndarray]:
        """Per-vehicle measurements at the current state (true positions, for metrics only)."""
        off = self.true_offsets(z, centres)
        dist = np.where(self.not_self[None], np.linalg.norm(off, axis=-1), np.inf)
        z_d = self.references()[0]
        track = np.linalg.norm(z - z_d, axis=-1)
        cdist = np.linalg.norm(self.state[:, :, None, :2] - centres[:, None], axis=-1)
        touch = (cdist < 0.5 * (np.asarray(self.params.d)[:, None] + self.diam[None, :]))
        contact = np.any(touch & self.not_self[None], axis=-1)
        cost = np.any(dist < self.gain_r[None], axis=-1)
        out_of_arena = np.any(np.abs(z) > self.bounds["arena"], axis=-1)
        overspeed = ((np.abs(self.state[..., 3]) > self.v_limit)
                     | (np.abs(self.state[..., 4]) > self.omega_limit))
        return {"min_distance": dist.min(axis=-1),
                "margin": (dist - self.gain_r[None]).min(axis=-1),
                "tracking_error": track, "cost": cost, "contact": contact,
                "out_of_arena": out_of_arena, "overspeed": overspeed}

    def idle_output(self) -> dict[str, np.ndarray]:
        """What :meth:`step` returns, at the current state with no step taken (the envs' infos
        at reset): the measurements of :meth:`_diagnostics`, zero inputs, actions and torques,
        nothing active or saturated, the filter's diagnostics 0, the nearest estimates, and
        every reward term 0 (``reward_terms``)."""
        out = self._diagnostics(self.front_points(), self.entity_positions())
        zero = np.zeros((self.B, self.N))
        no = np.zeros((self.B, self.N), dtype=bool)
        out.update(u_nominal=np.zeros((self.B, self.N, 2)), u=np.zeros((self.B, self.N, 2)),
                   shield_active=no, saturated=no.copy(),
                   torques=np.zeros((self.B, self.N, 2)),
                   requested_torques=np.zeros((self.B, self.N, 2)),
                   shield_diagnostics={name: zero for name in self.filter.diagnostics},
                   nearest_estimate=self.nearest_estimates(),
                   action=np.zeros((self.B, self.N, 2)),
                   reward_terms={name: zero for name in REWARD_TERMS})
        return out

    def rewards(self, out: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The named reward terms ``(B, N)`` of a step's output (:func:`reward_terms`; the
        compiled step computes them in the same call and hands them over in ``out``)."""
        if "reward_terms" in out:
            return out["reward_terms"]
        w = self.weights
        u = out["u"]
        terms = reward_terms(out["tracking_error"], u[..., 0], u[..., 1], self.mu_bar,
                             out["cost"], out["contact"], w.tracking, w.effort, w.safety,
                             w.contact)
        return dict(zip(REWARD_TERMS, terms, strict=True))


_ORIGINAL = {m: World.__dict__[m] for m in FUSED_METHODS}
_ORIGINAL_STEP = World.__dict__["step"]
"""The stages as this module defines them: what :meth:`World.fused` compares against."""
