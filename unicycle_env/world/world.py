"""The batched world: B independent worlds × N vehicles, M static obstacles, P scripted movers.

Every environment of the package (single-agent, multi-agent, vector, TorchRL) and every command
steps a :class:`World`. All per-step work is array work over ``(B, N, ...)``; the physics is
:mod:`unicycle_env.dynamics`, law (10) :mod:`unicycle_env.tracking`, the shield a
:class:`unicycle_env.safety.SafetyFilter` — nothing here re-implements an equation.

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
the gate. Entities out of range are not measured and their track is dropped, so the first
sample after an entity enters range is always received. The random parts of the errors come
from the world's :class:`~unicycle_env.world.noise.SensingNoise` (by default counter-based:
a pure function of the world's key, drawn from the env's generator at the reset, the step, the
vehicle and the entity, so a pair's noise does not depend on the geometry, on the other pairs
or on the search). The
delay uses linear interpolation in a history buffer of past centres, so the delay error is
bounded by ``T_i ·`` (speed bound) exactly as in (24). The shield uses only these estimates.

Time. Control runs at ``1/control_dt`` (default 50 Hz); wheel torques are held over the control
period (zero-order hold) and (1) is integrated by RK4 with ``substeps`` steps (default 4);
states agree to 1e-6 between 1 and 8 substeps over 10 s (tested).

Neighbours. Each vehicle keeps its tracks in C *slots* (``neighbours``, ``est``, ``drops``,
``sensed``: ``(B, N, C)``), its sensed entities in increasing entity index, then empty slots
(−1). The search stage finds them on a uniform grid of the entity centres (cell lists: a cell
is the larger of the largest search radius and the side that keeps about two cells per
entity), ring by ring around each front point until every entity that can matter was seen,
so a step costs O(N + E) per world, not O(N·E); ``search="all-pairs"`` checks every pair
instead (the reference: the same sets, estimates and measurements bit for bit). C starts at
``min(E − 1, 16)`` and doubles when a vehicle senses more (the slot arrays are then
reallocated, the step searched again).

The step. One control period is the stages of :data:`~unicycle_env.world.consts.STAGES` —
command, filter, actuate, search, sense, observe — each with a numpy implementation
(:mod:`.stages`, the specification) and a compiled one (:mod:`.kernels`, numba) of the same
signature. The world's backend (``backend=``) is chosen when it is built, and its plan when its
filter or noise is set (:meth:`World.set_filter`, :meth:`World.set_noise`), never per step:
with a built-in filter (:meth:`unicycle_env.safety.base.SafetyFilter.compiled`) and the built-in
noise the compiled step is one call; a filter of one's own runs its Python ``filter`` between two
compiled calls, a noise of one's own its ``draws`` between two more (after the search, per
slot). What stays open is objects:
the filter, the noise, the reward weights, the scenario, the metrics. The World itself is
closed — it cannot be subclassed, and its attributes cannot be reassigned; its state arrays
(``state``, ``est``, …) may be edited in place.

Generators. :meth:`reset` and :meth:`step` take one ``numpy.random.Generator`` for all worlds
or one per world (then world b equals a B = 1 world given that generator; the vector env
uses this).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, NoReturn, TypeAlias

import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.safety.avoidance import RULES, UNSAFE_RULES
from unicycle_env.safety.avoidance_filter import AvoidanceFilter
from unicycle_env.safety.base import (
    FilterInputs,
    FilterOutput,
    SafetyFilter,
    ShieldSpec,
    freeze_compiled,
    is_no_filter,
    make_filter,
)
from unicycle_env.safety.design import (
    AvoidanceDesign,
    agent_designs,
    check_control_period,
    max_control_dt,
)

from .. import dynamics as dyn
from ..actions import acceleration_action
from ..params import VehicleParams
from ..scenarios import make_scenario
from ..scenarios.base import Scenario, ScenarioFamily
from ..sensing import SensingModel
from ..tracking import tracking_law
from ..trajectories import lissajous
from . import kernels, stages
from .columns import (
    B_ACTIVE,
    B_ARENA,
    B_CONTACT,
    B_COST,
    B_SPEED,
    B_TERM,
    F_DIAG,
    F_NEAR,
    F_UFILT,
    F_ZDOT,
    N_BOOL,
    N_FLOAT,
    StepOutput,
)
from .consts import (
    FILTER_IDS,
    RULE_IDS,
    S_ACTUATE,
    S_COMMAND,
    S_OBSERVE,
    S_SEARCH,
    S_SENSE,
    SEARCHES,
    StepConsts,
    pack_consts,
)
from .noise import (
    RandomNoise,
    SensingNoise,
    SensingView,
    check_draws,
    counter_draws,
    empty_draws,
)

__all__ = ["RewardWeights", "World", "charge_contact", "constrained_weights", "StepSwitches",
           "StepPlan", "STATIC", "MOVING", "MAX_SUBSTEPS",
           "MAX_WORLD_BYTES", "world_bytes", "SPEED_LIMIT_FACTOR", "BACKENDS", "SEARCHES",
           "INITIAL_SLOTS"]

INITIAL_SLOTS = 16
"""Neighbour slots per vehicle of a new world (fewer when it has fewer other entities): the
capacity doubles whenever a vehicle senses more (the world's module docstring)."""

STATIC, MOVING = 0, 1
Generators: TypeAlias = np.random.Generator | Sequence[np.random.Generator]
"""What :meth:`World.reset`, :meth:`World.step` and :meth:`World.sense` draw from: one
generator for all worlds, or one per world."""
_LISSAJOUS_KEYS = ("center", "amp", "freq", "phase")
BACKENDS = ("numpy", "compiled")
"""The step's backends: the numpy stages (the specification) and the compiled ones (numba)."""

SPEED_LIMIT_FACTOR = 2.0
"""Over-speed termination: |v| > 2 F/k or |ω| > 2 tau_max/k. Under the bounded law (‖u‖ <=
mu_bar, acceleration actions, or the shield acting) and ``k·control_dt <= 1`` Lemma 2.1 holds
exactly under the torque hold (:mod:`unicycle_env.safety.design`), so |v| <= F/k and the limit is
never reached. It is reached by raw wheel-torque actions — (1) has no friction, so held torques
accelerate without bound, shielded or not while nothing is sensed — and by control periods
beyond ``1/k`` (the worlds refuse a shield there; unshielded vehicles at ``k·dt > 1`` can
over-speed under law (10) too)."""


def charge_contact(out_b: np.ndarray) -> None:
    """The termination rule of a world with ``contact_ends=False`` (the constrained-RL
    configuration of the envs), on a step's bool columns ``(B, N, N_BOOL)`` in place: a contact
    sets the step's ``cost`` flag and does not end the episode (leaving the arena and
    over-speed still do)."""
    out_b[..., B_COST] |= out_b[..., B_CONTACT]
    out_b[..., B_TERM] = out_b[..., B_ARENA] | out_b[..., B_SPEED]


def constrained_weights(weights: RewardWeights | Mapping[str, float] | None,
                        ) -> RewardWeights:
    """The reward weights of the constrained-RL configuration (``constrained=True`` of the
    envs): ``weights`` (the defaults for None) with the ``safety`` and ``contact`` terms at 0,
    so the reward is tracking and effort alone and the safety cost is the separate ``cost``
    signal. ``ValueError`` if ``weights`` asks for either term: a dict that gives one of them
    a weight other than 0, or a :class:`RewardWeights` whose ``safety`` or ``contact`` is not 0
    (its defaults are 1 and 10: give ``safety=0, contact=0``, or a dict of the other terms)."""
    w = RewardWeights.coerce(weights)
    given = (dict(weights) if isinstance(weights, Mapping)
             else dataclasses.asdict(w) if isinstance(weights, RewardWeights) else {})
    charged = [k for k in ("safety", "contact") if given.get(k)]
    if charged:
        raise ValueError(f"reward_weights {charged} must be 0 or left out with "
                         "constrained=True: the cost is kept apart from the reward")
    return dataclasses.replace(w, safety=0.0, contact=0.0)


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
            if not (math.isfinite(v) and v >= 0):  # type: ignore[operator]  # (a Real: ordered)
                raise ValueError(f"RewardWeights.{f.name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, f.name, float(v))

    @classmethod
    def coerce(cls, value: RewardWeights | Mapping[str, float] | None) -> RewardWeights:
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


def _as_lissajous(refs: Sequence[object], what: str = "reference") -> dict[str, np.ndarray]:
    """Stack references (or mover paths) into Lissajous parameters ``(len(refs), 2)``;
    ValueError for a path the world's stages cannot run."""
    params = []
    for ref in refs:
        if not hasattr(ref, "lissajous"):
            raise ValueError(
                f"a World runs {what}s that are circles, figure-eights or set-points (one "
                f"Lissajous form, which its compiled stages evaluate), got "
                f"{type(ref).__name__}; a {type(ref).__name__} can be evaluated outside the "
                "world (it is a Trajectory), not stepped in it")
        params.append({k: np.broadcast_to(v, (2,)) for k, v in ref.lissajous().items()})
    return {k: np.stack([p[k] for p in params]) if params else np.zeros((0, 2))
            for k in ("center", "amp", "freq", "phase")}

MAX_SUBSTEPS = 1000
"""Largest ``substeps`` (RK4 steps per control period) a :class:`World` takes. States agree to
1e-6 between 1 and 8 substeps (module docstring); 1000 (a 20 µs step at 50 Hz) is far beyond
any use, and a larger count only makes a step slower (``substeps=10**9`` never returned)."""

MAX_WORLD_BYTES = 4 * 2**30
"""Largest estimated memory of a :class:`World`'s arrays (:func:`world_bytes`): 4 GiB, which a
request of many worlds, vehicles, obstacles or a long sensing delay over a short control
period can exceed: it is refused with the estimate instead of exhausting the machine's
memory."""


def _is_law(f: SafetyFilter) -> bool:
    """``f`` is the paper's law as the design certifies it: the built-in avoidance filter,
    unmodified (what its compiled stage stands for)."""
    return isinstance(f, AvoidanceFilter) and f.compiled() is not None


def world_bytes(n_worlds: int, n_vehicles: int, n_entities: int, history: float,
                slots: int | None = None) -> float:
    """Estimated peak memory [bytes] of a world: 8-byte floats
    ``B·(2·H·E + 10·N·C + 64·N + 8·E)`` for B worlds, N vehicles, E entities, H history
    steps and C neighbour slots (default :data:`INITIAL_SLOTS`): the delayed centres
    ``(B, H, E, 2)``, the slots (estimates, entities, dropout counts, the search's sets), the
    step's columns and the search grid. Linear in N and E: nothing is per pair."""
    C = INITIAL_SLOTS if slots is None else slots
    B, N, E, S = (float(min(n, 2**62)) for n in (n_worlds, n_vehicles, n_entities,
                                                  max(min(C, n_entities), 1)))
    return 8.0 * B * (2.0 * min(float(history), 1e30) * E + 10.0 * N * S + 64.0 * N + 8.0 * E)


class StepSwitches:
    """The switches of one kind of step, checked once and made only by
    :meth:`World.switches`: pass them to :meth:`World.step` (``switches=``) or
    :meth:`World.advance` to step with them. Immutable, their arrays read-only: the compiled
    stages read them as they were checked.

    Attributes: ``torque`` ``(N,)`` wheel-torque actions (not the scripted vehicles'); ``on``
    ``(1, N)`` or ``(B, N)`` the vehicles whose filter is on; ``background`` ``(N,)`` scripted
    vehicles (law (10)); ``any_on`` some filter is on; ``filter`` the world's filter they were
    made for; ``on_full`` ``(B, N)`` ``on`` (what a Python filter is given); ``world`` the World
    they were made for.
    """

    __slots__ = ("torque", "on", "background", "any_on", "filter", "on_full", "world")
    torque: np.ndarray
    on: np.ndarray
    background: np.ndarray
    any_on: bool
    filter: SafetyFilter
    on_full: np.ndarray
    world: World

    def __init__(self, *args: object, **kwargs: object) -> None:
        raise TypeError("StepSwitches are made by World.switches(...)")

    @classmethod
    def _checked(cls, **fields: Any) -> StepSwitches:
        """Switches of fields :meth:`World.switches` checked (its arrays made read-only)."""
        obj = object.__new__(cls)
        for name in cls.__slots__:
            value = fields[name]
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(obj, name, value)
        return obj

    def __setattr__(self, name: str, value: object) -> NoReturn:
        raise AttributeError("StepSwitches are immutable: make new ones with "
                             "world.switches(...)")

    def __reduce__(self) -> tuple:
        # A pickle (SuperSuit's and Gymnasium's process-based vector envs, deepcopy) rebuilds
        # them through _checked: the same fields, read-only again (pickle keeps the world and
        # the filter they share with the env one object each).
        return (_rebuild_switches, (tuple(getattr(self, name) for name in self.__slots__),))

    def __repr__(self) -> str:
        return (f"StepSwitches(torque={self.torque.tolist()}, on={self.on.tolist()}, "
                f"background={self.background.tolist()}, filter={self.filter!r})")


def _rebuild_switches(values: tuple) -> StepSwitches:
    """:class:`StepSwitches` from the values of its fields, in ``__slots__`` order (unpickling)."""
    return StepSwitches._checked(**dict(zip(StepSwitches.__slots__, values, strict=True)))


class StepPlan(NamedTuple):
    """How a :class:`World` steps (:attr:`World.plan`)."""

    backend: str   # "compiled" or "numpy"
    filter: str    # "compiled" (inside the step's call), "python" (its own filter() between
    #                two calls) or "none"
    noise: str     # "compiled" (the built-in counter-based draws, in the sense stage),
    #                "numpy" (the same on the numpy backend) or "python" (a noise hook, whose
    #                draws for the search's sets are made between two calls)
    calls: int     # calls of the stages per step (1: everything fused)


class _Plan(NamedTuple):
    """How the world steps, chosen when its filter or noise is set."""

    run: Callable[..., tuple[int, int, int]]  # stages.run or a compiled kernel (the same signature)
    hook: bool              # the filter runs as its Python filter() (else compiled, stage 1)
    fc: tuple               # the compiled filter's options (FILTER_IDS kind, γ, ε, robust,
    #                         safety distance or −1, (N, 2, 2) Δ and Δ_hold per kind)
    n_float: int            # float columns: N_FLOAT + the filter's diagnostics


_NO_OBS = np.zeros((0, 0, 0), dtype=np.float32)
_NO_DRAWS = tuple(empty_draws())
_COUNTER = tuple(counter_draws())


class World:
    """B worlds of one scenario family, stepped together.

    Args:
        scenario: a registered scenario name (with its default options), a
            :class:`~unicycle_env.scenarios.Scenario` or a generator with ``sample``.
        n_worlds: B (an int >= 1; the arrays must fit :data:`MAX_WORLD_BYTES`).
        control_dt: control period [s] (> 0).
        substeps: RK4 steps per control period (an int in ``[1, MAX_SUBSTEPS]``).
        shield: the safety filter (:func:`unicycle_env.safety.base.make_filter`): ``True``/
            ``"avoidance"`` (the paper's law (16), the default), ``False``/``"none"`` (no
            filter: nobody shields), another registered name or a
            :class:`unicycle_env.safety.SafetyFilter` instance.
        shielded_agents: which vehicles run the filter by default: ``None`` (the scenario's
            shielding vehicles), ``(N,)`` booleans, or vehicle indices.
        rule: composition rule for several sensed entities, see
            :data:`unicycle_env.safety.avoidance.RULES` (used by the paper's law; other filters may
            read it from ``inputs.rule``).
        reward_weights: :class:`RewardWeights`, a dict of some of its names (see
            :meth:`RewardWeights.coerce`) or None (the defaults).
        noise: the sensing noise (:class:`~unicycle_env.world.noise.SensingNoise`; default
            :class:`~unicycle_env.world.noise.RandomNoise`).
        backend: ``"numpy"``, ``"compiled"`` (numba) or None (compiled when numba is installed
            and ``UNICYCLE_BACKEND`` is not ``numpy``).
        allow_unsafe_period: lift the refusal of a filter at ``k·control_dt > 1``
            (:func:`unicycle_env.safety.design.check_control_period`), only to measure what that
            refusal prevents (``unicycle adversary``).
        search: the neighbour search, ``"grid"`` (O(N + E) per world and step, the default)
            or ``"all-pairs"`` (the reference; the same results bit for bit), see
            :data:`~unicycle_env.world.consts.SEARCHES`.
        contact_ends: True (the default): a contact ends the vehicle's episode (the
            ``terminated`` column). False (the envs' ``constrained=True``): a contact sets
            the step's ``cost`` flag instead and the episode goes on (:func:`charge_contact`),
            as safe-RL benchmarks charge contacts as cost.

    Wrong types raise ``TypeError``, wrong values ``ValueError``, each naming the argument.
    The structure (N, M, P, vehicle parameters, designs, sensing) is fixed at construction from
    ``scenario.sample(default_rng(0))``; every reset samples a new episode of the same shape.
    """

    # The attributes, fixed at construction (arrays read-only) unless the state below.
    backend: str
    allow_unsafe_period: bool
    family: ScenarioFamily
    B: int  # worlds
    N: int  # vehicles
    M: int  # static obstacles
    P: int  # scripted movers
    E: int  # entities, N + M + P
    H: int  # slots of the delay buffer
    dt: float  # control period [s]
    substeps: int
    rule: str
    weights: RewardWeights
    k: np.ndarray  # (N,) per vehicle: damping [1/s], input bound [m/s^2], offset [m], ...
    mu_bar: np.ndarray
    L: np.ndarray
    v_limit: np.ndarray
    omega_limit: np.ndarray
    G: np.ndarray
    kappa: np.ndarray
    R: np.ndarray
    shielded_agents: np.ndarray
    kind: np.ndarray  # (E,) per entity: STATIC or MOVING, cooperative, diameter [m], speed
    cooperative: np.ndarray
    diam: np.ndarray
    speed_bounds: np.ndarray
    gain_r: np.ndarray  # (N, 2) design tables per vehicle and entity kind (STATIC, MOVING)
    gain_R: np.ndarray
    gain_h: np.ndarray
    gain_K: np.ndarray
    Delta: np.ndarray
    Delta_hold: np.ndarray
    conflict: np.ndarray
    coop: np.ndarray
    assumed_speed: np.ndarray
    search: str
    sensing: tuple[SensingModel, ...]
    delay: np.ndarray  # (N,) the sensing models' parameters
    noise_radius: np.ndarray
    noise_std: np.ndarray
    noise_clip: np.ndarray
    quant: np.ndarray
    dropout: np.ndarray
    sample_steps: np.ndarray  # (N,) control periods between refreshes of an estimate
    max_drops: np.ndarray  # (N,) most consecutive lost samples (max_dropout_time)
    bounds: dict[str, float]
    consts: StepConsts
    # The state (edited in place; ``ptr`` is the delay buffer's present slot).
    state: np.ndarray
    t: np.ndarray
    obstacles: np.ndarray
    hist: np.ndarray
    tick: np.ndarray
    key: np.ndarray
    neighbours: np.ndarray
    est: np.ndarray
    drops: np.ndarray
    sensed: np.ndarray
    ptr: int
    _all_periods_ok: bool
    _warned: bool
    _sources: tuple[bool, bool, bool]
    _lag_lo: np.ndarray
    _certified: np.ndarray
    _lag_frac: np.ndarray
    _c: tuple
    _all: np.ndarray
    _no_oc: tuple
    _no_active: np.ndarray
    _idle: tuple[np.ndarray, np.ndarray]
    _noise_builtin: bool
    _plan: _Plan
    _filter_consts: dict[str, Any] | None
    _ref: np.ndarray
    _mover: np.ndarray
    _st: tuple
    _work: tuple[np.ndarray, ...]
    _lag_groups: int

    def __init_subclass__(cls, **kwargs: object) -> NoReturn:
        raise TypeError("World is closed: its extension points are objects — the safety filter "
                        "(shield=, set_filter), the sensing noise (noise=, set_noise), the "
                        "reward weights, the scenario, the metrics — not overridden methods")

    def __init__(self, scenario: str | ScenarioFamily, n_worlds: int = 1, *,
                 control_dt: float = 0.02, substeps: int = 4,
                 shield: ShieldSpec = "avoidance", shielded_agents: ArrayLike | None = None,
                 rule: str = "most_urgent",
                 reward_weights: RewardWeights | Mapping[str, float] | None = None,
                 noise: SensingNoise | None = None, backend: str | None = None,
                 allow_unsafe_period: bool = False, search: str = "grid",
                 contact_ends: bool = True) -> None:
        if not isinstance(contact_ends, (bool, np.bool_)):
            raise TypeError(f"contact_ends must be a bool, got {contact_ends!r}")
        self.contact_ends = bool(contact_ends)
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
        if search not in SEARCHES:
            raise ValueError(f"search must be one of {tuple(SEARCHES)}, got {search!r}")
        self.search = search
        if backend is None:
            backend = "compiled" if kernels.enabled() else "numpy"
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS} or None, got {backend!r}")
        if backend == "compiled" and not kernels.available():
            raise ValueError("backend='compiled' needs numba (pip install -c constraints.txt "
                             "-e '.[fast]'); use backend='numpy'")
        self.backend = backend
        self.allow_unsafe_period = bool(allow_unsafe_period)
        self.family = scenario
        self.template: Scenario = scenario.sample(np.random.default_rng(0))
        tpl = self.template
        self.B, self.N = int(n_worlds), len(tpl.agents)
        self.M, self.P = len(tpl.obstacles), len(tpl.movers)
        self.E = self.N + self.M + self.P
        if self.N == 0:
            raise ValueError("a scenario needs at least one vehicle")
        for what, paths in (("reference", [a.reference for a in tpl.agents]),
                            ("mover path", [m.path for m in tpl.movers])):
            _as_lissajous(paths, what)  # refused here, at make, not at the first reset
        self.dt, self.substeps, self.rule = float(control_dt), int(substeps), rule
        self.weights = RewardWeights.coerce(reward_weights)
        self.params: VehicleParams = VehicleParams.stack([a.params for a in tpl.agents])
        p = self.params
        n = np.ones(self.N)
        self.k, self.mu_bar, self.L = (_ro(np.asarray(v, float) * n) for v in (p.k, p.mu_bar, p.L))
        # Over-speed termination limits [m/s], [rad/s] (SPEED_LIMIT_FACTOR).
        self.v_limit = _ro(SPEED_LIMIT_FACTOR * np.asarray(p.v_max, float) * n)
        self.omega_limit = _ro(SPEED_LIMIT_FACTOR * np.asarray(p.omega_max, float) * n)
        self.G = _ro(np.array([a.G for a in tpl.agents], float))
        self.kappa = _ro(np.array([a.kappa for a in tpl.agents], float))
        self.shielded_agents = _ro(self._agent_mask(shielded_agents,
                                                    np.array([a.shield for a in tpl.agents])))

        # Entities and their kinds.
        self.kind = _ro(np.array([MOVING] * self.N + [STATIC] * self.M + [MOVING] * self.P))
        self.cooperative = _ro(np.arange(self.E) < self.N)
        self.diam = _ro(np.concatenate([np.asarray(p.d, dtype=float) * n,
                                        [o.diameter for o in tpl.obstacles],
                                        [m.diameter for m in tpl.movers]]))
        self.speed_bounds = _ro(np.concatenate([np.asarray(p.v_max, dtype=float) * n,
                                                np.zeros(self.M),
                                                [m.speed_bound for m in tpl.movers]]))
        # Designs: per vehicle and kind, tables (N, 2) (column STATIC or MOVING).
        self.designs: list[dict[str, AvoidanceDesign]] = agent_designs(tpl, self.dt)
        # Sampled data: a shield needs k·control_dt <= 1 (unicycle_env.safety.design, Lemma 2.1
        # under the torque hold); checked for the default shields here and for others when switched
        # on.
        self._all_periods_ok = bool(np.all(self.dt <= max_control_dt(self.params)
                                           * (1 + 1e-12)))
        self._warned = False  # the unsafe-rule warning, once per world
        names = {STATIC: "static", MOVING: "moving"}
        table = {key: np.zeros((self.N, 2))
                 for key in ("r", "R", "h", "K_a", "Delta", "Delta_hold", "r_bar")}
        certified = np.zeros((self.N, 2), dtype=bool)
        for i, ds in enumerate(self.designs):
            fallback = ds.get("moving", next(iter(ds.values())))  # a kind that never occurs
            for kind, name in names.items():
                d = ds.get(name, fallback)
                for key in table:
                    table[key][i, kind] = getattr(d, key)
                # certified, and for the errors the vehicle really has (not an assumed model)
                real = tpl.agents[i].sensing.error_bound(d.other_speed)
                certified[i, kind] = d.certificate.certified and real <= d.Delta * (1 + 1e-12)
        self._certified = _ro(certified)
        self.conflict = _ro(table["r_bar"])  # (N, 2) its conflict radius r̄ [m]
        self.coop = _ro(np.array([ds.get("moving", fallback).mode == "cooperative"
                                  for ds in self.designs]))  # Theorem 4.2 against vehicles
        self.assumed_speed = _ro(np.array([  # η_j^c of the design against moving entities
            ds["moving"].other_speed if "moving" in ds else np.inf for ds in self.designs]))
        self.gain_r, self.gain_R, self.gain_h = (_ro(table[k]) for k in ("r", "R", "h"))
        self.gain_K, self.Delta = _ro(table["K_a"]), _ro(table["Delta"])
        self.Delta_hold = _ro(table["Delta_hold"])  # (η_z + η_j^c)·control_dt of each design
        self.R = _ro(np.array([a.R for a in tpl.agents], float))

        # Sensing parameters per vehicle.
        self.sensing = sens = tuple(a.sensing for a in tpl.agents)
        self.delay = _ro(np.array([s.delay for s in sens], float))
        self.noise_radius = _ro(np.array([s.noise_radius for s in sens], float))
        self.noise_std = _ro(np.array([s.noise_std for s in sens], float))
        self.noise_clip = _ro(np.array([s.noise_clip for s in sens], float))
        self.quant = _ro(np.array([s.quantization for s in sens], float))
        self.dropout = _ro(np.array([s.dropout_prob for s in sens], float))
        # Estimates refresh every sample_steps control periods (the whole periods within
        # sample_period, at least one: never staler than the model), held in between.
        self.sample_steps = _ro(np.array([  # (capped: a period beyond any episode)
            min(max(1, int(math.floor(s.sample_period / self.dt + 1e-9))), 2**62)
            for s in sens], np.int64))
        self.max_drops = _ro(np.array([
            np.iinfo(np.int64).max if s.max_dropout_time is None
            else int(math.floor(s.max_dropout_time / (m * self.dt) + 1e-9))
            for s, m in zip(sens, self.sample_steps, strict=True)]))
        self._sources = (bool(np.any(self.noise_radius > 0)), bool(np.any(self.noise_std > 0)),
                         bool(np.any(self.dropout > 0)))
        need = world_bytes(self.B, self.N, self.E, float(np.max(self.delay)) / self.dt + 2,
                           self._initial_slots())
        if need > MAX_WORLD_BYTES:
            raise ValueError(
                f"n_worlds = {self.B} worlds of {self.N} vehicles and {self.E} entities with a "
                f"{float(np.max(self.delay)):.3g} s sensing delay at control_dt = {self.dt:g} s "
                f"need about {need / 2**30:.3g} GiB of arrays (world_bytes), more than "
                f"MAX_WORLD_BYTES = {MAX_WORLD_BYTES / 2**30:g} GiB; use fewer worlds, vehicles "
                "or obstacles, or a shorter delay")
        steps = self.delay / self.dt
        self._lag_lo = _ro(np.floor(steps + 1e-12).astype(np.int64))
        self._lag_frac = _ro(steps - self._lag_lo)
        lags = list(zip(self._lag_lo.tolist(), self._lag_frac.tolist(), strict=True))
        distinct = sorted(set(lags))
        lag_group = np.array([distinct.index(g) for g in lags], dtype=np.int64)
        lag_rep = np.array([lags.index(g) for g in distinct], dtype=np.int64)
        self.H = int(self._lag_lo.max()) + 2
        self._lag_groups = len(distinct)
        self.bounds = scenario.bounds()
        self._allocate()
        wt = self.weights
        cols = {"rho": p.rho, "m": p.m, "l": p.l, "J": p.J, "M": p.M, "k": p.k, "L": p.L,
                "mu_bar": p.mu_bar, "G": self.G, "kappa": self.kappa, "d": p.d,
                "v_limit": self.v_limit, "omega_limit": self.omega_limit}
        from .consts import VP_COLUMNS

        self.consts = StepConsts(
            vp=_ro(np.stack([np.asarray(cols[k], float) * n for k in VP_COLUMNS], axis=-1)),
            sens=_ro(np.stack([self.noise_radius, self.noise_std, self.noise_clip, self.quant,
                               self.dropout, self.R, self.sample_steps.astype(float)],
                              axis=-1)),
            lag_lo=self._lag_lo, lag_frac=self._lag_frac, max_drops=self.max_drops,
            lag_group=_ro(lag_group), lag_rep=_ro(lag_rep),
            gain_r=self.gain_r, gain_R=self.gain_R, gain_h=self.gain_h, gain_K=self.gain_K,
            diam=self.diam, rule=RULE_IDS[rule], dt=self.dt,
            substeps=self.substeps, arena=float(self.bounds["arena"]),
            weights=_ro(np.array([wt.tracking, wt.effort, wt.safety, wt.contact], float)),
            eta=self.speed_bounds, moving=_ro((self.kind == MOVING).astype(float)),
            cooperative=self.cooperative, covered=self._certified, conflict=self.conflict,
            coop=self.coop, assumed=self.assumed_speed,
            reach=_ro(self.L + 0.5 * (np.asarray(p.d, float) * n + float(self.diam.max()))),
            search=SEARCHES[search])
        """The constants every stage reads (:class:`~unicycle_env.world.consts.StepConsts`)."""
        self._c = pack_consts(self.consts)
        self._all = np.arange(self.B, dtype=np.int64)
        self._no_oc = (_ro(np.zeros((self.N, 5))), _ro(np.zeros(self.E, dtype=bool)), 0)
        self._no_active = _ro(np.zeros((self.B, self.N), dtype=bool))  # the epilogue's "not given"
        self._idle = (np.zeros((self.B, self.N, N_FLOAT)), np.zeros((self.B, self.N, N_BOOL),
                                                                    bool))
        self.noise: SensingNoise = RandomNoise()
        self._noise_builtin = True
        self.filter: SafetyFilter = make_filter("none")
        self.set_filter(shield)
        self.set_noise(noise)
        self.__dict__["_closed"] = True

    def __setattr__(self, name: str, value: Any) -> None:
        # After construction a World changes its own attributes through ``__dict__`` only (in
        # set_filter, set_noise and the steps), never through an assignment.
        if self.__dict__.get("_closed"):
            what = ("edit it in place (world.state[...] = ...)"
                    if isinstance(self.__dict__.get(name), np.ndarray)
                    and self.__dict__[name].flags.writeable
                    else "set_filter and set_noise change the filter and the noise"
                    if name in ("filter", "noise")
                    else "it is fixed at construction, or the world's own: build a new World")
            raise AttributeError(f"World.{name} cannot be assigned: {what} (World is closed)")
        object.__setattr__(self, name, value)

    def __delattr__(self, name: str) -> NoReturn:
        raise AttributeError(f"World.{name} cannot be deleted (World is closed)")

    def __getstate__(self) -> dict[str, Any]:
        # A pickle or deep copy keeps which constants are read-only (numpy's pickles do not).
        state = dict(self.__dict__)
        # (an attribute, or an item of a tuple attribute, the constants' named tuple too:
        # index -1 the attribute itself)
        state["_read_only"] = tuple(
            (name, j) for name, v in state.items()
            for j, x in ([(-1, v)] if isinstance(v, np.ndarray) else
                         enumerate(v) if isinstance(v, tuple) else ())
            if isinstance(x, np.ndarray) and not x.flags.writeable)
        state["_filter_consts"] = None  # made again at the first hook call, of the copy's own
        del state["_work"]  # scratch: made again for the copy (a pickle holds no garbage)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        names = state.pop("_read_only", ())
        for name, j in names:
            if j < 0:
                state[name] = _ro(state[name])
            else:  # (a tuple attribute's read-only item: the kernels' signature keeps it)
                v = list(state[name])
                v[j] = _ro(v[j])
                old = state[name]
                state[name] = type(old)(*v) if hasattr(old, "_fields") else tuple(v)
        self.__dict__.update(state)
        self.__dict__["_work"] = self._work_arrays()

    # --- the filter, the noise and the plan -------------------------------------------------
    def set_filter(self, shield: ShieldSpec) -> None:
        """Make ``shield`` (a spec of :func:`unicycle_env.safety.base.make_filter`) the world's
        filter and choose how it runs: compiled when the backend is compiled and the filter has a
        compiled stage (:meth:`unicycle_env.safety.base.SafetyFilter.compiled`), else its own
        ``filter`` between two compiled calls. Checked like the constructor's (``k·control_dt <= 1``
        for the default shields). Switches made before (:meth:`switches`) must be made again."""
        f = make_filter(shield)
        spec = None if self.backend == "numpy" else f.compiled()
        deltas = np.ascontiguousarray(np.stack([self.Delta, self.Delta_hold], axis=-1))
        if spec is None:
            fc = (0, 0.0, 1.0, 0.0, -1.0, deltas)
        elif spec.kind == "avoidance":
            fc = (FILTER_IDS["avoidance"], 0.0, 1.0, 0.0, -1.0, deltas)
        elif spec.kind == "cbf-qp":
            # (a filter naming the compiled CBF-QP stage is a CBFQPFilter: its distances are
            # distance_terms of these options, per slot in the stage)
            sd = f.safety_distance  # type: ignore[attr-defined]
            fc = (FILTER_IDS["cbf-qp"], float(spec.gamma), float(spec.boundary_layer),
                  float(spec.robust), -1.0 if sd is None else float(sd), deltas)
        else:  # pragma: no cover - unicycle_env.safety.base.CompiledFilter checks its kind
            raise ValueError(f"unknown compiled filter kind {spec.kind!r}")
        run = stages.run if self.backend == "numpy" else kernels.run_for(self.B)
        plan = _Plan(run=run, hook=spec is None and not is_no_filter(f), fc=fc,
                     n_float=N_FLOAT + len(f.diagnostics))
        # The certificate covers the paper's law only: under another filter no period does.
        consts = self.consts._replace(covered=_ro(self._certified & _is_law(f)))
        new = {"filter": f, "_plan": plan, "consts": consts, "_c": pack_consts(consts),
               "_filter_consts": None,  # FilterInputs' constant part, made at the first hook
               "_idle": (np.zeros((self.B, self.N, plan.n_float)), self._idle[1])}
        old = {name: self.__dict__.get(name) for name in new}
        self.__dict__.update(new)
        try:
            self.check_shield_period(self.shielded)
        except BaseException:  # refused: the world keeps the filter it had
            self.__dict__.update(old)
            raise
        if spec is not None:  # what the compiled stage read stays as it was read
            freeze_compiled(f)

    def set_noise(self, noise: SensingNoise | None) -> None:
        """Make ``noise`` (a :class:`~unicycle_env.world.noise.SensingNoise`, None: the
        built-in :class:`~unicycle_env.world.noise.RandomNoise`) the world's sensing noise."""
        if noise is None:
            noise = RandomNoise()
        if not isinstance(noise, SensingNoise):
            raise TypeError(f"noise must be a unicycle_env.world.noise.SensingNoise, got "
                            f"{type(noise).__name__}")
        self.__dict__.update(noise=noise, _noise_builtin=type(noise) is RandomNoise)

    @property
    def plan(self) -> StepPlan:
        """How a step runs (:class:`StepPlan`): the backend, and where the filter and the
        noise run — chosen when they were set, never per step."""
        compiled = self.backend == "compiled"
        filt = ("none" if is_no_filter(self.filter) else
                "python" if self._plan.hook else "compiled")
        noise = ("compiled" if compiled and self._noise_builtin
                 else "numpy" if self._noise_builtin else "python")
        calls = 1 + (filt == "python") + (not self._noise_builtin)
        return StepPlan(self.backend, filt, noise, calls)

    @property
    def covered(self) -> np.ndarray:
        """``(N, 2)`` per vehicle and entity kind (STATIC, MOVING): the certificate covers it —
        the design is certified at the world's control period, for the errors the vehicle's
        sensing really has (not an assumed model), and the world's filter is the paper's law
        (:mod:`unicycle_env.safety.neighbours`; the step's ``uncertified`` flag reads it)."""
        return self.consts.covered

    @property
    def shielded(self) -> np.ndarray:
        """``(N,)`` the vehicles that run the world's filter by default (none with
        :class:`~unicycle_env.safety.base.NoFilter`); :meth:`step`'s ``shielded`` overrides it per
        step."""
        return (np.zeros(self.N, dtype=bool) if is_no_filter(self.filter)
                else self.shielded_agents.copy())

    def _agent_mask(self, agents: Any, default: np.ndarray) -> np.ndarray:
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

    def switches(self, *, torque: ArrayLike | None = None, shielded: ArrayLike | None = None,
                 background: ArrayLike | None = None) -> StepSwitches:
        """The switches of :meth:`step`, checked once, for steps that reuse them.

        Args:
            torque: ``(N,)`` bools, True where the action is ``"wheel_torque"`` (``a·M``), else
                ``"acceleration"`` (see :mod:`unicycle_env.actions`); default all acceleration.
            shielded: ``(N,)`` or ``(B, N)`` switches of the world's filter; default
                :attr:`shielded`. With :class:`~unicycle_env.safety.base.NoFilter` nobody shields.
            background: ``(N,)`` bools, True for vehicles whose action is replaced by law (10)
                (:meth:`tracking_actions`): the envs' scripted vehicles. They act in
                accelerations.

        Raises:
            TypeError: switches that are not numpy booleans. ValueError: a wrong shape, or a
                filter switched on for a vehicle whose ``k·control_dt > 1``.
        """
        on = self.shielded if shielded is None else shielded
        if np.shape(on) not in ((self.N,), (self.B, self.N)):
            raise ValueError(f"shielded must have shape {(self.N,)} or {(self.B, self.N)}, got "
                             f"{np.shape(on)}")
        for name, flags in (("shielded", on), ("torque", torque), ("background", background)):
            if flags is not None and np.asarray(flags).dtype != bool:
                raise TypeError(f"{name} must be booleans (numpy bool array), got dtype "
                                f"{np.asarray(flags).dtype}")
            if name != "shielded" and flags is not None and np.shape(flags) != (self.N,):
                raise ValueError(f"{name} must have shape {(self.N,)}, got {np.shape(flags)}")
        if is_no_filter(self.filter):
            on = np.zeros(self.N, dtype=bool)
        else:
            self.check_shield_period(on)
        on = np.array(on, dtype=bool)  # copies: later changes of the caller's arrays stay out
        bg = np.zeros(self.N, bool) if background is None else np.array(background, bool)
        tq = np.zeros(self.N, bool) if torque is None else np.array(torque, bool) & ~bg
        on = np.ascontiguousarray(on.reshape(1, self.N) if on.ndim == 1 else on)
        return StepSwitches._checked(torque=tq, on=on, background=bg, any_on=bool(on.any()),
                                     filter=self.filter,
                                     on_full=_ro(np.broadcast_to(on, (self.B, self.N))),
                                     world=self)

    def step(self, action: ArrayLike, rng: Generators, *,
             torque: ArrayLike | None = None, shielded: ArrayLike | None = None,
             background: ArrayLike | None = None, switches: StepSwitches | None = None,
             layout: Any = None) -> StepOutput:
        """Advance every world by one control period.

        Args:
            action: ``(B, N, 2)`` real numbers, finite; clipped here to ``[-1, 1]`` (the only
                clipping).
            rng: the env's generator (the sensing noise's draws), or one per world.
            torque, shielded, background: the switches of :meth:`switches`, or
            switches: made once by :meth:`switches` (then the three are not given).
            layout: an :class:`~unicycle_env.world.observations.ObservationLayout` of this
                world: its observations of the new state are built in the same call
                (``out.obs``).

        Returns:
            The :class:`~unicycle_env.world.columns.StepOutput` of the step: per-vehicle named
            columns (the measurements, ``u_nominal``, ``u``, ``action``, ``shield_active``,
            ``saturated`` — True whenever a requested torque exceeded ±M, the filter's request
            on a torque action included —, ``torques`` (applied, within ±M),
            ``requested_torques``, ``shield_diagnostics`` (the filter's named ``(B, N)``
            diagnostics, such as ``V``), ``reward_terms``), ``out.obs`` with a layout.

        Raises:
            ValueError: a wrong shape, a non-finite action, or a filter switched on for a
                vehicle whose ``k·control_dt > 1``. FloatingPointError: a non-finite state.
        """
        if switches is None:
            switches = self.switches(torque=torque, shielded=shielded, background=background)
        elif not (torque is None and shielded is None and background is None):
            raise TypeError("give the switches either made (switches=) or as torque=, "
                            "shielded=, background=, not both")
        if (type(action) is not np.ndarray or action.dtype != np.float64
                or not action.flags.c_contiguous):
            raw = np.asarray(action)
            if raw.dtype.kind not in "fiu":
                raise ValueError(f"action must be an array of real numbers, got dtype "
                                 f"{raw.dtype}")
            action = np.ascontiguousarray(raw, dtype=np.float64)
        if action.shape != (self.B, self.N, 2):
            raise ValueError(f"action must have shape {(self.B, self.N, 2)} (worlds, vehicles, "
                             f"2), got {action.shape}")
        if not np.isfinite(action).all():
            b, i = np.argwhere(~np.isfinite(action).all(axis=-1))[0]
            raise ValueError(f"action must be finite: world {b}, vehicle {i} has "
                             f"{action[b, i].tolist()}")
        return self.advance(action, self._check_rng(rng), switches, layout)

    def advance(self, action: np.ndarray, rng: Generators,
                switches: StepSwitches, layout: Any = None) -> StepOutput:
        """:meth:`step` of a checked action (a finite C-contiguous float64 ``(B, N, 2)`` array:
        ``ValueError`` for another array; finiteness is the caller's to check), generator and
        switches: the envs' path, which validated them. See :meth:`step`."""
        if (type(action) is not np.ndarray or action.dtype != np.float64
                or action.shape != (self.B, self.N, 2) or not action.flags.c_contiguous):
            raise ValueError(f"advance needs a C-contiguous float64 action of shape "
                             f"{(self.B, self.N, 2)}, got {type(action).__name__} "
                             f"{getattr(action, 'dtype', '')} {np.shape(action)} (World.step "
                             "takes any real array)")
        if switches.world is not self or switches.filter is not self.filter:
            raise ValueError("these switches were made for another world or filter (set_filter "
                             "since): make them again with world.switches(...)")
        if layout is not None and layout.world is not self:
            raise ValueError("the layout belongs to another world")
        plan = self._plan
        B, N = self.B, self.N
        out_f = np.empty((B, N, plan.n_float))
        out_b = np.empty((B, N, N_BOOL), dtype=np.bool_)
        if layout is not None:
            obs, oc, last = np.empty((B, N, layout.dim), np.float32), layout._stage, S_OBSERVE
        else:
            obs, oc, last = _NO_OBS, self._no_oc, S_SENSE
        c, fc, idx, run = self._c, plan.fc, self._all, plan.run
        run = getattr(run, "call", run)  # (a compiled Runner's chosen function, once known)
        ctl = (action, switches.torque, switches.on, switches.background, switches.any_on,
               self.ptr, True)
        hook = plan.hook and switches.any_on
        first = S_COMMAND
        if hook:  # the filter's own Python between the command and the actuation
            run(S_COMMAND, S_COMMAND, idx, self._st, ctl, c, fc, _COUNTER, out_f, out_b, oc,
                obs, self._work)
            self._run_filter(out_f, out_b, switches)
            first = S_ACTUATE
        if self._noise_builtin:
            ptr, bad, over = run(first, last, idx, self._st, ctl, c, fc, _COUNTER, out_f, out_b,
                                 oc, obs, self._work)
        else:  # a noise hook draws for the search's sets, between two calls
            ptr, bad, over = run(first, S_SEARCH, idx, self._st, ctl, c, fc, _NO_DRAWS, out_f,
                                 out_b, oc, obs, self._work)
        self.__dict__["ptr"] = ptr  # (World.__setattr__ checks assignments from outside)
        if bad:
            raise self._not_finite()
        if over or not self._noise_builtin:  # (else the fused call ran every stage)
            self._finish(rng, idx, ctl[:5] + (ptr, True), out_f, out_b, oc, obs, last, over)
        if not self.contact_ends:
            charge_contact(out_b)
        return StepOutput(out_f, out_b, self.filter.diagnostics, self.t.copy(),
                          obs if layout is not None else None)

    def _finish(self, rng: Generators, idx: np.ndarray, ctl: tuple, out_f: np.ndarray,
                out_b: np.ndarray, oc: tuple, obs: np.ndarray, last: int,
                over: int | None) -> None:
        """The stages after the search that have not run: for the worlds whose search found
        more entities than the slots hold, grow the slots and search again; with a noise hook,
        its draws for the new sets, then the sense stage and what follows (``last``).
        ``over``: the number of worlds of ``idx`` whose search overflowed (what the stages
        returned), or None when the search has not run for them (it runs here first)."""
        run, c, fc = self._plan.run, self._c, self._plan.fc
        searched = over is not None
        if over is None:
            over = run(S_SEARCH, S_SEARCH, idx, self._st, ctl, c, fc, _NO_DRAWS, out_f, out_b,
                       oc, obs, self._work)[2]
        # what still needs the sense stage: everything after a search of its own or before a
        # noise hook; after the fused step only the worlds searched again
        todo = idx if (not searched or not self._noise_builtin) else idx[:0]
        while over:
            need = self._over[idx]
            self._grow(int(need.max()))
            again = idx[need > 0]
            over = run(S_SEARCH, S_SEARCH, again, self._st, ctl, c, fc, _NO_DRAWS, out_f, out_b,
                       oc, obs, self._work)[2]
            todo = np.union1d(todo, again)
        if not todo.size:
            return
        draws = _COUNTER if self._noise_builtin else self._draws(rng, todo, ctl[5])
        run(S_SENSE, last, todo, self._st, ctl, c, fc, draws, out_f, out_b, oc, obs, self._work)

    def _initial_slots(self) -> int:
        return max(1, min(self.E - 1, INITIAL_SLOTS))

    def _grow(self, need: int, shrink: bool = False) -> None:
        """Reallocate the neighbour slots for ``need`` (or twice as many) per vehicle, keeping
        what they hold (with ``shrink``: exactly ``need``, the slots then empty). ``ValueError``
        when the world would then exceed :data:`MAX_WORLD_BYTES`."""
        C = self.neighbours.shape[2]
        new = need if shrink else max(1, min(self.E - 1, max(2 * C, need)))
        B, N = self.B, self.N
        size = world_bytes(B, N, self.E, self.H, new)
        if size > MAX_WORLD_BYTES:
            raise ValueError(
                f"a vehicle senses {need} entities at once: {new} neighbour slots for "
                f"{B} worlds of {N} vehicles need about {size / 2**30:.3g} GiB (world_bytes), "
                f"more than MAX_WORLD_BYTES = {MAX_WORLD_BYTES / 2**30:g} GiB; use fewer "
                "worlds, a smaller detection radius or a lower density")
        arrays = {"neighbours": np.full((B, N, new), -1, dtype=np.int64),
                  "est": np.zeros((B, N, new, 2)), "drops": np.zeros((B, N, new), np.int64),
                  "sensed": np.zeros((B, N, new), dtype=bool),
                  "_next": np.full((B, N, new), -1, dtype=np.int64)}
        for name, arr in arrays.items():
            if not shrink:
                arr[:, :, :C] = self.__dict__[name]
        self.__dict__.update(arrays)
        self._bind_state()

    def _bind_state(self) -> None:
        work = self._work_arrays()  # first: a failed allocation leaves both as they were
        self.__dict__["_st"] = (self.state, self.t, self.tick, self.key, self._ref,
                                self.obstacles, self._mover, self.hist, self.neighbours,
                                self.est, self.drops, self.sensed, self._next, self._over)
        """The :class:`~unicycle_env.world.consts.StepState` the stages update in place."""
        self.__dict__["_work"] = work
        """The compiled stages' work arrays (:func:`~.kernels.work_arrays`), sized for the
        slots: every call of the stages is given them."""

    def _work_arrays(self) -> tuple[np.ndarray, ...]:
        return kernels.work_arrays(self.B, self.N, self.slots, self.E, self._lag_groups)

    def _not_finite(self) -> FloatingPointError:
        """The error of a step whose state is not finite, naming the first such vehicle."""
        b, i = np.argwhere(~np.isfinite(self.state).all(axis=-1))[0]
        return FloatingPointError(f"the state of world {b}, vehicle {i} is not finite: "
                                  f"{self.state[b, i].tolist()}")

    def _run_filter(self, out_f: np.ndarray, out_b: np.ndarray, switches: StepSwitches) -> None:
        """The filter stage as the filter's own Python: on u^o within the disc (column
        ``u_filtered``, written by the command stage), its result checked and bounded like
        every filter's (:meth:`filter_outputs`), written back where it acted. A state made
        non-finite before the step (an edit) is the step's ``FloatingPointError``, as in the
        compiled filter's step, not the filter's ``ValueError`` for the non-finite u it gets."""
        block = out_f[:, :, F_UFILT:F_ZDOT + 2].copy()  # u^o on the disc, z, ż (adjacent)
        u_in = block[:, :, 0:2]  # (read-only once given to the filter: nothing changes it)
        inputs = self._inputs(u_in, block[:, :, 2:4], block[:, :, 4:6], switches.on_full)
        try:
            u, active, diag = self.filter_outputs(self.filter.filter(inputs), u_in, switches.on)
        except ValueError as err:
            if not np.isfinite(self.state).all():
                raise self._not_finite() from err
            raise
        out_f[:, :, F_UFILT:F_UFILT + 2] = u
        out_b[:, :, B_ACTIVE] = active
        for j, name in enumerate(self.filter.diagnostics):
            out_f[:, :, F_DIAG + j] = diag[name]

    def _draws(self, rng: Generators, idx: np.ndarray, p: int) -> tuple:
        """A noise hook's draws for the search's new sets of worlds ``idx`` (history slot
        ``p``), checked by :func:`.noise.check_draws`: from the one generator, or world by
        world from each world's own."""
        noise = self.noise
        if isinstance(rng, np.random.Generator):
            view = SensingView(self, idx, p)
            return tuple(check_draws(noise.draws(rng, view), view, repr(noise)))
        parts = []
        for b in idx:
            view = SensingView(self, np.array([b]), p)
            parts.append(check_draws(noise.draws(rng[b], view), view, repr(noise)))
        return tuple(np.concatenate([q[j] for q in parts]) if parts[0][j].size  # type: ignore[union-attr]
                     else parts[0][j] for j in range(4)) + (False,)

    def filter_outputs(self, res: FilterOutput, u_nominal: np.ndarray,
                       on: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """``(u, active, diagnostics)`` of a filter's result ``res`` for the disc-bounded
        nominal inputs ``u_nominal`` ``(B, N, 2)`` and switches ``on`` (``(1, N)`` or
        ``(B, N)``): u bounded to ‖u‖ <= mu_bar (a vector beyond 1e150 first scaled to it) and
        equal to ``u_nominal`` bit for bit where the filter is off or did not act; the flags
        (default: where u differs from ``u_nominal``), and the declared diagnostics as
        ``(B, N)`` floats. The bounding is the filter's epilogue, compiled or numpy as the
        world's backend (:func:`.stages.filter_epilogue`).

        Raises:
            ValueError: the filter returned something else than ``u`` or ``(u, dict)``, a u
                of a wrong shape, complex or non-finite, ``active`` not booleans of shape
                ``(B, N)``, or diagnostics other than its declared ones, of a wrong shape or
                non-finite.
        """
        f = self.filter
        shape = (self.B, self.N)
        if isinstance(res, tuple):
            if len(res) != 2 or not isinstance(res[1], Mapping):
                raise ValueError(f"{_who(f)} must return u or (u, dict of diagnostics), got a "
                                 f"tuple of {len(res)}" + ("" if len(res) != 2 else
                                                           f" with a {type(res[1]).__name__}"))
            u, diag = res
        else:
            u, diag = res, None
        u = _checked_input(u, shape, f)
        active = None
        if diag:
            diag = dict(diag)
            active = diag.pop("active", None)
        if set(diag or ()) != set(f.diagnostics):
            got = set(diag or ())
            missing, extra = set(f.diagnostics) - got, got - set(f.diagnostics)
            raise ValueError(f"{_who(f)} must return exactly its declared diagnostics "
                             f"{tuple(f.diagnostics)} (and optionally 'active'); missing "
                             f"{sorted(missing)}, undeclared {sorted(extra)}")
        if active is not None:
            active = np.asarray(active)
            if active.dtype != bool or active.shape != shape:
                raise ValueError(f"{_who(f)}: 'active' must be booleans of shape {shape}, got "
                                 f"dtype {active.dtype} and shape {active.shape}")
        # (diag is None only for a filter without diagnostics: checked just above)
        diag = {name: _checked_diagnostic(diag[name], name, shape, f)  # type: ignore[index]
                for name in f.diagnostics}
        epilogue = stages.filter_epilogue if self.backend == "numpy" else kernels.filter_epilogue
        # Read-only C arrays always: one compiled specialisation, whatever the filter returned.
        u, active = epilogue(_ro_c(u, np.float64), _ro_c(u_nominal, np.float64), self.mu_bar,
                             _ro_c(on, np.bool_),
                             self._no_active if active is None else _ro_c(active, np.bool_),
                             active is not None)
        return u, active, diag

    def _inputs(self, u_nominal: np.ndarray, z: np.ndarray, z_dot: np.ndarray,
                on: np.ndarray) -> FilterInputs:
        """The :class:`~unicycle_env.safety.base.FilterInputs` of the current state: read-only
        arrays, so a filter cannot change the world through them (not even by setting the flag back:
        the per-step arrays are the filter's own copies, the constants and ``on`` read-only views
        of read-only arrays)."""
        const = self._filter_consts
        if const is None:
            ones = np.ones(self.N)
            const = self.__dict__["_filter_consts"] = dict(
                body_radius=_ro(0.5 * self.diam[:self.N]), mu_bar=self.mu_bar,
                k=_ro(self.k * ones), L=self.L, rule=self.rule, dt=self.dt)
        nb = self.neighbours.copy()  # (the derived tables' own copy: the filter's is apart)
        tables = (self.kind, self.cooperative, self.diam, self.speed_bounds, self.gain_r,
                  self.gain_R, self.gain_h, self.gain_K, self.Delta, self.Delta_hold)

        def derive() -> dict[str, np.ndarray]:  # (DERIVED_FIELDS, from this step's slots)
            kind_of, coop, diam, speed, *design = tables
            e = np.maximum(nb, 0)
            sensed, kind_e = nb >= 0, kind_of[e]
            kind = np.where(sensed, kind_e, MOVING)  # (the moving design in empty slots)
            rows = np.arange(nb.shape[1])[None, :, None]
            return dict(
                kinds=_frozen(np.where(sensed, kind_e, 0)),
                cooperative=_frozen(sensed & coop[e]),
                radii=_frozen(np.where(sensed, 0.5 * diam[e], 0.0)),
                speed_bounds=_frozen(np.where(sensed, speed[e], 0.0)),
                **{name: _frozen(table[rows, kind]) for name, table in zip(
                    ("r", "R", "h", "K_a", "Delta", "Delta_hold"), design, strict=True)})

        inputs = object.__new__(FilterInputs)  # the frozen dataclass, without 25 setattrs
        inputs.__dict__.update(
            u_nominal=_frozen(u_nominal), z=_frozen(z), z_dot=_frozen(z_dot),
            estimates=_frozen(self.est.copy()), sensed=_frozen(self.sensed.copy()),
            entities=_frozen(nb.copy()), on=on, shielding=on, t=_frozen(self.t.copy()),
            _derive=derive, **const)
        return inputs

    def shield_inputs(self, u_nominal: ArrayLike, on: ArrayLike,
                      ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """The world's filter on ``u_nominal`` ``(B, N, 2)`` (within ‖u‖ <= mu_bar) for the
        vehicles switched on in ``on`` (``(N,)`` or ``(B, N)``), at the current state, as its
        Python ``filter`` runs in the step: ``(u, active, diagnostics)`` of
        :meth:`filter_outputs` (research code: the filter on inputs of one's own)."""
        on = np.broadcast_to(np.asarray(on, dtype=bool), (self.B, self.N))
        u_nominal = np.array(u_nominal, dtype=float)
        return self.filter_outputs(self.filter.filter(self.filter_inputs(u_nominal, on)),
                                   u_nominal, on)  # the filter's inputs are copies

    def filter_inputs(self, u_nominal: ArrayLike, on: ArrayLike) -> FilterInputs:
        """The :class:`~unicycle_env.safety.base.FilterInputs` a filter sees at the current state
        for nominal inputs ``u_nominal`` ``(B, N, 2)`` (within the disc) and switches ``on``
        ``(B, N)`` (read-only copies)."""
        return self._inputs(np.array(u_nominal, dtype=float), self.front_points(),
                            self.front_velocities(),
                            _ro(np.broadcast_to(np.asarray(on, dtype=bool), (self.B, self.N))))

    def check_shield_period(self, on: ArrayLike) -> None:
        """``ValueError`` when a vehicle switched on in ``on`` (``(N,)`` or ``(B, N)``) cannot
        shield at this control period (``k·control_dt > 1``, :func:`unicycle_env.safety.design.
        check_control_period`; lifted by ``allow_unsafe_period``); a ``UserWarning`` (once)
        when shields are on under an unsafe composition rule with several entities
        (:data:`unicycle_env.safety.avoidance.UNSAFE_RULES`)."""
        on = np.asarray(on, dtype=bool)
        flags = on.any(axis=0) if on.ndim == 2 else on
        if (self.rule in UNSAFE_RULES and self.E - 1 >= 2 and flags.any() and not self._warned
                and isinstance(self.filter, AvoidanceFilter)):
            self.__dict__["_warned"] = True
            warnings.warn(
                f"rule={self.rule!r} is unsafe when a vehicle senses several entities (their "
                "gradients cancel; measured on crossing N = 8: 96.6 % of episodes inside the "
                "avoidance region, see unicycle_env.safety.avoidance.RULES); use 'most_urgent'",
                UserWarning, stacklevel=3)
        if self._all_periods_ok or self.allow_unsafe_period:
            return
        check_control_period(self.params, self.dt, flags,
                             names=[f"vehicle {i} ({self.template.name})" for i in range(self.N)])

    # --- state ---------------------------------------------------------------------------
    def _allocate(self) -> None:
        B, N, M, P, E = self.B, self.N, self.M, self.P, self.E
        C = self._initial_slots()
        self.state = np.zeros((B, N, 5))
        self.t = np.zeros(B)
        self.tick = np.zeros(B, dtype=np.int64)
        self.key = np.zeros(B, dtype=np.uint64)
        # Lissajous parameters of references and movers, ``(B, ·, 4, 2)`` (see ``ref``).
        self._ref = np.zeros((B, N, 4, 2))
        self._mover = np.zeros((B, P, 4, 2))
        self.obstacles = np.zeros((B, M, 2))
        self.hist = np.zeros((B, self.H, E, 2))
        self.ptr = 0
        self.neighbours = np.full((B, N, C), -1, dtype=np.int64)
        self.est = np.zeros((B, N, C, 2))
        self.drops = np.zeros((B, N, C), dtype=np.int64)
        self.sensed = np.zeros((B, N, C), dtype=bool)
        self._next = np.full((B, N, C), -1, dtype=np.int64)
        self._over = np.zeros(B, dtype=np.int64)
        self._bind_state()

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

    def _check_rng(self, rng: object) -> Generators:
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

    def reset(self, rng: Generators,
              worlds: ArrayLike | None = None) -> None:
        """Sample new episodes for ``worlds`` (indices; default all) from ``rng`` (one
        generator, or one per world: see :meth:`_check_rng`), and sense once.

        Raises:
            TypeError: ``rng`` is not a ``numpy.random.Generator`` (or a list of B of them), or
                ``worlds`` is not None or integer indices. ValueError: an index outside
                ``[0, n_worlds)``.
        """
        rng = self._check_rng(rng)
        idx = self._world_indices(worlds)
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
                paths = _as_lissajous([m.path for m in ep.movers], "mover path")
                for key, val in paths.items():
                    mover[key][b] = val
        self.t[idx] = 0.0
        for name, arr in (("initial state", self.state), ("reference", self._ref),
                          ("obstacle centre", self.obstacles), ("mover path", self._mover)):
            if not np.isfinite(arr[idx]).all():  # never a NaN that a minimum reads as "far"
                raise ValueError(f"scenario {self.template.name!r} sampled a non-finite {name}: "
                                 "every position, reference and path parameter must be finite")
        pos = self.entity_positions()[idx]
        self.hist[idx] = pos[:, None]
        if len(idx) == self.B and self.slots > self._initial_slots():
            self._grow(self._initial_slots(), shrink=True)  # back to the initial slots
        self.neighbours[idx] = -1  # no track is held: every first sample is received
        self.est[idx] = 0.0
        self.drops[idx] = 0
        self.sensed[idx] = False
        self.tick[idx] = 0
        if isinstance(rng, np.random.Generator):  # the noise's key, one draw per world
            self.key[idx] = rng.integers(0, 2**63, size=len(idx), dtype=np.int64)
        else:
            for b in idx:
                self.key[b] = rng[b].integers(0, 2**63, dtype=np.int64)
        self._sense(rng, idx)

    def _world_indices(self, worlds: ArrayLike | None) -> np.ndarray:
        """``worlds`` (None: all) as int64 indices in ``[0, B)``; ``TypeError``/``ValueError``
        naming the argument otherwise."""
        idx = np.arange(self.B) if worlds is None else np.atleast_1d(np.asarray(worlds))
        if idx.size and (idx.dtype.kind not in "iu" or idx.ndim != 1):
            raise TypeError(f"worlds must be None or 1-D integer indices in [0, {self.B}), got "
                            f"dtype {idx.dtype} and shape {idx.shape}")
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.B):
            raise ValueError(f"worlds must be indices in [0, {self.B}), got {idx.tolist()}")
        if idx.size > 1 and np.unique(idx).size != idx.size:
            raise ValueError(f"worlds must be distinct indices, got {idx.tolist()}")
        return idx

    def sense(self, rng: Generators,
              worlds: ArrayLike | None = None) -> None:
        """A sensing update of ``worlds`` (indices; default all) at the current state, no step
        taken: the gate, fresh estimates (the world's noise, from ``rng``), the measurements
        and nearest estimates of :meth:`idle_output`. :meth:`reset` ends with it; research code
        that places vehicles by hand (``world.state[...] = ...``) calls it to sense there: the
        present slot of the delay buffer is set to the entities' centres first, so an estimate
        without delay is of the placed position (older slots keep where they were), and every
        track is measured afresh (no estimate is held, by a sample period or a dropout).

        Raises:
            TypeError, ValueError: as :meth:`reset` for ``rng`` and ``worlds``.
        """
        rng, idx = self._check_rng(rng), self._world_indices(worlds)
        pos = self.entity_positions()[idx]
        if not (np.isfinite(pos).all() and np.isfinite(self.state[idx]).all()):
            raise ValueError("sense: every vehicle state and entity centre must be finite (an "
                             "edit placed inf or NaN); the search cannot place it")
        self.hist[idx, self.ptr] = pos  # the present, as placed
        self.neighbours[idx] = -1  # no held track: each sensed entity is measured now
        self._sense(rng, idx)

    def _sense(self, rng: Generators, idx: np.ndarray) -> None:
        """:meth:`sense` of checked arguments (``idx`` int64 indices)."""
        out_f, out_b = self._idle
        out_f[idx] = 0.0
        out_b[idx] = False
        self._finish(rng, idx, self._idle_ctl, out_f, out_b, self._no_oc, _NO_OBS, S_SENSE,
                     None)
        out_f[idx, :, F_NEAR] = stages.nearest_estimates(self.front_points()[idx], self.est[idx],
                                                         self.sensed[idx])

    @property
    def _idle_ctl(self) -> tuple:
        """The control of a stage run without a step (sensing at a reset, observing)."""
        # read-only flags, as a step's switches: the compiled stages see the types of a step
        return (np.zeros((self.B, self.N, 2)), _ro(np.zeros(self.N, bool)),
                _ro(np.zeros((1, self.N), bool)), _ro(np.zeros(self.N, bool)), False, self.ptr,
                False)

    def idle_output(self) -> StepOutput:
        """What :meth:`step` returns, at the current state with no step taken (the envs' infos
        at reset): the measurements of the last reset's sensing, the nearest estimates, zero
        inputs, actions, torques and reward terms, nothing active or saturated, the filter's
        diagnostics 0 (copies)."""
        f, b = self._idle
        return StepOutput(f.copy(), b.copy(), self.filter.diagnostics, self.t.copy())

    def observe(self, layout: Any) -> np.ndarray:
        """``(B, N, D)`` float32 observations of ``layout`` (an
        :class:`~unicycle_env.world.observations.ObservationLayout` of this world) at the
        current state: the observation stage of the world's backend."""
        if layout.world is not self:
            raise ValueError("the layout belongs to another world")
        obs = np.empty((self.B, self.N, layout.dim), np.float32)
        self._plan.run(S_OBSERVE, S_OBSERVE, self._all, self._st, self._idle_ctl, self._c,
                       self._plan.fc, _NO_DRAWS, self._idle[0], self._idle[1],
                       layout.stage_consts, obs, self._work)
        return obs

    @staticmethod
    def rewards(out: StepOutput) -> dict[str, np.ndarray]:
        """The named reward terms ``(B, N)`` of a step's output."""
        return out["reward_terms"]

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

    # --- geometry (queries of the current state, numpy) ----------------------------------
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

    def references(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z_d, zd_d, zdd_d)``, each ``(B, N, 2)``, at the current time."""
        return lissajous(self.t[:, None], **self.ref)

    def true_offsets(self, z: np.ndarray | None = None,
                     pos: np.ndarray | None = None) -> np.ndarray:
        """``(B, N, E, 2)`` vectors ``z_i − z_e^c`` from each entity's true centre [m]
        (``z``, ``pos``: the front points and entity positions, when already at hand). Every
        pair: research and plotting code for small worlds (the step itself never builds
        this)."""
        z = self.front_points() if z is None else z
        pos = self.entity_positions() if pos is None else pos
        return z[:, :, None, :] - pos[:, None, :, :]

    def delayed_centres(self, idx: np.ndarray | None = None, p: int | None = None) -> np.ndarray:
        """``(b, N, E, 2)`` the entities' centres at ``t − T_i`` (24) of worlds ``idx``
        (default all), what the vehicles measure before the noise [m] (every pair, as
        :meth:`true_offsets`)."""
        idx = self._all if idx is None else idx
        return stages.delayed_centres(self.hist[idx], self.ptr if p is None else p,
                                      self._lag_lo, self._lag_frac)

    def not_self(self) -> np.ndarray:
        """``(N, E)`` False where the entity is the vehicle itself (every pair, as
        :meth:`true_offsets`)."""
        out = np.ones((self.N, self.E), dtype=bool)
        out[np.arange(self.N), np.arange(self.N)] = False
        return out

    def estimated_offsets(self) -> np.ndarray:
        """``(B, N, C, 2)`` vectors ``z_i − ẑ_e`` from each slot's estimate (what the shield
        uses; meaningful where :attr:`sensed`)."""
        return self.front_points()[:, :, None, :] - self.est

    def sensed_entities(self) -> np.ndarray:
        """``(B, N, E)`` True where vehicle i senses entity e (the slots spread over every
        entity, as :meth:`true_offsets`)."""
        out = np.zeros((self.B, self.N, self.E + 1), dtype=bool)
        b, i = (np.arange(n)[s] for n, s in zip(self.neighbours.shape[:2],
                                                ((slice(None), None, None),
                                                 (None, slice(None), None)), strict=True))
        out[b, i, np.where(self.neighbours >= 0, self.neighbours, self.E)] = True
        return out[..., :self.E]

    def estimates_by_entity(self) -> np.ndarray:
        """``(B, N, E, 2)`` each sensed entity's estimate at its entity index (NaN where not
        sensed), as :meth:`sensed_entities`."""
        out = np.full((self.B, self.N, self.E + 1, 2), np.nan)
        b, i = (np.arange(n)[s] for n, s in zip(self.neighbours.shape[:2],
                                                ((slice(None), None, None),
                                                 (None, slice(None), None)), strict=True))
        out[b, i, np.where(self.neighbours >= 0, self.neighbours, self.E)] = self.est
        return out[..., :self.E, :]

    def pair_table(self, table: np.ndarray) -> np.ndarray:
        """``(N, E)`` a design table per vehicle and kind (``gain_r``, …, ``(N, 2)``) spread
        over the entities (every pair, as :meth:`true_offsets`)."""
        return np.asarray(table)[:, self.kind]

    def nearest_estimates(self) -> np.ndarray:
        """``(B, N)`` nearest estimated distance ‖z_i − ẑ_e‖ over sensed entities [m] (inf when
        nothing is sensed)."""
        return stages.nearest_estimates(self.front_points(), self.est, self.sensed)

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays the world holds (state, history, slots, constants, the step's
        idle columns, the stages' work arrays): what :func:`world_bytes` estimates, less the
        step's temporaries."""
        seen: set[int] = set()
        total = 0
        for value in (*self.__dict__.values(), *self._c[:3], *self._work):
            if isinstance(value, np.ndarray):
                base = value if value.base is None else value.base
                if isinstance(base, np.ndarray) and id(base) not in seen:
                    seen.add(id(base))
                    total += base.nbytes
        return total

    @property
    def slots(self) -> int:
        """C, the neighbour slots per vehicle now (they grow with the densest set sensed)."""
        return int(self.neighbours.shape[2])

    def error_bounds(self, speeds: ArrayLike) -> np.ndarray:
        """``(N, E)`` sensing error bounds Δ [m] given per-entity centroid speed bounds [m/s]."""
        speeds = np.asarray(speeds, dtype=float)
        return np.array([[s.error_bound(float(v)) for v in speeds] for s in self.sensing])

    def tracking_inputs(self) -> np.ndarray:
        """``(B, N, 2)`` nominal inputs of the analytic law (10) with g = (23) [m/s^2]."""
        z_d, zd_d, zdd_d = self.references()
        return tracking_law(self.front_points(), z_d, zd_d, zdd_d, self.k, self.G,
                            kappa=self.kappa)

    def tracking_actions(self) -> np.ndarray:
        """``(B, N, 2)`` acceleration actions of the analytic law (10) (see
        :func:`unicycle_env.actions.acceleration_action`): what the scripted vehicles do."""
        return acceleration_action(self.tracking_inputs(), self.mu_bar)


