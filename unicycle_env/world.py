"""The batched world: B independent worlds × N vehicles, M static obstacles, P scripted movers.

Every environment of the package (single-agent, multi-agent, vector) is a view of a
:class:`World`. All per-step work is array work over ``(B, N, ...)``; the physics is
:mod:`unicycle_env.dynamics`, the shield :mod:`safety.avoidance`, the tracking law
:mod:`agents.tracking` — nothing here re-implements an equation.

Entities. Each vehicle senses the *entities* ``e = 0 … E−1``: the N vehicles (itself excluded),
then the M obstacles, then the P movers. Distances are measured as in the paper, from the
sensing vehicle's front point ``z_i`` to the entity's centre ``z_e^c`` (notes §5).

Sensing (Assumption 4.2). At every control instant vehicle i receives, for each entity within
its detection radius ``R_i`` (true distance, the region D_ij of the paper), an estimate
``ẑ_e = z_e^c(t − T_i) + noise``, quantised, possibly lost (dropout: the last estimate is held).
Entities out of range are not measured and their track is dropped, so the first sample after
an entity enters range is always received. Random numbers are drawn for every pair each step
(:meth:`_draws`), so the generator's stream does not depend on the geometry.
The delay uses linear interpolation in a history buffer of past centres, so the delay error is
bounded by ``T_i ·`` (speed bound) exactly as in (24). The shield uses only these estimates.

Time. Control runs at ``1/control_dt`` (default 50 Hz); wheel torques are held over the control
period (zero-order hold) and (1) is integrated by RK4 with ``substeps`` steps (default 4);
states agree to 1e-6 between 1 and 8 substeps over 10 s (tested).

Backends. With numba installed the integrator and the shield run compiled
(:mod:`unicycle_env._accel`) from the same elementwise functions; ``UNICYCLE_BACKEND=numpy``
forces the numpy path. The two agree bit for bit on the tested rollouts.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import warnings
from collections.abc import Mapping

import numpy as np

from agents.tracking import tracking_law
from safety.avoidance import RULES, UNSAFE_RULES, clip_to_disc, disc_scale, shielded_input
from safety.design import AvoidanceDesign, agent_designs, check_control_period, max_control_dt

from . import dynamics as dyn
from .actions import acceleration_action, disc_to_square, square_to_disc
from .params import VehicleParams
from .rewards import REWARD_TERMS, reward_terms
from .scenarios import make_scenario
from .scenarios.base import Scenario
from .trajectories import lissajous

__all__ = ["RewardWeights", "World", "STATIC", "MOVING", "MAX_SUBSTEPS", "MAX_WORLD_BYTES",
           "world_bytes"]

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


class World:
    """B worlds of one scenario family, stepped together.

    Args:
        scenario: a :class:`~unicycle_env.scenarios.Scenario` or a generator with ``sample``.
        n_worlds: B (an int >= 1; the arrays must fit :data:`MAX_WORLD_BYTES`).
        control_dt: control period [s] (> 0).
        substeps: RK4 steps per control period (an int in ``[1, MAX_SUBSTEPS]``).
        shield: per-vehicle avoidance switch, ``(N,)`` bools; ``None`` takes the scenario's.
        rule: composition rule for several sensed entities, see :data:`safety.avoidance.RULES`.
        reward_weights: :class:`RewardWeights`, a dict of some of its names (see
            :meth:`RewardWeights.coerce`) or None (the defaults).

    Wrong types raise ``TypeError``, wrong values ``ValueError``, each naming the argument.
    The structure (N, M, P, vehicle parameters, designs, sensing) is fixed at construction from
    ``scenario.sample(default_rng(0))``; every reset samples a new episode of the same shape.
    """

    def __init__(self, scenario, n_worlds: int = 1, *, control_dt: float = 0.02,
                 substeps: int = 4, shield=None, rule: str = "most_urgent",
                 reward_weights: RewardWeights | None = None):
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
        self.weights = RewardWeights.coerce(reward_weights)
        self.params: VehicleParams = VehicleParams.stack([a.params for a in tpl.agents])
        p = self.params
        self.k, self.mu_bar, self.L = p.k, p.mu_bar, p.L
        self.G = np.array([a.G for a in tpl.agents])
        self.kappa = np.array([a.kappa for a in tpl.agents])
        default_shield = np.array([a.shield for a in tpl.agents])
        self.shield = default_shield if shield is None else np.asarray(shield, dtype=bool)
        if self.shield.shape != (self.N,):
            raise ValueError(f"shield must be {self.N} booleans, got shape {self.shield.shape}")

        # Entities and their kinds.
        self.kind = np.array([MOVING] * self.N + [STATIC] * self.M + [MOVING] * self.P)
        self.diam = np.concatenate([np.asarray(p.d, dtype=float),
                                    [o.diameter for o in tpl.obstacles],
                                    [m.diameter for m in tpl.movers]])
        self.not_self = np.ones((self.N, self.E), dtype=bool)
        self.not_self[np.arange(self.N), np.arange(self.N)] = False

        # Designs: per vehicle and kind, broadcast to (N, E) gain tables.
        self.designs: list[dict[str, AvoidanceDesign]] = agent_designs(tpl, self.dt)
        # Sampled data: a shield needs k·control_dt <= 1 (safety.design, Lemma 2.1 under the
        # torque hold); checked here for the scenario's shields and at every step for others.
        self._period_ok = np.atleast_1d(self.dt <= max_control_dt(self.params) * (1 + 1e-12))
        self._all_periods_ok = bool(self._period_ok.all())
        self._warned = False  # the unsafe-rule warning, once per world
        self.check_shield_period(self.shield)
        names = {STATIC: "static", MOVING: "moving"}
        table = {key: np.zeros((self.N, self.E)) for key in ("r", "R", "h", "K_a", "Delta")}
        for i, ds in enumerate(self.designs):
            fallback = next(iter(ds.values()))  # for pairs that never occur (itself)
            for e in range(self.E):
                d = ds.get(names[self.kind[e]], fallback)
                for key in table:
                    table[key][i, e] = getattr(d, key)
        self.gain_r, self.gain_R, self.gain_h = table["r"], table["R"], table["h"]
        self.gain_K, self.Delta = table["K_a"], table["Delta"]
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

    def check_shield_period(self, on) -> None:
        """``ValueError`` when a vehicle switched on in ``on`` (``(N,)`` or ``(B, N)``) cannot
        shield at this control period (``k·control_dt > 1``, :func:`safety.design.
        check_control_period`); a ``UserWarning`` (once) when shields are on under an unsafe
        composition rule with several entities (:data:`safety.avoidance.UNSAFE_RULES`)."""
        on = np.asarray(on, dtype=bool)
        flags = on.any(axis=0) if on.ndim == 2 else on
        if self.rule in UNSAFE_RULES and self.E - 1 >= 2 and flags.any() and not self._warned:
            self._warned = True
            warnings.warn(
                f"rule={self.rule!r} is unsafe when a vehicle senses several entities (their "
                "gradients cancel; measured on crossing N = 8: 98.8 % of episodes inside the "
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

    def _packed(self) -> dict[str, np.ndarray]:
        """Per-vehicle constants as contiguous tables for the compiled step (built once)."""
        if getattr(self, "_pack", None) is None:
            p = self.params
            n = np.ones(self.N)
            cols = [p.rho, p.m, p.l, p.J, p.M, p.k, p.L, p.mu_bar, self.G, self.kappa, p.d,
                    SPEED_LIMIT_FACTOR * p.v_max, SPEED_LIMIT_FACTOR * p.omega_max]
            self._pack = {
                "vp": np.ascontiguousarray(np.stack([np.asarray(c, float) * n for c in cols],
                                                    axis=-1)),
                "sens": np.ascontiguousarray(np.stack(
                    [self.noise_radius, self.noise_std, self.noise_clip, self.quant,
                     self.dropout, self.R], axis=-1).astype(float)),
                "lag_lo": np.ascontiguousarray(self._lag_lo, dtype=np.int64),
                "lag_frac": np.ascontiguousarray(self._lag_frac, dtype=float),
                "max_drops": np.ascontiguousarray(self.max_drops, dtype=np.int64),
                "obst": self.obstacles,
                "weights": np.array([self.weights.tracking, self.weights.effort,
                                     self.weights.safety, self.weights.contact], dtype=float)}
            pk = self._pack
            from ._accel import RULE_IDS

            pk["static"] = (pk["lag_lo"], pk["lag_frac"], pk["sens"], pk["max_drops"],
                            self.gain_r, self.gain_R, self.gain_h, self.gain_K, self.not_self,
                            self.diam, RULE_IDS[self.rule], self.dt, self.substeps,
                            float(self.bounds["arena"]))
        return self._pack

    def reset(self, rng: np.random.Generator, worlds=None) -> None:
        """Sample new episodes for ``worlds`` (indices; default all) from ``rng``.

        Raises:
            TypeError: ``rng`` is not a ``numpy.random.Generator``, or ``worlds`` is not None
                or integer indices. ValueError: an index outside ``[0, n_worlds)``.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator (numpy.random.default_rng("
                            f"seed)), got {rng!r} ({type(rng).__name__})")
        idx = np.arange(self.B) if worlds is None else np.atleast_1d(np.asarray(worlds))
        if idx.size and (idx.dtype.kind not in "iu" or idx.ndim != 1):
            raise TypeError(f"worlds must be None or 1-D integer indices in [0, {self.B}), got "
                            f"dtype {idx.dtype} and shape {idx.shape}")
        idx = idx.astype(np.intp)
        if idx.size and (idx.min() < 0 or idx.max() >= self.B):
            raise ValueError(f"worlds must be indices in [0, {self.B}), got {idx.tolist()}")
        for b in idx:
            ep = self.family.sample(rng)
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
        u, ang = ((rng.random(shape), rng.uniform(-np.pi, np.pi, shape)) if src[0]
                  else (_NONE3, _NONE3))
        gauss = rng.standard_normal(shape + (2,)) if src[1] else _NONE4
        drop = rng.random(shape) if src[2] else _NONE3
        return u, ang, gauss, drop

    def _sense(self, rng: np.random.Generator, idx, z=None, pos=None, draws=None) -> None:
        from .sensing import clip_norm_terms, disc_noise_terms, quantize_terms

        u, ang, gauss, drop = self._draws(rng, len(idx)) if draws is None else draws
        dist = np.linalg.norm(self.true_offsets(z, pos)[idx], axis=-1)
        sensed = (dist <= self.R[None, :, None]) & self.not_self[None]
        meas = self._delayed_positions(idx)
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

    def shield_inputs(self, u_nominal: np.ndarray, active_agents: np.ndarray):
        """Apply the avoidance law (16) to ``u_nominal`` ``(B, N, 2)`` from the estimates.

        Returns ``(u, active, values)``: the applied input, ``(B, N)`` flags of vehicles whose
        shield acted (switched on and something sensed within R), and ``(B, N, E)`` avoidance
        values. Where ``active`` is False the input is ``u_nominal`` bit for bit.
        """
        rel = self.estimated_offsets()
        mask = self.sensed & active_agents[..., None]
        from . import _accel

        if _accel.enabled():
            return _accel.shield_inputs(u_nominal, rel, mask, self.gain_r, self.gain_R,
                                        self.gain_h, self.mu_bar, self.gain_K, self.rule)
        u, _, values = shielded_input(u_nominal, rel, mask, self.gain_r, self.gain_R,
                                      self.gain_h, self.mu_bar, self.gain_K, self.rule)
        active = np.any(mask & (np.linalg.norm(rel, axis=-1) < self.gain_R), axis=-1)
        return np.where(active[..., None], u, u_nominal), active, values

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
        """The shield on actions: the one implementation behind the world and the wrappers.

        Args:
            action: ``(B, N, 2)`` in ``[-1, 1]``.
            on: ``(N,)`` or ``(B, N)`` switches of the vehicles that shield.
            torque: ``(N,)`` True where actions are wheel torques (default: accelerations).

        The nominal input u^o (:meth:`nominal_inputs`) is bounded to ‖u^o‖ <= mu_bar, shielded
        by (16) from the estimates only (:meth:`shield_inputs`) and mapped back to an action.
        Where the shield does not act (off, or nothing sensed within R, and for torque actions
        a request within ‖u^o‖ <= mu_bar) the action is returned bit for bit. A torque action
        beyond the admissible set is bounded even with nothing in range (``active``): the
        theorems need Lemma 2.1's speed bounds, which raw torques break. A mapped-back torque
        action lies in ``[-1, 1]`` whenever the state obeys Lemma 2.1 (Theorem 5.1); otherwise
        the env's clipping saturates it.

        Returns:
            ``(action, diagnostics)`` with ``u_nominal``, ``u``, ``active`` ``(B, N)``, the
            per-entity avoidance ``values`` ``(B, N, E)`` and ``requested_torques``
            ``(B, N, 2)`` [N m]: the wheel torques the shield asks for where it acts on a
            torque action (NaN elsewhere; ``None`` without torque actions). A request beyond
            ±M is saturated by the env; the world reports it (``saturated``).
        """
        on = np.broadcast_to(np.asarray(on, dtype=bool), (self.B, self.N))
        u_nom, _ = self.nominal_inputs(action, torque)
        u_in = clip_to_disc(u_nom, self.mu_bar)
        u, active, values = self.shield_inputs(u_in, on)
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
        nearest = self.nearest_estimates()
        return out, {"u_nominal": u_nom, "u": np.where(active[..., None], u, u_nom),
                     "active": active, "values": values, "nearest": nearest,
                     "requested_torques": requested}

    def step(self, action: np.ndarray, rng: np.random.Generator, *, torque=None,
             shield=None, background=None) -> dict[str, np.ndarray]:
        """Advance every world by one control period.

        Args:
            action: ``(B, N, 2)``, validated by the caller; clipped here to ``[-1, 1]``.
            rng: the env's generator (sensing noise and dropouts).
            torque: ``(N,)`` bools, True where the action is ``"wheel_torque"`` (``a·M``), else
                ``"acceleration"`` (see :mod:`.actions`); default all acceleration.
            shield: ``(N,)`` or ``(B, N)`` switches; default the world's. Shielding is
                :meth:`shield_actions`, the same function the wrappers of ``safety.shield``
                call.
            background: ``(N,)`` bools, True for vehicles whose action is replaced by the
                analytic law's (:meth:`tracking_actions`) — the envs' non-learning vehicles.

        Returns:
            Per-vehicle arrays of the step: the measurements of :meth:`_diagnostics`, and
            ``u_nominal``, ``u``, ``shield_active``, ``saturated`` (True whenever a requested
            torque exceeded ±M, the shield's request on a torque action included),
            ``torques`` (applied, within ±M), ``requested_torques`` (before saturation: what
            the action, or the shield where it acts, asked for), ``avoidance_values``.

        Raises:
            ValueError: a wrong shape, a non-finite action, or a shield switched on for a
                vehicle whose ``k·control_dt > 1``. FloatingPointError: a non-finite state.
        """
        on = self.shield if shield is None else shield
        if np.shape(action) != (self.B, self.N, 2):
            raise ValueError(f"action must have shape {(self.B, self.N, 2)} (worlds, vehicles, "
                             f"2), got {np.shape(action)}")
        if np.shape(on) not in ((self.N,), (self.B, self.N)):
            raise ValueError(f"shield must have shape {(self.N,)} or {(self.B, self.N)}, got "
                             f"{np.shape(on)}")
        for name, flags in (("shield", on), ("torque", torque), ("background", background)):
            if flags is not None and np.asarray(flags).dtype != bool:
                raise TypeError(f"{name} must be booleans (numpy bool array), got dtype "
                                f"{np.asarray(flags).dtype}")
            if name != "shield" and flags is not None and np.shape(flags) != (self.N,):
                raise ValueError(f"{name} must have shape {(self.N,)}, got {np.shape(flags)}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        action = np.asarray(action)
        if action.dtype.kind not in "fiu":
            raise ValueError(f"action must be an array of real numbers, got dtype {action.dtype}")
        if not np.isfinite(action).all():
            b, i = np.argwhere(~np.isfinite(action).all(axis=-1))[0]
            raise ValueError(f"action must be finite: world {b}, vehicle {i} has "
                             f"{action[b, i].tolist()}")
        if not self._all_periods_ok:
            self.check_shield_period(on)
        from . import _accel

        if background is not None and np.any(background):  # they act in accelerations
            bg = np.asarray(background, dtype=bool)
            torque = None if torque is None else np.asarray(torque, dtype=bool) & ~bg
        else:
            bg = None
        if _accel.enabled():
            tq = np.zeros(self.N, bool) if torque is None else np.asarray(torque, bool)
            out = _accel.world_step(self, action, self._draws(rng, self.B), tq, on,
                                    np.zeros(self.N, bool) if bg is None else bg)
            self._check_state()
            return out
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
        self._sense(rng, np.arange(self.B), z, pos, self._draws(rng, self.B))
        out = self._diagnostics(z, pos)
        if diag is None:
            diag = {"u_nominal": u_nom, "u": u_nom, "active": np.zeros((self.B, self.N), bool),
                    "values": np.zeros((self.B, self.N, self.E)), "nearest": nearest}
        out.update(u_nominal=diag["u_nominal"], u=u_nom, shield_active=diag["active"],
                   saturated=saturated, torques=applied, requested_torques=requested,
                   avoidance_values=diag["values"],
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
        overspeed = ((np.abs(self.state[..., 3]) > SPEED_LIMIT_FACTOR * self.params.v_max)
                     | (np.abs(self.state[..., 4]) > SPEED_LIMIT_FACTOR * self.params.omega_max))
        return {"min_distance": dist.min(axis=-1),
                "margin": (dist - self.gain_r[None]).min(axis=-1),
                "tracking_error": track, "cost": cost, "contact": contact,
                "out_of_arena": out_of_arena, "overspeed": overspeed}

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
