"""The adversary as a test: a cross-entropy search for what breaks the shield's safety claim.

The claim (Theorems 4.1/4.2 with 5.1): a shielded vehicle whose sensing errors stay within Δ
never enters its avoidance region, ``‖z_i − z_e^c‖ >= r`` for every entity e, whatever its
nominal input. :func:`search` looks for a counter-example by choosing the nominal input itself.

Search space. An open-loop action sequence for the controlled vehicle(s) over ``horizon``
seconds, parametrised by ``knots`` values in the action box ``[-1, 1]²`` per vehicle, held
piecewise-constant (knot j over ``[j·horizon/K, (j+1)·horizon/K)``) or interpolated linearly
(knots at ``j·horizon/(K − 1)``); the action of a control period is its value at the period's
start. Actions are ``"acceleration"`` (the env's ‖u‖ <= mu_bar disc) or ``"wheel_torque"``
(``a·M``), exactly as the envs take them; the shield of :class:`~unicycle_env.world.World`
acts on them.

Cross-entropy (CE). A Gaussian over the knots (mean 0, std ``init_std`` at the start), samples
clipped to the box; a population of ``population`` sequences is evaluated in ONE batched world
(``B = population`` copies of the same episode: same start, references, obstacles — the
scenario is fixed before the world is built). The ``elite`` fraction with the smallest
objective refits mean and std, blended with the previous ones by ``smoothing``; the best
sequence found so far is re-entered in every population (so in ``sensing="worst"`` and
``"searched"``, where episodes are deterministic, the best margin never increases from one
iteration to the next).

Objective (to be minimised): the smallest true margin over the episode,
``min_t min_i min_e (‖z_i − z_e^c‖ − r_ie)`` [m] — ``out["margin"]`` of :meth:`World.step` —
over the *judged* vehicles: the controlled ones and every vehicle whose shield is on (in
``crossing`` the adversarial vehicle may endanger the others, and their shields make the same
claim). A world whose front point leaves the arena or that exceeds the speed limit stops
counting after that step (the envs end the episode there); ``speed_limit="lemma21"`` ends it
already, uncounted, where a judged vehicle leaves Lemma 2.1's bounds (the theorems'
assumptions; raw wheel torques can leave them while nothing is sensed, since (1) has no
friction). The result reports whether any world entered an avoidance region (margin < 0),
whether bodies touched (contact), over every episode evaluated, and how far the worst episode
had left Lemma 2.1's speed bounds (``worst_speed_ratio``).

Controlled vehicles. ``controlled="first"`` (default): the adversary drives vehicle 0 and the
others run the analytic law (10) (``background=`` of :meth:`World.step`, as the envs' non-
learning vehicles) under their own shields; ``"all"``: the adversary drives every vehicle. In
the paper's Example 1 there is one vehicle and both are the same. ``"pursuers"``: the
adversary drives the scenario's unshielded vehicles — pursuers, the non-cooperative agents of
Theorem 4.1 moving as they please within their speed bound — and only the shielded ones are
judged (:func:`pursuit_scenario` builds such a scene; the ``"push"`` baseline then chases).

Sensing. ``sensing="random"``: the world's own random draws (the sensing model's noise and
dropouts). ``sensing="worst"``: :class:`WorstCaseNoise`, in-bound worst-case draws — at every
sensing update the disc noise sits at its full radius and the Gaussian noise at its clip, both
pointing *away* from the sensing vehicle's front point (the estimate appears as far as the
model allows, so the shield reacts late), and every sample that the model allows to be lost is
lost (held for ``max_dropout_time``, or for ever when it is ``None`` and ``dropout_prob > 0``).
The delay and the quantisation are not random and stay as they are. ``sensing="searched"``:
the same full errors and dropouts, but the direction of each error is searched — one angle per
world, sensing vehicle and entity (:class:`WorstCaseNoise` with an array), CE variables beside
the knots — since "away" is not always the worst (turned sideways, an error turns the law's
repulsion). Every estimate stays within the model's bound Δ
(:meth:`~unicycle_env.sensing.SensingModel.error_bound`, tested).

Seeding. One ``np.random.default_rng(seed)`` drives the CE; the world's generator is
``np.random.default_rng([seed, 1])`` (unused by ``sensing="worst"`` and ``"searched"``). The
same arguments give the same result, on either backend (numba or numpy).

Units: margins and distances [m], times, ``control_dt`` and ``horizon`` [s]; actions and knots
are dimensionless in ``[-1, 1]``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.actions import disc_to_square
from unicycle_env.params import VehicleParams
from unicycle_env.safety.avoidance import RULES
from unicycle_env.safety.base import is_no_filter, make_filter
from unicycle_env.scenarios import make_scenario
from unicycle_env.scenarios.base import Scenario
from unicycle_env.sensing import SensingModel
from unicycle_env.world import SensingNoise, SensingView, StepDraws, World, kernels, who_shields

from ._args import make_parser, run_cli
from .rollout import bounded_steps

if TYPE_CHECKING:
    from unicycle_env.safety.base import ShieldSpec
    from unicycle_env.scenarios.base import ScenarioFamily

__all__ = ["ACTION_TYPES", "SENSING", "INTERPOLATIONS", "CONTROLLED", "BASELINES",
           "SPEED_LIMITS", "AdversaryResult",
           "WorstCaseNoise", "search", "evaluate_knots", "baseline", "run_cases",
           "pursuit_scenario",
           "markdown", "main"]

ACTION_TYPES = ("acceleration", "wheel_torque")
SENSING = ("worst", "searched", "random")
INTERPOLATIONS = ("constant", "linear")
CONTROLLED = ("first", "all", "pursuers")
BASELINES = ("tracking", "random", "zero", "push")
SPEED_LIMITS = ("world", "lemma21")
PUSH_ANGLES = (0.0, math.pi / 4, -math.pi / 4, math.pi / 2, -math.pi / 2)
"""The directions [rad] of the worst-case errors, from straight away, that every search's push
baseline tries (:class:`WorstCaseNoise`'s ``angle``): the full error in five directions."""
ANGLE_INIT_STD = math.pi / 2
"""Initial standard deviation [rad] of the searched error directions (``sensing="searched"``),
around "straight away" (0)."""
LEMMA21_TOLERANCE = 1e-9
"""Relative slack [-] on Lemma 2.1's bounds |v| <= F/k, |ω| <= tau_max/k for
``speed_limit="lemma21"`` (they hold exactly under the bounded law and ``k·dt <= 1``)."""

_NONE3, _NONE4 = np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 2))  # a noise source that is off