def _who(f: SafetyFilter) -> str:
    return f"safety filter {f.name!r} ({type(f).__name__})"


def _checked_input(u: Any, shape: tuple[int, int], f: SafetyFilter) -> np.ndarray:
    """A filter's u as float64 of ``shape + (2,)``, finite, or ``ValueError`` naming it."""
    if type(u) is not np.ndarray or u.dtype != np.float64:
        u = np.asarray(u)
        if u.dtype.kind in "fiu":
            with np.errstate(over="ignore"):
                u = u.astype(float)  # float64; a long double beyond its range is then inf
    real = u.dtype.kind == "f"
    if real and u.shape == shape + (2,):
        flat = u.ravel()
        if (all(map(math.isfinite, flat.tolist())) if flat.size <= 64
                else bool(np.isfinite(u).all())):
            return u
    raise ValueError(f"{_who(f)} must return finite real inputs of shape {shape + (2,)}, "
                     f"got dtype {u.dtype} and shape {u.shape}"
                     + ("" if u.shape != shape + (2,) or not real
                        else " with non-finite entries (as float64)"))


def _checked_diagnostic(val: Any, name: str, shape: tuple[int, int],
                        f: SafetyFilter) -> np.ndarray:
    """A filter's diagnostic as ``(B, N)`` finite floats, or ``ValueError`` naming it."""
    val = np.asarray(val)
    ok = val.dtype.kind in "biuf"
    if ok:
        with np.errstate(over="ignore"):
            val = val.astype(float)
    if not ok or val.shape != shape:
        raise ValueError(f"{_who(f)}: diagnostic {name!r} must be finite real numbers of "
                         f"shape {shape}, got dtype {val.dtype} and shape {val.shape}")
    if not np.isfinite(val).all():
        bad = val[~np.isfinite(val)]
        raise ValueError(f"{_who(f)}: diagnostic {name!r} must be finite real numbers (they "
                         f"are info values and table columns), got {bad.size} non-finite "
                         f"value(s) such as {bad.flat[0]!r}: report a finite stand-in, such as "
                         "R for 'nothing sensed'")
    return val


def _frozen(a: np.ndarray) -> np.ndarray:
    """``a`` (a fresh array of the caller's, e.g. a copy for a filter) made read-only."""
    a.flags.writeable = False
    return a


_ro_c = kernels.readonly_c  # (the epilogue's arrays, on both backends)


def _ro(a: np.ndarray) -> np.ndarray:
    """A read-only view of a read-only copy of ``a`` (a constant of the world, packed into the
    stages' constants): its flag cannot be set back (numpy refuses it on a view of a read-only
    array), so nothing writes the world's constants through it."""
    own = np.array(a, copy=True, order="C")
    own.flags.writeable = False
    return own.view()