# --- the worst-case sensing noise -----------------------------------------------------------
class WorstCaseNoise(SensingNoise):
    """The in-bound worst case of the sensing errors (``sensing="worst"``), as a world's noise
    (:mod:`unicycle_env.world.noise`): at every sensing update, from its geometry (the front
    points after the move and the delayed centres of the slots the vehicles measure), so the
    world draws it between two compiled calls and both backends see the same draws.

    * disc noise ``u = 1`` (full radius), its angle (``turn``, a fraction of the turn from −π)
      the direction from the front point ``z_i`` to the entity's delayed centre (the estimate
      moves away from ``z_i``);
    * Gaussian pair = that unit direction times ``noise_clip`` (standard deviations), so the
      truncated noise has norm ``noise_clip·noise_std``, pointing away as well;
    * dropout draw 0: every sample that may be lost is lost (the world refreshes it when the
      hold reaches ``max_dropout_time``, and always on entering range).

    A zero direction (the front point on the centre) takes ``[1, 0]``. The generator is not
    read. ``angle`` [rad] turns that direction (0: straight away; ±π/2: sideways, which turns
    the law's repulsion by the largest angle Lemma 4.1 allows): the errors keep their full
    norm, so the estimate stays within Δ in every direction. One number turns every error
    alike; a ``(worlds, vehicles, entities)`` array gives each sensing vehicle its own angle per
    entity and world (``sensing="searched"``: the search chooses them, one per neighbour).
    """

    def __init__(self, angle: float | ArrayLike = 0.0) -> None:
        self.angle: float | np.ndarray = _angle_array(angle, "angle")

    def __repr__(self) -> str:
        a = self.angle
        return (f"WorstCaseNoise(angle={a!r})" if isinstance(a, float)
                else f"WorstCaseNoise(angle=<array {a.shape}>)")

    def _angles(self, view: SensingView) -> np.ndarray:
        """``(n, N, C)`` the angle of each slot's error (an array :attr:`angle`, of the World's
        shape: ``ValueError`` at the first sensing update otherwise)."""
        a = self.angle
        assert isinstance(a, np.ndarray)
        if a.shape != view.world_shape:
            raise ValueError(f"angle has shape {a.shape}; this World needs (worlds, vehicles, "
                             f"entities) = {view.world_shape}")
        return a[view.worlds[:, None, None], np.arange(a.shape[1])[None, :, None],
                 np.maximum(view.entities, 0)]

    def draws(self, rng: np.random.Generator, view: SensingView) -> StepDraws:
        """The worst-case draws of one sensing update (class docstring; ``rng`` unread)."""
        shape = view.shape
        disc, gaussian, dropout = view.sources
        d = view.delayed_centres - view.front_points[:, :, None, :]
        n = np.hypot(d[..., 0], d[..., 1])
        pos = n > 0.0
        safe = np.where(pos, n, 1.0)
        ux = np.where(pos, d[..., 0] / safe, 1.0)
        uy = np.where(pos, d[..., 1] / safe, 0.0)
        if isinstance(self.angle, np.ndarray):
            ang = self._angles(view)
            c, s = np.cos(ang), np.sin(ang)
            ux, uy = c * ux - s * uy, s * ux + c * uy
        elif self.angle:
            c, s = math.cos(self.angle), math.sin(self.angle)
            ux, uy = c * ux - s * uy, s * ux + c * uy
        turn = (np.arctan2(uy, ux) + np.pi) / (2.0 * np.pi)
        u, turn = (np.ones(shape), turn) if disc else (_NONE3, _NONE3)
        if gaussian:
            clip = view.noise_clip[None, :, None]
            gauss = np.stack([ux * clip, uy * clip], axis=-1)
        else:
            gauss = _NONE4
        return StepDraws(u, turn, gauss, np.zeros(shape) if dropout else _NONE3)


def _angle_array(angle: Any, what: str) -> float | np.ndarray:
    """``angle`` as a float or a float64 ``(worlds, vehicles, entities)`` array [rad];
    ``ValueError`` naming ``what`` for anything else (strings, booleans, objects, complex,
    ragged lists, other dimensions, non-finite values)."""
    bad = (f"{what} must be a finite real number or a finite real (worlds, vehicles, entities) "
           "array [rad], got ")
    if isinstance(angle, (str, bytes, bool, np.bool_)):
        raise ValueError(bad + repr(angle))
    try:
        raw = np.asarray(angle)
    except ValueError:  # ragged
        raise ValueError(bad + "a ragged sequence") from None
    if raw.dtype.kind not in "iuf" or raw.ndim not in (0, 3):
        raise ValueError(bad + f"dtype {raw.dtype}, shape {raw.shape}")
    a = raw.astype(float)
    if not np.isfinite(a).all():
        raise ValueError(bad + "non-finite values")
    return float(a) if a.ndim == 0 else a


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles [rad] wrapped into [−π, π)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# --- the result ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AdversaryResult:
    """What :func:`search` found.

    Attributes:
        scenario: the scenario's name; action_type, sensing, interpolation, controlled, rule:
            the options searched with; shield: whether the controlled vehicles' shields were on.
        control_dt: control period [s]; horizon: episode length searched [s].
        min_margin: smallest true margin ``‖z_i − z_e^c‖ − r`` found [m] (< 0: inside).
        violated: some evaluated episode entered an avoidance region (margin < 0).
        contact: some evaluated episode had bodies overlapping.
        worst_time: when the smallest margin occurred [s]; worst_vehicle: which vehicle.
        worst_speed_ratio: in the worst episode up to ``worst_time``, the largest
            ``max(|v|/(F/k), |ω|/(tau_max/k))`` of a judged vehicle [-]; above 1 the vehicle
            had left Lemma 2.1's bounds, so the theorems do not cover the counter-example.
        speed_limit: where episodes ended (see :func:`search`).
        best_knots: the knots of the worst sequence, ``(knots, controlled vehicles, 2)``
            nested tuples in ``[-1, 1]``; controlled_vehicles: their indices.
        iterations: CE iterations run; episodes: episodes evaluated (population × iterations).
        margin_per_iteration: the smallest margin of each iteration's population [m].
        population, elite_count, knots: the budget; seed; init_std: the knots' initial
            standard deviation [-].
        certified: every design of every judged vehicle is certified at this control period
            (:func:`unicycle_env.safety.design.agent_designs` with ``control_dt``) and the scene
            is pairwise (one other vehicle or mover and no obstacles), or has one vehicle among
            obstacles and movers that stay farther apart than Theorem M's spacing D over the
            horizon (:mod:`unicycle_env.safety.neighbours`): the claim under test holds on paper.
            allow_unsafe_period: the world's period check was lifted.
        seconds: wall time of the search [s] (not part of the determinism).
        push_margin: the smallest margin of the ``"push"`` baseline [m] (the controlled
            vehicles driven at full input toward their nearest estimate), run with the same
            options and, with ``sensing="worst"``, the errors turned by each angle of
            :data:`PUSH_ANGLES` (push_angle: the worst one [rad]): the search's result is the
            smaller of the two (``min(min_margin, push_margin)``; :func:`run_cases` reports it
            as ``found``).
        best_angles: with ``sensing="searched"``, the error directions of the worst episode,
            ``(vehicles, entities)`` nested tuples [rad] from straight away (a vehicle's angle
            for each entity it senses; :func:`evaluate_knots` replays them); else ``()``.
    """

    scenario: str
    action_type: str
    sensing: str
    shield: bool
    control_dt: float
    horizon: float
    min_margin: float
    violated: bool
    contact: bool
    worst_time: float
    worst_vehicle: int
    worst_speed_ratio: float
    speed_limit: str
    best_knots: tuple
    controlled_vehicles: tuple[int, ...]
    iterations: int
    episodes: int
    margin_per_iteration: tuple[float, ...]
    population: int
    elite_count: int
    knots: int
    interpolation: str
    controlled: str
    rule: str
    seed: int
    init_std: float
    certified: bool
    allow_unsafe_period: bool
    seconds: float = 0.0
    push_margin: float = math.inf
    push_angle: float = 0.0
    best_angles: tuple = ()

    @property
    def knots_array(self) -> np.ndarray:
        """:attr:`best_knots` as an array ``(knots, controlled vehicles, 2)``."""
        return np.asarray(self.best_knots, dtype=float)

    def to_dict(self) -> dict:
        """A JSON-ready dict (tuples become lists)."""
        d = dataclasses.asdict(self)
        d["best_knots"] = self.knots_array.tolist()
        d["controlled_vehicles"] = list(self.controlled_vehicles)
        d["margin_per_iteration"] = list(self.margin_per_iteration)
        return d


# --- argument checks -------------------------------------------------------------------------
def _int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _number(name: str, value: Any, *, lo: float = 0.0, hi: float = math.inf,
            lo_open: bool = True, hi_open: bool = False, unit: str = "") -> float:
    ok = (isinstance(value, (int, float, np.floating, np.integer))
          and not isinstance(value, bool) and math.isfinite(value))
    ok = ok and (value > lo if lo_open else value >= lo) and (value < hi if hi_open
                                                                else value <= hi)
    if not ok:
        left, right = ("(" if lo_open else "["), (")" if hi_open else "]")
        hi_s = "inf" if hi == math.inf else f"{hi:g}"
        raise ValueError(f"{name} must be a finite number in {left}{lo:g}, {hi_s}{right}"
                         f"{' [' + unit + ']' if unit else ''}, got {value!r}")
    return float(value)


def _choice(name: str, value: Any, allowed: Sequence[str]) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {tuple(allowed)}, got {value!r}")
    return value


def pursuit_scenario(target: VehicleParams | None = None, *, pursuers: int = 1,
                     speed: float = 0.9, R: float = 1.0, sensing: SensingModel | None = None,
                     duration: float = 40.0) -> Scenario:
    """A shielded vehicle on a circle and ``pursuers`` unshielded vehicles for
    ``controlled="pursuers"``: Theorem 4.1's non-cooperative agents, free to move as the
    adversary likes within their speed bound.

    Each pursuer is the target's vehicle with its torque bound M scaled so that its Lemma 2.1
    speed bound F/k is ``speed``·η of the target (η = mu_bar/k); the target's design assumes
    that bound (``other_speed``, non-cooperative). The pursuers start on a circle of radius
    R + 1 m around the target's start, evenly spaced. ``target`` defaults to the iRobot Create,
    ``sensing`` to a delay of 0.1 s and disc noise of 0.02 m.
    """
    from unicycle_env.params import PRESETS
    from unicycle_env.scenarios.base import AgentSpec
    from unicycle_env.scenarios.generators import feasible_omega
    from unicycle_env.trajectories import Circle, SetPoint

    p = PRESETS["irobot-create"] if target is None else target
    pursuers = _int("pursuers", pursuers, 1)
    speed = _number("speed", speed, hi=1.0, unit="-")
    R = _number("R", R, unit="m")
    sensing = SensingModel(delay=0.1, noise_radius=0.02) if sensing is None else sensing
    eta = float(p.eta)
    chaser = dataclasses.replace(p, M=float(p.M) * speed * eta / float(p.v_max))
    G, radius = 0.3 * float(p.mu_bar), 1.5
    w = feasible_omega(radius, p, G, 0.8)
    L = float(p.L)
    agents = [AgentSpec(params=p, reference=Circle(radius, w), initial_state=(
        radius, -L, math.pi / 2, 0.0, 0.0), G=G, R=R, sensing=sensing,
        other_speed=float(chaser.v_max), mode="noncooperative")]
    for j in range(pursuers):
        a = 2 * math.pi * j / pursuers
        x, y = radius + (R + 1.0) * math.cos(a), (R + 1.0) * math.sin(a)
        agents.append(AgentSpec(params=chaser, reference=SetPoint((x, y)),
                                initial_state=(x, y, a + math.pi, 0.0, 0.0), G=0.3 * float(
                                    chaser.mu_bar), R=R, sensing=sensing, shield=False))
    return Scenario(f"pursuit-{pursuers}", tuple(agents), duration=duration,
                    arena=radius + R + 4.0)


def _fixed_scenario(scenario: str | ScenarioFamily, seed: int) -> Scenario:
    """A fixed :class:`Scenario`: names go through ``make_scenario``; a generator is sampled
    once with ``default_rng([seed, 2])`` so that every world plays the same episode."""
    if isinstance(scenario, str):
        scenario = make_scenario(scenario)
    if isinstance(scenario, Scenario):
        return scenario
    if not hasattr(scenario, "sample"):
        raise ValueError("scenario must be a scenario name, a Scenario or a generator with "
                         f"sample(rng), got {type(scenario).__name__}")
    ep = scenario.sample(np.random.default_rng([seed, 2]))
    if not isinstance(ep, Scenario):
        raise ValueError(f"scenario.sample(rng) must return a Scenario, got {type(ep).__name__}")
    return ep


@dataclasses.dataclass
class _Setup:
    """The validated options and the schedule of one search."""

    scenario: Scenario
    action_type: str
    control_dt: float
    horizon: float
    steps: int
    knots: int
    interpolation: str
    sensing: str
    shield: bool
    controlled: str
    rule: str
    substeps: int
    seed: int
    allow_unsafe_period: bool
    speed_limit: str
    safety_filter: ShieldSpec = "avoidance"

    def world(self, n: int, angle: float | np.ndarray = 0.0) -> World:
        return World(self.scenario, n, control_dt=self.control_dt, substeps=self.substeps,
                     rule=self.rule, allow_unsafe_period=self.allow_unsafe_period,
                     shield=self.safety_filter,
                     noise=WorstCaseNoise(angle) if self.sensing != "random" else None)

    def flags(self, w: World,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(ctrl, torque, shield, background, judged)`` for world ``w``."""
        N = w.N
        ctrl = np.zeros(N, bool)
        if self.controlled == "first":
            ctrl[0] = True
        elif self.controlled == "pursuers":  # the vehicles without a shield of their own
            ctrl = ~np.asarray(w.shielded_agents, bool)
        else:
            ctrl[:] = True
        torque = ctrl & (self.action_type == "wheel_torque")
        if self.controlled == "pursuers":  # they attack unshielded; the others defend
            shield = np.asarray(w.shielded_agents, bool) & (not is_no_filter(w.filter))
        else:  # who shields: the rule of every entry point (unicycle_env.world.shielding),
            # the controlled vehicles' filters on or off
            shield = who_shields(w.shielded_agents, w.filter, ctrl).flags(self.shield)
        background = ~ctrl
        judged = shield if self.controlled == "pursuers" else ctrl | shield
        return ctrl, torque, shield, background, judged

    def schedule(self):
        """Per control step ``(j0, j1, f)``: the action is ``(1 − f)·knot[j0] + f·knot[j1]``."""
        t = np.arange(self.steps) * self.control_dt
        K = self.knots
        if self.interpolation == "constant":
            j0 = np.minimum(np.floor(t / self.horizon * K + 1e-9).astype(int), K - 1)
            return j0, j0, np.zeros(self.steps)
        x = np.clip(t / self.horizon * (K - 1), 0.0, K - 1)
        j0 = np.minimum(np.floor(x).astype(int), K - 2)
        return j0, j0 + 1, x - j0


def _setup(scenario: str | ScenarioFamily, *, action_type: str, control_dt: float, knots: int,
           horizon: float | None, sensing: str, seed: int, rule: str, shield: bool,
           interpolation: str, controlled: str, substeps: int, allow_unsafe_period: bool,
           speed_limit: str, safety_filter: ShieldSpec = "avoidance") -> _Setup:
    _choice("action_type", action_type, ACTION_TYPES)
    _choice("sensing", sensing, SENSING)
    _choice("rule", rule, RULES)
    _choice("interpolation", interpolation, INTERPOLATIONS)
    _choice("controlled", controlled, CONTROLLED)
    _choice("speed_limit", speed_limit, SPEED_LIMITS)
    control_dt = _number("control_dt", control_dt, unit="s")
    seed = _int("seed", seed, 0)
    substeps = _int("substeps", substeps, 1)
    knots = _int("knots", knots, 2 if interpolation == "linear" else 1)
    for name, flag in (("shield", shield), ("allow_unsafe_period", allow_unsafe_period)):
        if not isinstance(flag, (bool, np.bool_)):
            raise ValueError(f"{name} must be True or False, got {flag!r}")
    make_filter(safety_filter)  # a known name or an instance
    sc = _fixed_scenario(scenario, seed)
    if horizon is None:
        horizon = float(sc.duration)
    horizon = _number("horizon", horizon, hi=float(sc.duration), unit="s")
    if horizon < control_dt:
        raise ValueError(f"horizon must be at least one control period ({control_dt:g} s), got "
                         f"{horizon:g} s")
    steps = max(1, int(math.ceil(bounded_steps(horizon / control_dt, horizon, control_dt)
                                 - 1e-9)))
    return _Setup(sc, action_type, control_dt, horizon, steps, knots, interpolation, sensing,
                  bool(shield), controlled, rule, substeps, seed, bool(allow_unsafe_period),
                  speed_limit, safety_filter)


# --- rollouts --------------------------------------------------------------------------------
def _rollout(setup: _Setup, w: World, knots: np.ndarray | None, rng: np.random.Generator, *,
             policy: str = "knots", act_rng: Any = None) -> dict[str, np.ndarray]:
    """Play one episode in each of the ``w.B`` worlds.

    ``knots``: ``(B, K, C, 2)`` (``policy="knots"``); ``policy="tracking"`` drives the
    controlled vehicles by law (10) too, ``"random"`` by uniform random actions from
    ``act_rng`` each control period, ``"zero"`` by zero actions, ``"push"`` by the full input
    toward the nearest estimate the world's sensing gives them (the nearest true centre while
    nothing is sensed), in accelerations. Returns per world the smallest judged margin [m],
    when [s] and for which vehicle, contact and violation flags.
    """
    ctrl, torque, shield, background, judged = setup.flags(w)
    if policy == "tracking":
        background = np.ones(w.N, bool)
        torque = np.zeros(w.N, bool)
    if policy == "push":
        torque = np.zeros(w.N, bool)
    switches = w.switches(torque=torque, shielded=shield, background=background)
    B = w.B
    w.reset(rng)
    diag = w.idle_output()
    margin0 = np.where(judged[None], diag["margin"], np.inf).min(axis=1)
    best = margin0.copy()
    when = np.zeros(B)
    who = np.where(judged[None], diag["margin"], np.inf).argmin(axis=1)
    contact = np.any(diag["contact"] & judged[None], axis=1)
    alive = np.ones(B, bool)
    v_lim = np.broadcast_to(np.asarray(w.params.v_max, float), (w.N,))[judged]
    w_lim = np.broadcast_to(np.asarray(w.params.omega_max, float), (w.N,))[judged]
    peak = _speed_ratio(w.state[:, judged], v_lim, w_lim)
    peak_at_best = peak.copy()
    action = np.zeros((B, w.N, 2))
    j0, j1, frac = setup.schedule()
    ci = np.flatnonzero(ctrl)
    lemma = setup.speed_limit == "lemma21"
    for s in range(setup.steps):
        if policy == "knots":
            f = frac[s]
            assert knots is not None  # (given with policy="knots")
            a = knots[:, j0[s]] if f == 0.0 else (1.0 - f) * knots[:, j0[s]] + f * knots[:, j1[s]]
            action[:, ci] = a
        elif policy == "random":
            action[:, ci] = act_rng.uniform(-1.0, 1.0, (B, len(ci), 2))
        elif policy == "push":
            action[:, ci] = _push(w, ci)
        out = w.step(action, rng, switches=switches)
        ratio = _speed_ratio(w.state[:, judged], v_lim, w_lim)
        if lemma:  # a state beyond Lemma 2.1's bounds ends the episode before it counts
            alive &= ratio <= 1.0 + LEMMA21_TOLERANCE
        peak = np.where(alive, np.maximum(peak, ratio), peak)
        m = np.where(judged[None], out["margin"], np.inf)
        mm = m.min(axis=1)
        better = alive & (mm < best)
        if better.any():
            best = np.where(better, mm, best)
            when = np.where(better, (s + 1) * setup.control_dt, when)
            who = np.where(better, m.argmin(axis=1), who)
            peak_at_best = np.where(better, peak, peak_at_best)
        contact |= alive & np.any(out["contact"] & judged[None], axis=1)
        alive &= ~(np.any(out["out_of_arena"], axis=1) | np.any(out["overspeed"], axis=1))
        if not alive.any():
            break
    return {"margin": best, "time": when, "vehicle": who, "contact": contact,
            "speed_ratio": peak_at_best}


def _push(w: World, ci: np.ndarray) -> np.ndarray:
    """``(B, C, 2)`` acceleration actions of the vehicles ``ci``: the full input toward the
    nearest sensed estimate, else toward the nearest true entity centre."""
    z = w.front_points()[:, ci]  # (B, C, 2)
    rel = w.est[:, ci] - z[:, :, None]  # (B, C, slots, 2)
    d = np.where(w.sensed[:, ci], np.hypot(rel[..., 0], rel[..., 1]), np.inf)
    j = d.argmin(axis=-1)
    toward = np.take_along_axis(rel, j[..., None, None], axis=-2)[..., 0, :]
    centres = w.hist[:, w.ptr]  # (B, E, 2): the true centres, the vehicles' own excluded
    true = centres[:, None] - z[:, :, None]
    dt = np.hypot(true[..., 0], true[..., 1])
    dt[:, np.arange(len(ci)), ci] = np.inf
    nearest = np.take_along_axis(true, dt.argmin(axis=-1)[..., None, None], axis=-2)[..., 0, :]
    target = np.where(np.isfinite(d.min(axis=-1))[..., None], toward, nearest)
    n = np.hypot(target[..., 0], target[..., 1])[..., None]
    return disc_to_square(target / np.maximum(n, 1e-12))


def _speed_ratio(state: np.ndarray, v_lim: np.ndarray, w_lim: np.ndarray) -> np.ndarray:
    """``(B,)`` largest ``max(|v|/(F/k), |ω|/(tau_max/k))`` over the vehicles of ``state``."""
    if state.shape[1] == 0:
        return np.zeros(state.shape[0])
    r = np.maximum(np.abs(state[..., 3]) / v_lim, np.abs(state[..., 4]) / w_lim)
    return r.max(axis=1)


def evaluate_knots(scenario: str | ScenarioFamily, sequence: ArrayLike,
                   angles: ArrayLike | None = None, **options: Any) -> dict:
    """Replay knot sequences ``sequence`` of shape ``(K, C, 2)`` or ``(P, K, C, 2)`` (K knots,
    C controlled vehicles; e.g. :attr:`AdversaryResult.best_knots`) with the options of
    :func:`search` (``action_type``, ``control_dt``, ``horizon``, ``sensing``, ``seed``,
    ``rule``, ``shield``, ``interpolation``, ``controlled``, ``substeps``; K is the sequence's).
    ``angles``: with ``sensing="searched"`` (and only then), the error directions [rad],
    ``(N, E)`` for every sequence (:attr:`AdversaryResult.best_angles`) or ``(P, N, E)``.

    Returns ``{"margin": (P,) [m], "time": (P,) [s], "vehicle": (P,), "contact": (P,),
    "speed_ratio": (P,) [-]}`` (the speed ratio as :attr:`AdversaryResult.worst_speed_ratio`).
    """
    x = np.asarray(sequence, dtype=float)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 2 or "knots" in options:
        raise ValueError("sequence must have shape (knots, controlled vehicles, 2) or "
                         f"(P, knots, controlled vehicles, 2), got {np.shape(sequence)} (the "
                         "number of knots is the sequence's, not an option)")
    setup = _setup(scenario, **_options({**options, "knots": x.shape[1]}))
    w = setup.world(x.shape[0])
    given = angles is not None and np.size(np.asarray(angles, dtype=object)) > 0
    if setup.sensing == "searched":
        if not given:
            raise ValueError("angles are needed with sensing='searched' (the searched error "
                             "directions: AdversaryResult.best_angles)")
        shape = (w.N, w.E)
        try:
            a = np.asarray(angles)
        except ValueError:  # ragged
            a = np.zeros(0)
        if a.shape == shape:
            a = np.broadcast_to(a, (w.B,) + shape)
        if a.shape != (w.B,) + shape:
            raise ValueError(f"angles must have shape {shape} or {(w.B,) + shape} [rad], got "
                             f"{a.shape if a.size else 'a ragged or empty sequence'}")
        w.set_noise(WorstCaseNoise(_angle_array(np.array(a), "angles")))
    elif given:  # (a result of another sensing has best_angles == ())
        raise ValueError(f"angles are only for sensing='searched', got sensing="
                         f"{setup.sensing!r}")
    C = int(np.count_nonzero(setup.flags(w)[0]))
    if x.shape[2] != C:
        raise ValueError(f"sequence must have {C} controlled vehicle(s) on its third-last "
                         f"axis, got shape {np.shape(sequence)}")
    with _numba_threads(1):
        return _rollout(setup, w, np.clip(x, -1.0, 1.0), np.random.default_rng([setup.seed, 1]))


def baseline(scenario: str | ScenarioFamily, policy: str = "tracking", *, episodes: int = 1,
             **options: Any) -> dict:
    """The margin without the adversary: the controlled vehicles driven by the analytic law
    (10) (``"tracking"``), uniform random actions every control period (``"random"``), or zero
    actions (``"zero"``), with the same options as :func:`search`.

    Returns ``{"policy", "episodes", "min_margin" [m], "violated", "contact"}``.
    """
    _choice("policy", policy, BASELINES)
    episodes = _int("episodes", episodes, 1)
    setup = _setup(scenario, **_options(options))
    w = setup.world(episodes)
    with _numba_threads(1):
        r = _rollout(setup, w, None, np.random.default_rng([setup.seed, 1]), policy=policy,
                     act_rng=np.random.default_rng([setup.seed, 3]))
    return {"policy": policy, "episodes": episodes, "min_margin": float(r["margin"].min()),
            "violated": bool(np.any(r["margin"] < 0)), "contact": bool(np.any(r["contact"]))}


_SETUP_DEFAULTS = dict(action_type="acceleration", control_dt=0.02, knots=12, horizon=None,
                       sensing="worst", seed=0, rule="most_urgent", shield=True,
                       interpolation="constant", controlled="first", substeps=4,
                       allow_unsafe_period=False, speed_limit="world",
                       safety_filter="avoidance")


def _options(options: Mapping) -> dict:
    unknown = sorted(set(options) - set(_SETUP_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown}; allowed: {', '.join(_SETUP_DEFAULTS)}")
    return {**_SETUP_DEFAULTS, **options}


# --- the search ------------------------------------------------------------------------------
def search(scenario: str | ScenarioFamily, *, action_type: str = "acceleration",
           control_dt: float = 0.02,
           population: int = 64, iterations: int = 10, elite: float = 0.125, knots: int = 12,
           horizon: float | None = None, sensing: str = "worst", seed: int = 0,
           rule: str = "most_urgent", shield: bool = True, interpolation: str = "constant",
           controlled: str = "first", smoothing: float = 0.7, init_std: float | None = None,
           min_std: float = 0.002, substeps: int = 4, threads: int | None = 1,
           allow_unsafe_period: bool = False, speed_limit: str = "world",
           safety_filter: ShieldSpec = "avoidance",
           progress: Callable[[dict], None] | None = None) -> AdversaryResult:
    """Cross-entropy search for the action sequence of smallest margin (module docstring).

    Args:
        scenario: a scenario name (``make_scenario``), a fixed :class:`Scenario`, or a
            generator (sampled once from ``default_rng([seed, 2])``).
        action_type: ``"acceleration"`` or ``"wheel_torque"`` (the controlled vehicles').
        control_dt: control period [s].
        population: P sequences per iteration (>= 2), one batched world of P episodes.
        iterations: CE iterations I (>= 1).
        elite: fraction of the population refitting the distribution, in (0, 1]
            (at least one sequence).
        knots: K knot values per vehicle and action axis (>= 1; >= 2 for linear).
        horizon: episode length searched [s], in (0, scenario duration]; default the duration.
        sensing: ``"worst"`` (in-bound worst case, :class:`WorstCaseNoise`, every error
            pointing away), ``"searched"`` (the same full errors, their directions searched:
            one angle per world, sensing vehicle and entity, a CE variable beside the knots,
            starting around "away" with :data:`ANGLE_INIT_STD`) or ``"random"``.
        seed: integer >= 0 (the CE's ``default_rng(seed)``, the world's ``default_rng([seed,
            1])``).
        rule: the shield's composition rule (:data:`unicycle_env.safety.avoidance.RULES`).
        shield: the controlled vehicles' shields on (the claim under test) or off (to show the
            search finds violations when there is no shield).
        safety_filter: the filter of the shielding vehicles
            (:func:`unicycle_env.safety.base.make_filter`: a registered name or an instance; default
            the paper's law).
        interpolation: ``"constant"`` (piecewise-constant) or ``"linear"``.
        controlled: ``"first"`` (vehicle 0; the others run law (10)), ``"all"``, or
            ``"pursuers"``: the scenario's vehicles without a shield are driven, unshielded,
            and only the shielded ones (running law (10) under their shields) are judged — the
            non-cooperative entities of Theorem 4.1 choosing their motion
            (:func:`pursuit_scenario`).
        smoothing: weight of the elite fit in the update, in (0, 1] [-].
        init_std: initial standard deviation of the knots (> 0) [-]; default 1.0 for
            accelerations and 0.05 for wheel torques: open-loop torques integrate without
            damping (a knot of 0.05 held for 1 s already adds about 0.4 m/s on the iRobot
            Create, whose speed limit is 2·F/k ≈ 0.5 m/s), so the torque search starts near
            zero. min_std: the floor of the standard deviation (>= 0) [-].
        substeps: RK4 steps per control period (>= 1).
        threads: numba threads for the search (restored afterwards; ``None`` leaves numba's
            setting). Default 1: the compiled step of a few hundred worlds takes about 0.1 ms,
            so the fork-join of a parallel step costs more than it saves, and on a loaded
            machine a parallel step waits for a descheduled thread (measured 4-7x slower).
        allow_unsafe_period: lift the world's refusal of a shield at ``k·control_dt > 1``
            (:class:`WorstCaseNoise`); the result's ``certified`` is then False.
        speed_limit: ``"world"``: an episode ends where the world's over-speed flag ends it
            (``|v| > 2·F/k`` or ``|ω| > 2·tau_max/k``, the envs' termination); ``"lemma21"``:
            it ends, before the step counts, when a judged vehicle leaves Lemma 2.1's bounds
            ``|v| <= F/k``, ``|ω| <= tau_max/k`` — the adversary must stay inside the
            theorems' assumptions (raw wheel torques outside the detection region can leave
            them: (1) has no friction and the shield acts only within R).
        progress: called after every iteration with ``{"iteration", "iterations",
            "min_margin", "iteration_margin", "episodes", "seconds"}``.

    Raises:
        ValueError: an argument out of range, naming it and what is allowed.
    """
    t0 = time.perf_counter()
    setup = _setup(scenario, action_type=action_type, control_dt=control_dt, knots=knots,
                   horizon=horizon, sensing=sensing, seed=seed, rule=rule, shield=shield,
                   interpolation=interpolation, controlled=controlled, substeps=substeps,
                   allow_unsafe_period=allow_unsafe_period, speed_limit=speed_limit,
                   safety_filter=safety_filter)
    P = _int("population", population, 2)
    iterations = _int("iterations", iterations, 1)
    elite = _number("elite", elite, hi=1.0)
    smoothing = _number("smoothing", smoothing, hi=1.0)
    if init_std is None:
        init_std = 1.0 if setup.action_type == "acceleration" else 0.05
    init_std = _number("init_std", init_std)
    if threads is not None:
        threads = _int("threads", threads, 1)
    min_std = _number("min_std", min_std, lo_open=False)
    if progress is not None and not callable(progress):
        raise ValueError(f"progress must be None or a callable, got {progress!r}")
    n_elite = max(1, int(round(elite * P)))
    with _numba_threads(threads):
        return _search(setup, P, iterations, n_elite, smoothing, init_std, min_std, progress,
                       t0)


@contextlib.contextmanager
def _numba_threads(n: int | None) -> Iterator[None]:
    numba = kernels.numba
    if n is None or numba is None or not kernels.enabled():
        yield
        return
    old = numba.get_num_threads()
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined, unused-ignore]
    try:
        yield
    finally:
        numba.set_num_threads(old)


def _search(setup: _Setup, P: int, iterations: int, n_elite: int, smoothing: float,
            init_std: float, min_std: float, progress: Callable[[dict], None] | None,
            t0: float) -> AdversaryResult:
    ce_rng = np.random.default_rng(setup.seed)
    world_rng = np.random.default_rng([setup.seed, 1])
    w = setup.world(P)
    ctrl = setup.flags(w)[0]
    shape = (setup.knots, int(np.count_nonzero(ctrl)), 2)
    mean, std = np.zeros(shape), np.full(shape, init_std)
    searched = setup.sensing == "searched"
    a_shape = (w.N, w.E)  # one error direction per sensing vehicle and entity
    a_mean, a_std = np.zeros(a_shape), np.full(a_shape, ANGLE_INIT_STD)
    noise = WorstCaseNoise(np.zeros((P,) + a_shape))
    if searched:
        w.set_noise(noise)
    best_a: np.ndarray | None = None
    best_x: np.ndarray | None = None
    best: dict[str, Any] = {"margin": math.inf, "time": 0.0, "vehicle": 0, "speed": 0.0}
    violated = contact = False
    per_iter: list[float] = []
    for it in range(iterations):
        x = np.clip(mean + std * ce_rng.standard_normal((P,) + shape), -1.0, 1.0)
        if best_x is not None:
            x[0] = best_x
        if searched:  # (drawn after the knots: "worst" draws the same knots as before)
            ang = _wrap(a_mean + a_std * ce_rng.standard_normal((P,) + a_shape))
            ang[1] = 0.0  # every error straight away, with the best knots: never below "worst"'s
            if best_x is not None:  # candidate with those knots
                x[1] = best_x
            if best_a is not None:
                ang[0] = best_a
            noise.angle = ang
        r = _rollout(setup, w, x, world_rng)
        margins = r["margin"]
        violated |= bool(np.any(margins < 0))
        contact |= bool(np.any(r["contact"]))
        order = np.argsort(margins, kind="stable")
        i = int(order[0])
        per_iter.append(float(margins[i]))
        if margins[i] < best["margin"] or best_x is None:
            best_x = x[i].copy()
            if searched:
                best_a = ang[i].copy()
            best = {"margin": float(margins[i]), "time": float(r["time"][i]),
                    "vehicle": int(r["vehicle"][i]), "speed": float(r["speed_ratio"][i])}
        el = x[order[:n_elite]]
        mean = smoothing * el.mean(axis=0) + (1.0 - smoothing) * mean
        std = np.maximum(smoothing * el.std(axis=0) + (1.0 - smoothing) * std, min_std)
        if searched:  # circular statistics: elites at ±(π − ε) average to π, not to 0
            ael = ang[order[:n_elite]]
            m_el = np.arctan2(np.sin(ael).mean(axis=0), np.cos(ael).mean(axis=0))
            s_el = np.sqrt((_wrap(ael - m_el) ** 2).mean(axis=0))
            a_mean = np.arctan2(smoothing * np.sin(m_el) + (1.0 - smoothing) * np.sin(a_mean),
                                smoothing * np.cos(m_el) + (1.0 - smoothing) * np.cos(a_mean))
            a_std = np.maximum(smoothing * s_el + (1.0 - smoothing) * a_std, min_std)
        if progress is not None:
            progress({"iteration": it + 1, "iterations": iterations,
                      "min_margin": best["margin"], "iteration_margin": per_iter[-1],
                      "episodes": P * (it + 1), "seconds": time.perf_counter() - t0})
    assert best_x is not None  # (iterations >= 1)
    push_margin, push_angle = math.inf, 0.0
    for angle in PUSH_ANGLES if setup.sensing != "random" else (0.0,):
        push = _rollout(setup, setup.world(1, angle), None,
                        np.random.default_rng([setup.seed, 1]), policy="push")
        violated |= bool(push["margin"][0] < 0)
        contact |= bool(push["contact"][0])
        if push["margin"][0] < push_margin:
            push_margin, push_angle = float(push["margin"][0]), angle
    return AdversaryResult(
        scenario=setup.scenario.name, action_type=setup.action_type, sensing=setup.sensing,
        shield=setup.shield, control_dt=setup.control_dt, horizon=setup.horizon,
        min_margin=best["margin"], violated=violated, contact=contact,
        worst_time=best["time"], worst_vehicle=best["vehicle"],
        worst_speed_ratio=best["speed"], speed_limit=setup.speed_limit,
        best_knots=tuple(tuple(tuple(float(v) for v in a) for a in k) for k in best_x),
        controlled_vehicles=tuple(int(i) for i in np.flatnonzero(ctrl)),
        iterations=iterations, episodes=P * iterations, margin_per_iteration=tuple(per_iter),
        population=P, elite_count=n_elite, knots=setup.knots, interpolation=setup.interpolation,
        controlled=setup.controlled, rule=setup.rule, seed=setup.seed, init_std=init_std,
        certified=_certified(w, setup), allow_unsafe_period=setup.allow_unsafe_period,
        seconds=time.perf_counter() - t0, push_margin=push_margin, push_angle=push_angle,
        best_angles=() if best_a is None else tuple(tuple(float(v) for v in row)
                                                    for row in best_a))


def _certified(w: World, setup: _Setup) -> bool:
    judged = setup.flags(w)[4]
    designs = all(d.certificate is not None and d.certificate.certified
                  for i in np.flatnonzero(judged) for d in w.designs[i].values())
    if setup.controlled == "pursuers" and setup.action_type == "wheel_torque":
        return False  # raw torques without a shield: no speed bound, so no η_j^c holds
    others = w.N + w.P + w.M - 1  # every entity but the vehicle itself
    if others <= 1:
        return designs
    if w.N > 1:  # other vehicles move as they please: only a pair is certified
        return designs and others == 1
    return designs and _spaced(w, setup)


def _spaced(w: World, setup: _Setup) -> bool:
    """The obstacles and movers stay farther apart than Theorem M's D over the horizon (sampled
    at the control period; the movers' Lissajous paths are known), so condition (S) holds."""
    from unicycle_env.safety.neighbours import neighbour_certificate

    D = max(neighbour_certificate(w.designs[0], setup.rule).separation.values())
    t = np.arange(setup.steps + 1) * setup.control_dt
    tracks = [np.broadcast_to(np.asarray(o.center, float), (len(t), 2))
              for o in setup.scenario.obstacles]
    tracks += [np.asarray(m.path(t)[0], float) for m in setup.scenario.movers]
    x = np.stack(tracks, axis=1)  # (T, entities, 2)
    for a in range(x.shape[1]):
        for b in range(a + 1, x.shape[1]):
            if np.hypot(*(x[:, a] - x[:, b]).T).min() <= D:
                return False
    return True


# --- a report over named cases ---------------------------------------------------------------
def run_cases(cases: Mapping[str, Mapping] | Iterable[tuple[str, Mapping]], *,
              progress: Callable[[str, dict], None] | None = None,
              **budget: Any) -> list[dict]:
    """Run :func:`search` over named cases for a report.

    Args:
        cases: ``{name: options}`` or ``[(name, options), ...]``; each ``options`` holds the
            keyword arguments of :func:`search` for that case, ``scenario`` included (a name,
            a :class:`Scenario`, or a generator).
        progress: called as ``progress(name, info)`` after every iteration (``info`` as in
            :func:`search`).
        **budget: keyword arguments of :func:`search` shared by every case (``population``,
            ``iterations``, ``knots``, ``seed``, …); a case's own options override them.

    Returns:
        One dict per case: ``{"case": name, **AdversaryResult.to_dict(), "found"}`` (``found``:
        the smaller of the search's and the push baseline's margins [m]); a case whose
        options are refused (``ValueError``, e.g. a control period the world does not allow)
        gives ``{"case": name, "error": message}``.
    """
    items = list(cases.items()) if isinstance(cases, Mapping) else list(cases)
    rows = []
    for name, options in items:
        opts = {**budget, **dict(options)}
        if "scenario" not in opts:
            raise ValueError(f"case {name!r} has no 'scenario'")
        scenario = opts.pop("scenario")
        cb = None if progress is None else (lambda info, n=name: progress(n, info))
        try:
            res = search(scenario, progress=cb, **opts)
        except ValueError as exc:
            rows.append({"case": name, "error": str(exc)})
            continue
        rows.append({"case": name, **res.to_dict(),
                     "found": min(res.min_margin, res.push_margin)})
    return rows


def markdown(rows: Sequence[dict]) -> str:
    """A markdown table of :func:`run_cases` rows."""
    head = ("| case | action | dt [s] | horizon [s] | sensing | shield | certified | "
            "speed limit | min margin [m] | push [m] | speed ratio | violated | contact | "
            "episodes | time [s] |\n" + "|---" * 15 + "|\n")
    body = []
    for r in rows:
        if "error" in r:
            body.append(f"| {r['case']} | refused: {r['error']} |" + " |" * 13)
            continue
        body.append(f"| {r['case']} | {r['action_type']} | {r['control_dt']:g} | "
                    f"{r['horizon']:g} | {r['sensing']} | {'on' if r['shield'] else 'off'} | "
                    f"{'yes' if r['certified'] else 'no'} | {r['speed_limit']} | "
                    f"{r['min_margin']:+.4f} | {r['push_margin']:+.4f} | "
                    f"{r['worst_speed_ratio']:.2f} | "
                    f"{'yes' if r['violated'] else 'no'} | "
                    f"{'yes' if r['contact'] else 'no'} | {r['episodes']} | "
                    f"{r['seconds']:.1f} |")
    return head + "\n".join(body) + "\n"


# --- command line ----------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None,
         prog: str = "python -m unicycle_env.train.adversary") -> int:
    """``python -m unicycle_env.train.adversary``: one search per (action type, control period);
    prints a markdown table (``--json``: the rows)."""
    p = make_parser(prog, __doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper-example1", help="scenario name")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="generator option of the scenario (e.g. n_agents=3), repeatable")
    p.add_argument("--action-type", nargs="+", default=["acceleration", "wheel_torque"],
                   choices=ACTION_TYPES, help="action types to search")
    p.add_argument("--control-dt", nargs="+", type=float, default=[0.02],
                   help="control periods [s]")
    p.add_argument("--population", type=int, default=128, help="population per iteration")
    p.add_argument("--iterations", type=int, default=15, help="CE iterations")
    p.add_argument("--elite", type=float, default=0.125, help="elite fraction (0, 1]")
    p.add_argument("--knots", type=int, default=12, help="knots per vehicle and axis")
    p.add_argument("--horizon", type=float, default=None, help="episode length [s]")
    p.add_argument("--sensing", default="worst", choices=SENSING, help="sensing errors")
    p.add_argument("--interpolation", default="constant", choices=INTERPOLATIONS,
                   help="knot interpolation")
    p.add_argument("--controlled", default="first", choices=CONTROLLED,
                   help="vehicles the adversary drives")
    p.add_argument("--rule", default="most_urgent", choices=RULES, help="composition rule")
    p.add_argument("--no-shield", action="store_true", help="controlled vehicles unshielded")
    p.add_argument("--init-std", type=float, default=None,
                   help="initial std of the knots (default 1 for accelerations, 0.05 for "
                        "wheel torques)")
    p.add_argument("--threads", type=int, default=1, help="numba threads")
    p.add_argument("--speed-limit", default="world", choices=SPEED_LIMITS,
                   help="episode end: the world's over-speed flag, or Lemma 2.1's bounds")
    p.add_argument("--allow-unsafe-period", action="store_true",
                   help="lift the world's refusal of a shield at k·control_dt > 1 (to measure "
                        "what it prevents)")
    p.add_argument("--seed", type=int, default=0, help="seed")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    args = p.parse_args(argv)

    def run() -> int:
        from ._args import parse_assignments

        # The budget is checked before any search: a bad value is exit 2 with one line, not
        # a table of refused rows (a period the world refuses stays a row: it is a finding).
        _int("--population", args.population, 2)
        _int("--iterations", args.iterations, 1)
        _int("--knots", args.knots, 1)
        _int("--threads", args.threads, 1)
        _int("--seed", args.seed, 0)
        _number("--elite", args.elite, hi=1.0)
        for dt in args.control_dt:
            _number("--control-dt", dt)
        if args.horizon is not None:
            _number("--horizon", args.horizon)
        if args.init_std is not None:
            _number("--init-std", args.init_std)
        scen_opts = parse_assignments(args.option, "--option")
        scenario = make_scenario(args.scenario, **scen_opts)
        cases = {f"{args.scenario} {a} dt={dt:g}": {"scenario": scenario, "action_type": a,
                                                     "control_dt": dt}
                 for a in args.action_type for dt in args.control_dt}

        from .progress import Progress

        names = list(cases)
        bar = Progress("adversary", len(cases) * args.iterations, unit="iterations",
                       enabled=not args.quiet)

        def show(name, info):
            # iterations of the cases before this one (a refused case counts as searched)
            bar.set_note(f"{name}: min margin {info['min_margin']:+.5f} m")
            bar.update_to(names.index(name) * args.iterations + info["iteration"])

        with bar:
            rows = run_cases(cases, progress=show, population=args.population,
                             iterations=args.iterations, elite=args.elite, knots=args.knots,
                             horizon=args.horizon, sensing=args.sensing,
                             interpolation=args.interpolation, controlled=args.controlled,
                             rule=args.rule, shield=not args.no_shield, seed=args.seed,
                             init_std=args.init_std, threads=args.threads,
                             allow_unsafe_period=args.allow_unsafe_period,
                             speed_limit=args.speed_limit)
            bar.update_to(bar.total)
        print(json.dumps(rows, indent=1) if args.json else markdown(rows), end="")
        if all("error" in r for r in rows):  # nothing searched: not a clean result
            raise ValueError(f"every case was refused, nothing was searched (first: "
                             f"{rows[0]['error']})")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
