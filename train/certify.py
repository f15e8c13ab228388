"""``unicycle certify``: the safety claim tested at scale, inside the theorems' assumptions and
outside them.

Inside. ``--episodes`` randomised episodes (default 10,000) over ``--vehicles`` random vehicle
types (default 50). A type draws physical parameters from :data:`RANGES`, a sensing model
(delay, disc noise, quantisation, refreshed every control period), a detection radius R, and
either two static obstacles or one non-cooperative mover slower than its η_i; the automatic
design of :mod:`unicycle_env.safety.design` must **certify** it (Theorem 4.1), or the type is
redrawn (the count is reported). Each episode of a type draws a reference circle (Theorem 3.1
feasible), places the obstacles near it (never two within 2R of each other, so at most one is sensed
at a time, as the theorems assume) or sends the mover across it, and starts the vehicle on its
reference outside every detection region. The analytic law (10) drives (``--policy
tracking-resolve``: with the deadlock resolution of :mod:`unicycle_env.agents.resolve` above it),
the shield is on.
Each type also draws its control period, log-uniform in [:data:`MIN_CONTROL_DT`, 1/k] (1/k is
the hold bound of :mod:`unicycle_env.safety.design`), and is kept only if its design is certified at
that period, the sampled-data conditions included; the report breaks the episodes down by
``k·control_dt`` (the control-period sweep).
Expected: no entry into an avoidance region (true ‖z_i − z_j^c‖ < r) and requested wheel
torques within ±M, in every episode. The report gives the smallest margin and where.

Outside. The same kind of episodes with: Δ under-estimated by 25 %, 50 % and 100 % (the design
assumes a sensing model with smaller errors than the true one), dropouts (p = 0.5, unbounded
holds) the design ignores, a delay 0.5 s beyond the design's, a mover at 1.5 η_i where the
design assumes 0.9 η_i, a control period in [1/(2k), 1/k] for types certified at 50 Hz (within
the hold bound, mostly beyond their sampled-data certificate), and several neighbours at once
(``crossing`` with N = 3 … 8, all cooperative) under every composition rule of
:data:`unicycle_env.safety.avoidance.RULES` (the rule sweep; ``saturated_sum`` is the documented
unsafe one). Violation and collision rates with Wilson 95 % intervals; nothing is tuned away.

Swarm (``--goals-episodes``, default 0: skipped). Episodes of ``goals`` with
``--goals-agents`` vehicles (default 128) at its default density and horizon (GCBF+'s protocol,
:mod:`unicycle_env.scenarios.goals`), every vehicle shielded, ``most_urgent``, 50 Hz, the nominal
layer of ``--policy``, in units of :data:`GOALS_UNIT` episodes (one batched world, one checkpoint
entry, one Ray task). ``goals``' random obstacles may overlap, so no episode lies inside Theorem
M's spacing lemma as a whole; the theorem covers a vehicle while the world's run-time check of
its condition (S) holds. Each vehicle is therefore judged on its own. The claim: no vehicle
enters an avoidance region at a period with no flag at or before it (``unflagged_violation``),
bounded by Wilson 95 % per episode (an episode's vehicles share one world: they are not
independent trials). The report also gives, per N, the vehicles never flagged over the episode
(``uncertified_time`` 0), their violations and smallest margin, and for all vehicles those in
violation or collision and the share of time flagged.

Filters (``--shield``). The claim tested is that of the safety filter the shielding vehicles run
(default ``avoidance``, the paper's law; ``--shield NAME`` any registered filter, ``--plugin
FILE`` to register one). A comma list (``--shield avoidance,none,NAME``) runs the whole campaign
once per filter on the same episodes, into ``DIR/<filter>/`` each, and writes
``DIR/filters.json`` and ``DIR/filters.md`` comparing them.

Adversarial (``--adversarial``). The cross-entropy adversary of :mod:`unicycle_env.train.adversary`
searches open-loop action sequences (both action types) under in-bound worst-case sensing errors for
the smallest margin, on the cases of :func:`adversarial_cases`; inside the certified
assumptions it must find none below zero.

Outputs (atomic): ``DIR/certify.json`` (``{"inside": {"episodes", "violations", "collisions",
"min_margin", "peak_torque_ratio", "metrics", ...}, "outside": [{"case", "episodes",
"violation_rate", "collision_rate", "ci95", "metrics"}], "neighbours": [...], "goals": [{"agents",
"episodes", "vehicles", "unflagged_violations", "episodes_unflagged", "episodes_unflagged_ci95",
"inside_vehicles", "inside_violations", ...}], "metric_definitions"}``), ``DIR/certify.md``,
``DIR/certify.png``. The claim's counts come from the metrics of :mod:`unicycle_env.train.metrics`
(``violation``, ``collision``, ``min_margin``, ``peak_torque_ratio``, ``intervention_rate``), each
episode's vehicles combined by the metric's rule; ``"metrics"`` holds every registered metric
summarised over the case's episodes (value, 95 % interval, n; as ``unicycle eval``), and the report
tables those with ``table=True``. An interrupted run resumes from ``DIR/checkpoint.json`` with the
same options: finished units (one vehicle type of one case, or :data:`GOALS_UNIT` swarm episodes)
are neither lost nor counted twice. The checkpoint and ``certify.json`` record the options
(``"command"``, ``"args"``) and a sha256 of their content: a checkpoint edited by hand or damaged,
or one of other options, is an error, never merged. ``--out`` is checked before any work (a
writable folder, or one that can be created, holding no other run's outputs); ``--overwrite``
deletes an earlier run's outputs there and starts over. Errors are one line on stderr with exit
status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from unicycle_env.agents.named import RESOLVED_POLICIES
from unicycle_env.agents.registry import NAMED_POLICIES, check_policy, policy_path
from unicycle_env.params import VehicleParams
from unicycle_env.safety.avoidance import RULES, UNSAFE_RULES
from unicycle_env.safety.base import make_filter
from unicycle_env.safety.design import agent_designs, max_control_dt
from unicycle_env.safety.neighbours import neighbour_certificate
from unicycle_env.scenarios import AgentSpec, Mover, Obstacle, Scenario, make_scenario
from unicycle_env.scenarios.generators import feasible_omega
from unicycle_env.sensing import SensingModel
from unicycle_env.trajectories import Circle, Lissajous, SetPoint

from ._args import (
    MAX_DURATION,
    add_dataclass_options,
    check_minimums,
    make_parser,
    parse_into,
    run_cli,
)
from .distributed import WHERE, check_ray_options, ray_field, run_units, workers_field
from .figures import MAX_WIDTH, pyplot, save_png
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
from .metrics import definitions, episode_values, metrics, select_metrics
from .plugins import (
    SHIELD_HELP,
    canonical_plugins,
    load_plugins,
    parse_shields,
    plugin_field,
    plugin_fingerprints,
)
from .progress import Counter, Progress
from .stats import summarise as summarise_values
from .stats import wilson

__all__ = ["RANGES", "CertifyArgs", "SafetyFamily", "random_family", "certify", "main"]

RANGES = {"m": (2.0, 4.0), "l": (0.2, 0.3), "rho": (0.025, 0.04), "J": (0.04, 0.1),
          "M": (0.2, 0.5)}
"""Physical parameters of the random vehicles [kg, m, m, kg m^2, N m]; k is drawn in
``[0.8, 1.5]·sqrt(3 tau_max)`` (η = mu_bar/k is largest at k = sqrt(3 tau_max)); d = 0.33 m."""
CONTROL_DT = 0.02
"""Control period of the crossing cases [s] (the envs' default)."""
MIN_CONTROL_DT = 0.005
"""Shortest control period a random vehicle type draws [s]; the longest is its ``1/k``."""
DURATION = 40.0
CROSSING_N = (3, 4, 5, 6, 7, 8)
SEVERAL = ("cluster", "converging", "boxed")
"""The kinds of episodes with several entities met at once (:class:`SafetyFamily`)."""
NEIGHBOURS = (2, 3, 4)
"""The numbers m of entities met at once of the several-neighbour campaign."""


@dataclasses.dataclass(frozen=True)
class SafetyFamily:
    """Episodes of one vehicle type: a random reference circle with obstacles near it, or a
    mover crossing it (see the module docstring).

    Attributes:
        vehicle: physical parameters; sensing: the true sensing; assumed: the design's.
        R: detection radius [m]; kind: ``"static"`` or ``"mover"``.
        mover_speed: the mover's true speed bound [m/s]; design_speed: the one the design
            assumes [m/s] (equal inside the assumptions).
        G: tracking bound [m/s^2]; duration [s]; control_dt: the control period [s] (the
            design is certified at it, sampled-data conditions included).
        neighbours: m, the entities met at once by the kinds of several (:data:`SEVERAL`):
            ``"cluster"`` (m static discs), ``"converging"`` (m movers closing in on one point
            of the reference in phase), ``"boxed"`` (parked movers and discs in turn), on a
            regular m-gon around a point of the reference, all within R of it.
        spacing: D [m] of Theorem M (:func:`unicycle_env.safety.neighbours.separation`, the
            largest over the kinds' pairs); the m-gon's sides lie in ``[1.02, 1.3]·D``, so
            condition (S) holds by the spacing lemma.
    """

    vehicle: VehicleParams
    sensing: SensingModel
    assumed: SensingModel
    R: float
    kind: str
    mover_speed: float = 0.0
    design_speed: float = 0.0
    G_fraction: float = 0.3
    duration: float = DURATION
    name: str = "certify"
    control_dt: float = CONTROL_DT
    neighbours: int = 1
    spacing: float = 0.0

    def _several(self, rng: np.random.Generator, centre: np.ndarray,
                 t_at: float) -> tuple[tuple[Obstacle, ...], tuple[Mover, ...]]:
        """The m entities of a kind of several around ``centre`` [m], met at ``t_at`` [s]."""
        m = self.neighbours
        side = self.spacing * float(rng.uniform(1.02, self.side_max() / self.spacing))
        rho = side / (2 * math.sin(math.pi / m))
        rot = float(rng.uniform(-np.pi, np.pi))
        units = [np.array([math.cos(rot + 2 * math.pi * k / m),
                           math.sin(rot + 2 * math.pi * k / m)]) for k in range(m)]
        vertex = [(float(c[0]), float(c[1])) for c in (centre + rho * u for u in units)]
        if self.kind == "cluster":
            return tuple(Obstacle(v) for v in vertex), ()
        if self.kind == "boxed":
            return (tuple(Obstacle(v) for v in vertex[::2]),
                    tuple(Mover(SetPoint(v)) for v in vertex[1::2]))
        # converging: each mover on a ray, from rho + 2A to rho and back, at the inner end
        # (the m-gon) when the reference passes the centre
        amp = float(rng.uniform(1.0, 2.0))
        f = self.mover_speed / amp
        ph = -math.pi / 2 - f * t_at
        far = [(float(c[0]), float(c[1])) for c in (centre + (rho + amp) * u for u in units)]
        return (), tuple(Mover(Lissajous(center=c, amp=(amp * float(u[0]), amp * float(u[1])),
                                         freq=(f, f), phase=(ph, ph)))
                         for c, u in zip(far, units, strict=True))

    def side_max(self) -> float:
        """The longest side [m] of the m-gon: 1.3·D, and short enough that the m-gon's
        vertices lie within 0.98 R of its centre (so that all m are sensed there at once)."""
        return min(1.3 * self.spacing, 0.98 * self.R * 2 * math.sin(math.pi / self.neighbours))

    @property
    def G(self) -> float:
        """Tracking bound G = ``G_fraction``·mu_bar [m/s^2]."""
        return self.G_fraction * float(self.vehicle.mu_bar)

    def _radius_range(self) -> tuple[float, float]:
        return (max(1.0, 1.2 * self.R), max(2.0, 2.4 * self.R))

    def bounds(self) -> dict[str, float]:
        """Arena [m] and the largest reference speed [m/s] and acceleration [m/s^2] over the
        radii the family draws."""
        lo, hi = self._radius_range()
        radii = np.linspace(lo, hi, 101)
        w = np.array([feasible_omega(r, self.vehicle, self.G, 0.8) for r in radii])
        return {"arena": hi + 2.5, "ref_velocity": float(np.max(radii * w)),
                "ref_acceleration": float(np.max(radii * w**2))}

    def sample(self, rng: np.random.Generator) -> Scenario:
        """One episode from ``rng``: a random circle with its obstacles or mover, drawn again
        until they start outside the detection radius."""
        p = self.vehicle
        lo, hi = self._radius_range()
        for _ in range(1000):
            radius = float(rng.uniform(lo, hi))
            w = feasible_omega(radius, p, self.G, 0.8) * (1 if rng.random() < 0.5 else -1)
            phase = float(rng.uniform(-np.pi, np.pi))
            ref = Circle(radius, w, phase=phase)
            z0 = radius * np.array([math.cos(phase), math.sin(phase)])
            heading = phase + math.copysign(math.pi / 2, w)
            L = float(p.L)
            c0 = z0 - L * np.array([math.cos(heading), math.sin(heading)])
            obstacles: tuple[Obstacle, ...] = ()
            movers: tuple[Mover, ...] = ()
            # Obstacles or the mover's crossing point lie ahead, within the arc the reference
            # covers in the episode, so that most episodes meet them.
            sgn = math.copysign(1.0, w)
            reach = min(5 * np.pi / 3, max(np.pi, 0.8 * abs(w) * self.duration))
            if self.kind in SEVERAL:
                a = phase + sgn * rng.uniform(np.pi / 3, reach)
                centre = radius * np.array([math.cos(a), math.sin(a)])
                t_at = ((a - phase) * sgn) / abs(w)  # when the reference passes there
                obstacles, movers = self._several(rng, centre, t_at)
                pts = np.array([o.center for o in obstacles]
                               + [np.asarray(m.path(0.0)[0]) for m in movers])
                near = float(np.linalg.norm(pts - z0, axis=-1).min())
            elif self.kind == "static":
                ang = phase + sgn * rng.uniform(np.pi / 3, reach, 2)
                rad = radius + rng.uniform(-0.25, 0.25, 2)
                pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=-1)
                if np.linalg.norm(pts[0] - pts[1]) < 2 * self.R + 0.2:
                    continue
                near = np.linalg.norm(pts - z0, axis=-1).min()
                obstacles = tuple(Obstacle(tuple(map(float, q)))  # type: ignore[arg-type]
                                  for q in pts)  # (q: a 2-vector)
            else:
                a = phase + sgn * rng.uniform(np.pi / 3, reach)
                center = radius * np.array([math.cos(a), math.sin(a)])
                psi = rng.uniform(-np.pi, np.pi)
                amp = float(rng.uniform(1.0, 2.0))
                path = Lissajous(center=tuple(center), amp=(amp * math.cos(psi),
                                                            amp * math.sin(psi)),
                                 freq=(self.mover_speed / amp,) * 2,
                                 phase=(float(rng.uniform(-np.pi, np.pi)),) * 2)
                start = np.asarray(path(0.0)[0])
                near = float(np.linalg.norm(start - z0))
                movers = (Mover(path),)
            if near <= self.R + 0.1:
                continue
            agent = AgentSpec(params=p, reference=ref,
                              initial_state=(float(c0[0]), float(c0[1]), heading, 0.0, 0.0),
                              G=self.G, shield=True, R=self.R, sensing=self.sensing,
                              assumed_sensing=self.assumed, other_speed=self.design_speed)
            return Scenario(self.name, (agent,), obstacles, duration=self.duration,
                            movers=movers, arena=hi + 2.5)
        raise ValueError("could not place obstacles or a mover apart from the start; "
                         f"R = {self.R:.3g} m is too large for the circles")


def _crossing_case(n: int, rule: str) -> str:
    return f"crossing_{n}" if rule == "most_urgent" else f"crossing_{n}_{rule}"


def _neighbours_case(m: int) -> str:
    return f"neighbours_{m}"


NEIGHBOUR_TYPES = 6
"""Vehicle types per m of the several-neighbour campaign (two of each kind of
:data:`SEVERAL`)."""
GOALS_UNIT = 16
"""Episodes per unit of the swarm campaign (``--goals-episodes``): one batched world of
``goals``, one checkpointed unit (one Ray task)."""


def _goals_case(n: int) -> str:
    return f"goals_{n}"


def _parse_crossing(case: str) -> tuple[int, str]:
    """``(n, rule)`` of a crossing case name."""
    head, _, rest = case.partition("_")[2].partition("_")
    return int(head), rest or "most_urgent"


def _scaled(s: SensingModel, factor: float) -> SensingModel:
    return dataclasses.replace(s, delay=s.delay * factor, noise_radius=s.noise_radius * factor,
                               quantization=s.quantization * factor,
                               sample_period=s.sample_period * factor)


CASES = {
    "inside": "inside the assumptions (certified designs, sampled data included)",
    "delta_under_25": "Δ under-estimated by 25 %",
    "delta_under_50": "Δ under-estimated by 50 %",
    "delta_under_100": "Δ under-estimated by 100 % (the design assumes exact sensing)",
    "dropouts": "dropouts p = 0.5 with unbounded holds, ignored by the design",
    "delay_beyond": "delay 0.5 s beyond the design's",
    "fast_mover": "mover at 1.5 η_i, the design assumes 0.9 η_i",
    "period_beyond": "control period in [1/(2k), 1/k]: beyond the sampled-data certificate "
                     "of most types, within the hold bound",
    **{_neighbours_case(m): f"{m} entities met at once, spaced beyond Theorem M's D (a cluster "
       "of discs, converging movers, a box of parked movers and discs)" for m in NEIGHBOURS},
    **{_crossing_case(n, rule): f"{n} cooperative vehicles crossing, rule {rule}"
       + (" (unsafe with several neighbours, documented)" if rule in UNSAFE_RULES else "")
       for rule in RULES for n in CROSSING_N},
}


def random_family(rng: np.random.Generator, kind: str, case: str = "inside",
                  max_tries: int = 200, duration: float = DURATION,
                  neighbours: int = 1) -> tuple[SafetyFamily, int]:
    """A vehicle type whose nominal design is certified, perturbed for ``case``; returns the
    family and the number of types redrawn (uncertified, or no room to place the entities).
    A kind of :data:`SEVERAL` meets ``neighbours`` entities at once, spaced beyond Theorem M's
    D of the type's designs (redrawn when its R cannot hold them)."""
    several = kind in SEVERAL
    for tries in range(max_tries):
        v = {k: float(rng.uniform(*r)) for k, r in RANGES.items()}
        tau = v["l"] * v["M"] / (2 * v["J"] * v["rho"])
        v["k"] = float(rng.uniform(0.8, 1.5)) * math.sqrt(3 * tau)
        p = VehicleParams(**v)
        # The world refreshes the estimates every control period; the design charges the hold
        # (unicycle_env.safety.design, Delta_hold), so the sensing model itself has no sample
        # period.
        sensing = SensingModel(delay=float(rng.uniform(0.0, 0.25)),
                               noise_radius=float(rng.uniform(0.0, 0.04)),
                               quantization=float(rng.uniform(0.0, 0.02)))
        limit = float(max_control_dt(p))
        if case == "period_beyond":
            dt = float(rng.uniform(0.5, 1.0)) * limit
        else:  # log-uniform up to the hold bound 1/k; the certificate decides what is kept
            dt = float(np.exp(rng.uniform(np.log(MIN_CONTROL_DT), np.log(limit))))
        R = float(rng.uniform(1.0, 1.5) if several else rng.uniform(0.8, 1.1))
        # fast_mover: the design is certified for the 0.9 η_i it assumes (_perturb).
        frac = 0.9 if case == "fast_mover" else float(rng.uniform(0.3, 0.9))
        speed = frac * float(p.eta) if kind in ("mover", "converging") else 0.0
        nominal = SafetyFamily(p, sensing, sensing, R, kind, speed, speed, duration=duration,
                               control_dt=dt, neighbours=neighbours,
                               spacing=0.5 * R if several else 0.0)  # (a probe's spacing)
        try:
            # period_beyond: the type is certified at the envs' 50 Hz and run slower.
            designs = agent_designs(nominal.sample(np.random.default_rng(0)),
                                    CONTROL_DT if case == "period_beyond" else dt)[0]
        except ValueError:
            continue
        if not all(d.certificate.certified for d in designs.values()):
            continue
        if several:
            D = max(neighbour_certificate(designs).separation.values())
            nominal = dataclasses.replace(nominal, spacing=D)
            if not 1.02 * D < nominal.side_max():
                continue  # R cannot hold m entities at that spacing
        return _perturb(nominal, case, rng), tries
    raise ValueError(f"no certified vehicle type in {max_tries} draws")


def _perturb(f: SafetyFamily, case: str, rng: np.random.Generator) -> SafetyFamily:
    if case.startswith("delta_under_"):
        under = int(case.rsplit("_", 1)[1]) / 100.0
        return dataclasses.replace(f, assumed=_scaled(f.sensing, 1.0 - under))
    if case == "dropouts":
        return dataclasses.replace(f, sensing=dataclasses.replace(f.sensing, dropout_prob=0.5))
    if case == "delay_beyond":
        return dataclasses.replace(f, sensing=dataclasses.replace(f.sensing,
                                                                  delay=f.sensing.delay + 0.5))
    if case == "fast_mover":
        eta = float(f.vehicle.eta)
        return dataclasses.replace(f, mover_speed=1.5 * eta, design_speed=0.9 * eta)
    return f


@dataclasses.dataclass
class CertifyArgs:
    """Options of ``unicycle certify``."""

    episodes: int = dataclasses.field(default=10_000, metadata={
        "help": "episodes inside the assumptions [-]", "min": 1})
    vehicles: int = dataclasses.field(default=50, metadata={
        "help": "random vehicle types inside the assumptions [-]", "min": 1})
    outside_episodes: int = dataclasses.field(default=500, metadata={
        "help": "episodes per case outside the assumptions [-] (0: skip them)", "min": 0})
    neighbour_episodes: int = dataclasses.field(default=3000, metadata={
        "help": "episodes per m = 2, 3, 4 of the several-neighbour campaign inside the "
                "assumptions (Theorem M) [-] (0: skip it)", "min": 0})
    goals_episodes: int = dataclasses.field(default=0, metadata={
        "help": "episodes of the swarm campaign: goals at its default density (GCBF+'s), "
                "each vehicle judged by Theorem M's run-time check (no violation at a period "
                "without a flag at or before it) [-] (0: skip it)", "min": 0})
    goals_agents: int = dataclasses.field(default=128, metadata={
        "help": "vehicles per goals episode of the swarm campaign [-]", "min": 2})
    seed: int = dataclasses.field(default=0, metadata={"help": "seed [-]", "min": 0})
    duration: float = dataclasses.field(default=DURATION, metadata={
        "help": "episode length [s]"})
    out: str = dataclasses.field(default="results/certify", metadata={
        "help": "output folder"})
    quiet: bool = dataclasses.field(default=False, metadata={"help": "no progress line"})
    overwrite: bool = dataclasses.field(default=False, metadata={
        "help": "delete the outputs of an earlier run in --out and start over"})
    adversarial: bool = dataclasses.field(default=False, metadata={
        "help": "add the cross-entropy adversary's cases (unicycle_env.train.adversary): action "
                "sequences and in-bound worst-case sensing errors that minimise the margin"})
    adversary_population: int = dataclasses.field(default=128, metadata={
        "help": "adversary: sequences per CE iteration [-]", "min": 2})
    adversary_iterations: int = dataclasses.field(default=15, metadata={
        "help": "adversary: CE iterations per case [-]", "min": 1})
    adversary_sensing: str = dataclasses.field(default="worst", metadata={
        "help": "adversary: worst-case sensing errors pointing away (worst) or with their "
                "directions searched per neighbour (searched)", "choices": ("worst", "searched")})
    adversary_horizon: float | None = dataclasses.field(default=None, metadata={
        "help": "adversary: episode length searched [s], at most each case's duration "
                "(default: the case's duration)"})
    shield: str = dataclasses.field(default="avoidance", metadata={
        "help": "safety filter(s) whose claim is tested: " + SHIELD_HELP + "; several: one "
                "campaign per filter in DIR/<filter>/ and DIR/filters.md comparing them"})
    policy: str = dataclasses.field(default="tracking", metadata={
        "help": "nominal layer above the shield: tracking (law (10)), tracking-resolve, "
                "tracking-detour or tracking-navigate (law (10) with the deadlock resolution "
                "of unicycle_env.agents.resolve), a trained run folder of any engine, or "
                "resolve:RUN / detour:RUN / navigate:RUN; the theorems hold for any nominal "
                "input within mu_bar, so the claim must not change"})
    plugin: str = plugin_field()
    ray: str | None = ray_field()
    workers: int | None = workers_field()


OUTPUTS = ("checkpoint.json", "certify.json", "certify.md", "certify.png")
"""The files a certify run writes into its ``--out``."""

def _options(args: CertifyArgs) -> dict:
    """The options a run records (and a checkpoint must match): all but where the outputs go
    and how the run is shown or placed; the swarm's only when it runs, so that runs without it
    resume checkpoints written before it existed."""
    skip = ("out", "quiet", "overwrite", *WHERE,
            *(("goals_episodes", "goals_agents") if args.goals_episodes == 0 else ()))
    options = {k: v for k, v in dataclasses.asdict(args).items() if k not in skip}
    options["plugin_sha256"] = plugin_fingerprints(args.plugin)
    return options


def claim(args: CertifyArgs) -> tuple[Path, dict]:
    """``(out, options)``: ``--out`` checked before any work
    (:func:`unicycle_env.train.io.claim_out`)."""
    options = _options(args)
    options["policy_sha256"] = policy_fingerprint(policy_path(args.policy))
    return claim_out(args.out, command="certify", args=options, files=OUTPUTS,
                     overwrite=args.overwrite), options


def adversarial_cases(seed: int) -> list[tuple[str, dict]]:
    """The ``--adversarial`` cases: ``(name, options of unicycle_env.train.adversary.search)``.

    Inside the certified assumptions (the claim: no violation): the paper's Example 1 at the
    envs' 50 Hz and at its longest certified period, with both action types; two random
    certified vehicle types of :func:`random_family` (static obstacles, a mover) at their own
    periods; three with m = 2, 3, 4 entities met at once inside Theorem M (a cluster,
    converging movers, a box); a pursuer at 0.9 η driven by the adversary
    (:func:`~unicycle_env.train.adversary.pursuit_scenario`). Every case also runs the push
    baseline (full input toward the nearest estimate, the errors in five directions); the
    report gives the smaller margin. Outside: three pursuers at once, and Example 1 at
    ``0.8/k``, within the hold bound but beyond its sampled-data certificate.
    """
    from unicycle_env.safety.design import scenario_designs

    ex1 = make_scenario("paper-example1")
    assert isinstance(ex1, Scenario)  # (a fixed scenario)
    (_, d), = scenario_designs(ex1)
    lo, hi = CONTROL_DT, float(max_control_dt(d.vehicle))
    for _ in range(40):  # the longest certified period, by bisection
        mid = 0.5 * (lo + hi)
        (_, dm), = scenario_designs(ex1, mid)
        lo, hi = (mid, hi) if dm.certificate.certified else (lo, mid)
    cases = []
    for action in ("acceleration", "wheel_torque"):
        cases.append((f"inside: Example 1, {action}, 50 Hz",
                      dict(scenario=ex1, action_type=action, control_dt=CONTROL_DT)))
        cases.append((f"inside: Example 1, {action}, longest certified period",
                      dict(scenario=ex1, action_type=action,
                           control_dt=math.floor(lo * 1e6) / 1e6)))
    rng = np.random.default_rng([seed, 99])
    for kind in ("static", "mover"):
        fam, _ = random_family(rng, kind, duration=DURATION)
        cases.append((f"inside: random certified type ({kind}), acceleration",
                      dict(scenario=fam.sample(np.random.default_rng([seed, 98])),
                           action_type="acceleration", control_dt=fam.control_dt)))
    for m, kind in zip(NEIGHBOURS, SEVERAL, strict=True):  # Theorem M: m at once
        fam, _ = random_family(rng, kind, duration=DURATION, neighbours=m)
        cases.append((f"inside: {m} entities at once ({kind}), acceleration",
                      dict(scenario=fam.sample(np.random.default_rng([seed, 97])),
                           action_type="acceleration", control_dt=fam.control_dt)))
    from .adversary import pursuit_scenario

    cases.append(("inside: a pursuer at 0.9 η chasing the vehicle, acceleration",
                  dict(scenario=pursuit_scenario(pursuers=1), action_type="acceleration",
                       control_dt=CONTROL_DT, controlled="pursuers")))
    cases.append(("outside: three pursuers at 0.9 η at once (several vehicles), acceleration",
                  dict(scenario=pursuit_scenario(pursuers=3), action_type="acceleration",
                       control_dt=CONTROL_DT, controlled="pursuers")))
    cases.append(("outside: Example 1, wheel_torque, 0.8/k (beyond its certificate)",
                  dict(scenario=ex1, action_type="wheel_torque",
                       control_dt=0.8 * float(max_control_dt(d.vehicle)))))
    return cases


def _run_adversary(args: CertifyArgs, done: dict, write: Callable[[], None],
                   quiet: bool) -> list[dict]:
    """The adversarial cases, each a checkpointed unit (``adversarial/<j>``)."""
    from .adversary import run_cases

    rows = []
    cases = adversarial_cases(args.seed)
    finished = sum(f"adversarial/{j}" in done for j in range(len(cases)))
    with Progress("certify: adversary", len(cases), finished, enabled=not quiet,
                  unit="cases") as bar:
        for j, (name, opts) in enumerate(cases):
            key = f"adversarial/{j}"
            if key not in done:
                bar.set_note(name)
                opts = {**opts, "sensing": args.adversary_sensing}
                if args.adversary_horizon is not None:  # capped at the case's duration
                    opts = {**opts, "horizon": min(args.adversary_horizon,
                                                   float(opts["scenario"].duration))}
                row, = run_cases([(name, {**opts, "safety_filter": args.shield})],
                                 population=args.adversary_population,
                                 iterations=args.adversary_iterations, seed=args.seed)
                row.pop("knots", None)
                done[key] = {**row, "inside": name.startswith("inside")}
                write()
                bar.advance(1)
            rows.append(done[key])
    return rows


def _units(args: CertifyArgs) -> list[tuple[str, int, int]]:
    """``(case, unit index, episodes)`` in run order. The composition-rule sweep runs only
    for a filter that reads the rule (``SafetyFilter.uses_rule``); others run the crossing
    cases once."""
    sweep = make_filter(args.shield).uses_rule
    units = []
    per, extra = divmod(args.episodes, args.vehicles)
    for t in range(args.vehicles):
        units.append(("inside", t, per + (t < extra)))
    if args.outside_episodes:
        n_types = 5
        per_o, extra_o = divmod(args.outside_episodes, n_types)
        for case in CASES:
            if case == "inside":
                continue
            if case.startswith("crossing_"):
                if sweep or _parse_crossing(case)[1] == "most_urgent":
                    units.append((case, 0, args.outside_episodes))
                continue
            if case.startswith("neighbours_"):
                continue
            units += [(case, t, per_o + (t < extra_o)) for t in range(n_types)]
    if args.neighbour_episodes:
        per_n, extra_n = divmod(args.neighbour_episodes, NEIGHBOUR_TYPES)
        for m in NEIGHBOURS:
            units += [(_neighbours_case(m), t, per_n + (t < extra_n))
                      for t in range(NEIGHBOUR_TYPES)]
    full, rest = divmod(args.goals_episodes, GOALS_UNIT)
    units += [(_goals_case(args.goals_agents), t, GOALS_UNIT if t < full else rest)
              for t in range(full + (rest > 0))]
    return [u for u in units if u[2] > 0]


def _run_unit(case: str, t: int, episodes: int, seed: int, duration: float,
              progress: Progress | None, shield: str = "avoidance",
              policy: str = "tracking") -> dict:
    if case.startswith("goals_"):
        return _goals_unit(case, t, episodes, seed, progress, shield, policy)
    # The crossing cases of one N share their seed, so the rules compare on the same episodes.
    seed_case = (_crossing_case(_parse_crossing(case)[0], "most_urgent")
                 if case.startswith("crossing_") else case)
    case_id = list(CASES).index(seed_case)
    rng = np.random.default_rng([seed, case_id, t])
    rejected = 0
    rule, control_dt = "most_urgent", CONTROL_DT
    if case.startswith("crossing_"):
        n, rule = _parse_crossing(case)
        family = make_scenario("crossing", n_agents=n, duration=duration)
        info = {"kind": "crossing", "rule": rule, "control_dt": control_dt}
    else:
        kind = "static" if t % 2 == 0 else "mover"
        if case == "fast_mover":
            kind = "mover"
        m = int(case.rsplit("_", 1)[1]) if case.startswith("neighbours_") else 1
        if m > 1:
            kind = SEVERAL[t % len(SEVERAL)]
        family, rejected = random_family(rng, kind, "inside" if m > 1 else case,
                                         duration=duration, neighbours=m)
        control_dt = family.control_dt
        designs = agent_designs(family.sample(np.random.default_rng(0)), control_dt)[0]
        info = {"kind": kind, "vehicle": family.vehicle.as_dict(), "R": family.R,
                "sensing": dataclasses.asdict(family.sensing),
                "mover_speed": family.mover_speed, "control_dt": control_dt,
                "k_control_dt": float(family.vehicle.k) * control_dt,
                "certified_at_run": all(d.certificate.certified for d in designs.values()),
                "neighbours": m, "spacing": family.spacing}
    unit_seed = int(np.random.SeedSequence([seed, case_id, t, 1]).generate_state(1)[0])
    with warnings.catch_warnings():
        if rule in UNSAFE_RULES:  # measured on purpose: the report shows the failure
            warnings.filterwarnings("ignore", message=f"rule={rule!r} is unsafe")
        _, per_ep, played = _play_unit(family, policy, shield, episodes, unit_seed,
                                       min(episodes, 256), control_dt, rule, progress,
                                       f"{case}, vehicle type {t + 1}")
    margins = per_ep["min_margin"]
    worst = int(np.argmin(margins))
    return {"case": case, "unit": t, "episodes": len(margins), "rejected_types": rejected,
            "min_margin": float(margins[worst]), "min_margin_episode": worst, **played, **info}


def _play_unit(family: Any, policy: str, shield: str, episodes: int, seed: int, batch: int,
               control_dt: float, rule: str, progress: Progress | None,
               note: str) -> tuple[list[dict], dict[str, list[float]], dict]:
    """The episodes of one unit (:func:`unicycle_env.train.rollout.run_episodes`): their rows,
    every metric per episode (its vehicles combined by the metric's rule: any violation, the
    smallest margin, the largest torque ratio, ...; the claim's counts come from them), and the
    unit's fields common to every case (violating and colliding episodes, episodes where the
    filter acted, the peak torque ratio, the metrics, the most entities one vehicle sensed at
    once, and the steps played: the progress of a unit on Ray)."""
    from .evaluate import make_policy, policy_interface
    from .rollout import run_episodes

    if progress is not None:
        progress.set_note(note)
    count = Counter(progress)
    most = [0]

    def on_step(c: Any, w: Any, running: np.ndarray) -> None:
        most[0] = max(most[0], int(w.sensed.sum(axis=-1).max(initial=0)))

    nominal = make_policy(policy, family, control_dt=control_dt)
    action_type, n_neighbours = policy_interface(nominal, "acceleration")
    rows, _ = run_episodes(family, nominal, action_type=action_type, n_neighbours=n_neighbours,
                           shield=shield, episodes=episodes, seed=seed, batch=batch,
                           control_dt=control_dt, rule=rule, progress=count, on_step=on_step)
    per_ep = {m.name: episode_values(rows, m) for m in metrics()}
    return rows, per_ep, {"violations": int(sum(per_ep["violation"])),
                          "collisions": int(sum(per_ep["collision"])),
                          "exercised": sum(v > 0 for v in per_ep["intervention_rate"]),
                          "peak_torque_ratio": max(per_ep["peak_torque_ratio"]),
                          "metrics": per_ep, "most_sensed": most[0], "steps": count.steps}


def _goals_unit(case: str, t: int, episodes: int, seed: int, progress: Progress | None,
                shield: str, policy: str) -> dict:
    """Unit ``t`` of the swarm campaign: ``episodes`` episodes of ``goals`` with
    ``case``'s N at the default density and horizon, every vehicle shielded (``most_urgent``,
    50 Hz), each judged on its own. ``goals``' layout is outside Theorem M's spacing lemma
    (its obstacles may overlap), so the theorem covers a vehicle only while the world's
    run-time check of (S) holds for it: no vehicle may enter an avoidance region unflagged
    (``unflagged_violation``), and the vehicles never flagged (``uncertified_time`` 0) are
    counted apart."""
    n = int(case.split("_", 1)[1])
    family = make_scenario("goals", n_agents=n)
    unit_seed = int(np.random.SeedSequence([seed, 1000 + n, t, 1]).generate_state(1)[0])
    rows, per_ep, played = _play_unit(family, policy, shield, episodes, unit_seed, episodes,
                                      CONTROL_DT, "most_urgent", progress,
                                      f"{case}, unit {t + 1}")
    inside = [r for r in rows if r["uncertified_time"] == 0]
    worst = min(inside, key=lambda r: r["min_margin"], default=None)
    return {"case": case, "unit": t, "episodes": episodes, "agents": n,
            "vehicles": len(rows), "inside_vehicles": len(inside),
            "inside_violations": sum(bool(r["violation"]) for r in inside),
            "inside_collisions": sum(bool(r["collision"]) for r in inside),
            "inside_min_margin": math.inf if worst is None else float(worst["min_margin"]),
            "inside_min_margin_where": None if worst is None else
            {"episode": int(worst["episode"]), "agent": int(worst["agent"])},
            "episodes_inside_violated": len({r["episode"] for r in inside if r["violation"]}),
            "violating_vehicles": sum(bool(r["violation"]) for r in rows),
            "colliding_vehicles": sum(bool(r["collision"]) for r in rows),
            "unflagged_violations": sum(bool(r["unflagged_violation"]) for r in rows),
            "min_margin": float(min(per_ep["min_margin"])), **played}


def certify(args: CertifyArgs) -> dict:
    """Run (or resume) the certification campaign and write its outputs."""
    check_minimums(args)
    for name in ("episodes", "vehicles"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.vehicles > args.episodes:
        raise ValueError(f"--vehicles ({args.vehicles}) must not exceed --episodes "
                         f"({args.episodes})")
    if not (math.isfinite(args.duration) and 0 < args.duration <= MAX_DURATION):
        raise ValueError(f"--duration must be a number in (0, {MAX_DURATION:g}] [s], got "
                         f"{args.duration}")
    if args.adversary_horizon is not None and not (
            math.isfinite(args.adversary_horizon) and 0 < args.adversary_horizon <= MAX_DURATION):
        raise ValueError(f"--adversary-horizon must be a number in (0, {MAX_DURATION:g}] [s], "
                         f"got {args.adversary_horizon}")
    if args.adversarial and args.adversary_horizon is not None:
        longest = max(float(o["control_dt"]) for _, o in adversarial_cases(args.seed))
        if args.adversary_horizon < longest:
            raise ValueError(f"--adversary-horizon must be at least the longest control period "
                             f"of the adversary's cases ({longest:g} s), got "
                             f"{args.adversary_horizon:g}")
    if args.outside_episodes < 0:
        raise ValueError(f"--outside-episodes must be >= 0, got {args.outside_episodes}")
    check_ray_options(args.ray, args.workers)
    check_policy(args.policy)
    inner = policy_path(args.policy)
    if inner not in NAMED_POLICIES:  # a run folder: absolute (a Ray worker runs elsewhere)
        args = dataclasses.replace(args, policy=args.policy[:len(args.policy) - len(inner)]
                                   + str(Path(inner).resolve()))
    load_plugins([args.plugin])
    if args.goals_episodes:  # the swarm's N and the policy for it, before any work
        from .evaluate import make_policy

        try:
            swarm = make_scenario("goals", n_agents=args.goals_agents)
        except ValueError as exc:
            raise ValueError(f"--goals-agents: {exc}") from None
        make_policy(args.policy, swarm, control_dt=CONTROL_DT)
    names = parse_shields(args.shield)
    args = dataclasses.replace(args, shield=",".join(names),
                               plugin=canonical_plugins(args.plugin))
    if len(names) > 1:
        return _certify_filters(args, names)
    out, options = claim(args)
    ckpt_path = out / "checkpoint.json"
    saved = read_checkpoint(ckpt_path, "certify", options, ("units",))
    done: dict[str, dict] = saved["units"] if saved is not None else {}
    units = _units(args)
    total = sum(u[2] for u in units)
    prog = Progress(f"certify {args.shield}" + (" on Ray" if args.ray else ""), total,
                    sum(done[f"{c}/{t}"]["episodes"] for c, t, _ in units if f"{c}/{t}" in done),
                    enabled=not args.quiet)
    def save() -> None:
        write_checkpoint(ckpt_path, "certify", options, {"units": done})

    names = [m.name for m in metrics()]
    for key, unit in done.items():  # units of a run started before a metric was registered
        lacking = [n for n in names if n not in unit.get("metrics", {})]
        if not key.startswith("adversarial/") and lacking:
            raise ValueError(f"{ckpt_path} holds units without the metric(s) "
                             f"{', '.join(lacking)} (registered since it was written); give "
                             "--overwrite to start over")
    todo = [(f"{case}/{t}", (case, t, n, args.seed, args.duration,
                             None if args.ray else prog, args.shield, args.policy))
            for case, t, n in units if f"{case}/{t}" not in done]

    checkpoint = Throttled(save)  # the whole checkpoint grows with the units: not every time

    def finished(key: str, unit: dict) -> None:
        steps = unit.pop("steps", 0)  # a count for the progress line, not a result
        done[key] = unit
        checkpoint.touch()
        if args.ray:  # in this process the unit advanced the bar step by step
            prog.advance(unit["episodes"], steps=steps)

    # The checkpoint written and the last progress line printed at the end, also when
    # interrupted.
    with checkpoint, prog:
        run_units(todo, _run_unit, finished, ray=args.ray, workers=args.workers,
                  plugin=args.plugin)
    result = summarise([done[f"{c}/{t}"] for c, t, _ in units])
    if args.adversarial:
        result["adversarial"] = _run_adversary(args, done, save, args.quiet)
    result["shield"] = args.shield
    result["policy"] = args.policy
    result["options"] = options
    result["metric_definitions"] = definitions()
    atomic_write_json(out / "certify.json", {**run_record("certify", options), **result})
    atomic_write_text(out / "certify.md", markdown(result))
    _plot(result, out / "certify.png")
    return result


FILTER_OUTPUTS = ("filters.json", "filters.md")
"""The comparison a multi-filter certify run writes beside its ``<filter>/`` folders."""


def _certify_filters(args: CertifyArgs, names: list[str]) -> dict:
    """One campaign per filter (``DIR/<filter>/``, each resumable), then their comparison."""
    options = _options(args)
    out = claim_out(args.out, command="certify", args=options, files=FILTER_OUTPUTS,
                    overwrite=args.overwrite)
    results = {name: certify(dataclasses.replace(args, shield=name, out=str(out / name)))
               for name in names}
    rows = []
    for name, res in results.items():
        i = res["inside"]
        rows.append({"shield": name, "episodes": i["episodes"], "violations": i["violations"],
                     "collisions": i["collisions"], "violation_ci95": i["violation_ci95"],
                     "min_margin": i["min_margin"], "peak_torque_ratio": i["peak_torque_ratio"],
                     "episodes_with_shield_action": i["episodes_with_shield_action"],
                     "outside": {o["case"]: o["violation_rate"] for o in res["outside"]},
                     "goals": [{k: g[k] for k in ("agents", "episodes", "vehicles",
                                                  "unflagged_violations", "episodes_unflagged",
                                                  "inside_vehicles", "violating_vehicles",
                                                  "colliding_vehicles", "uncertified_time")}
                               for g in res.get("goals", [])]})
    doc = {**run_record("certify", options), "filters": rows}
    atomic_write_json(out / "filters.json", doc)
    cases = list(dict.fromkeys(c for r in rows for c in r["outside"]))
    lines = ["# unicycle certify: filters compared on the same episodes", "",
             "Inside the assumptions of the paper's design:", "",
             "| filter | episodes | violations | collisions | violation rate 95 % | smallest "
             "margin [m] | peak requested τ/M | acted in |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["violation_ci95"]
        lines.append(f"| {r['shield']} | {r['episodes']} | {r['violations']} | "
                     f"{r['collisions']} | [{100 * lo:.3g} %, {100 * hi:.3g} %] | "
                     f"{r['min_margin']:.4g} | {r['peak_torque_ratio']:.3g} | "
                     f"{r['episodes_with_shield_action']} |")
    if cases:
        lines += ["", "Outside: violation rate per case", "",
                  "| filter | " + " | ".join(cases) + " |",
                  "|---|" + "---|" * len(cases)]
        lines += [f"| {r['shield']} | " + " | ".join(
            f"{100 * r['outside'][c]:.3g} %" if c in r["outside"] else "–"  # not run for it
            for c in cases) + " |" for r in rows]
    if any(r["goals"] for r in rows):
        lines += ["", "The swarm (goals; a vehicle is judged while never flagged outside its "
                  "certificate, which only the paper's law has):", "",
                  "| filter | N | episodes | vehicles | unflagged violations | never flagged | "
                  "vehicles in violation (all) | collided | time flagged |",
                  "|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['shield']} | {g['agents']} | {g['episodes']} | {g['vehicles']} | "
                  f"{g['unflagged_violations']} | {g['inside_vehicles']} | "
                  f"{g['violating_vehicles']} | {g['colliding_vehicles']} | "
                  f"{100 * g['uncertified_time']:.3g} % |" for r in rows for g in r["goals"]]
    atomic_write_text(out / "filters.md", "\n".join(lines) + "\n")
    return {"filters": rows, "results": results}


def _metrics(units: list[dict]) -> dict:
    """Every registered metric summarised over the episodes of ``units`` (as ``unicycle
    eval``: ``{KEY: {"value", "ci95", "n", ...}}``)."""
    return {m.key: summarise_values([v for u in units for v in u["metrics"][m.name]], m.kind)
            for m in metrics()}


def summarise(units: list[dict]) -> dict:
    """``certify.json``'s content from the finished units."""
    inside = [u for u in units if u["case"] == "inside"]
    worst = min(inside, key=lambda u: u["min_margin"])
    res: dict[str, Any] = {"inside": {
        "episodes": sum(u["episodes"] for u in inside),
        "vehicle_types": len(inside),
        "rejected_types": sum(u["rejected_types"] for u in inside),
        "violations": sum(u["violations"] for u in inside),
        "collisions": sum(u["collisions"] for u in inside),
        "episodes_with_shield_action": sum(u["exercised"] for u in inside),
        "min_margin": worst["min_margin"],
        "min_margin_where": {k: worst[k] for k in ("unit", "min_margin_episode", "kind",
                                                   "vehicle", "R", "sensing", "mover_speed",
                                                   "control_dt")},
        "peak_torque_ratio": max(u["peak_torque_ratio"] for u in inside),
        "violation_ci95": list(wilson(sum(u["violations"] for u in inside),
                                      sum(u["episodes"] for u in inside))),
        "control_dt": [min(u["control_dt"] for u in inside),
                       max(u["control_dt"] for u in inside)],
        "by_period": _by_period(inside),
        "metrics": _metrics(inside),
    }, "outside": [], "rules": _rule_table(units), "neighbours": _neighbour_table(units),
        "goals": _goals_table(units)}
    for case in CASES:
        us = [u for u in units if u["case"] == case and case != "inside"
              and not case.startswith("neighbours_")]
        if not us:
            continue
        n = sum(u["episodes"] for u in us)
        v, c = sum(u["violations"] for u in us), sum(u["collisions"] for u in us)
        res["outside"].append({
            "case": case, "description": CASES[case], "episodes": n,
            "violation_rate": v / n, "collision_rate": c / n,
            "ci95": {"violation": list(wilson(v, n)), "collision": list(wilson(c, n))},
            "min_margin": min(u["min_margin"] for u in us),
            "peak_torque_ratio": max(u["peak_torque_ratio"] for u in us),
            "metrics": _metrics(us)})
        if case == "period_beyond":
            res["outside"][-1]["by_period"] = _by_period(us)
            res["outside"][-1]["types_certified_at_run"] = sum(u["certified_at_run"] for u in us)
    return res


PERIOD_BINS = (0.0, 0.25, 0.5, 0.75, 1.0)
"""Bins of ``k·control_dt`` [-] for the control-period sweep (1 is the hold bound)."""


def _by_period(units: list[dict]) -> list[dict]:
    """Episodes, violations and the smallest margin per bin of ``k·control_dt``."""
    out = []
    for lo, hi in zip(PERIOD_BINS, PERIOD_BINS[1:], strict=False):
        us = [u for u in units if lo <= u["k_control_dt"] < hi or (hi == 1.0 and
                                                                    u["k_control_dt"] == hi)]
        if us:
            out.append({"k_control_dt": [lo, hi], "vehicle_types": len(us),
                        "episodes": sum(u["episodes"] for u in us),
                        "violations": sum(u["violations"] for u in us),
                        "min_margin": min(u["min_margin"] for u in us)})
    return out


def _neighbour_table(units: list[dict]) -> list[dict]:
    """The several-neighbour campaign (Theorem M, inside its assumptions): one row per m."""
    rows = []
    for m in NEIGHBOURS:
        us = [u for u in units if u["case"] == _neighbours_case(m)]
        if not us:
            continue
        n, v = sum(u["episodes"] for u in us), sum(u["violations"] for u in us)
        outside = [x for u in us for x in u["metrics"]["uncertified_time"]]
        rows.append({"neighbours": m, "episodes": n, "vehicle_types": len(us),
                     "kinds": sorted({u["kind"] for u in us}), "violations": v,
                     "collisions": sum(u["collisions"] for u in us),
                     "violation_ci95": list(wilson(v, n)),
                     "min_margin": min(u["min_margin"] for u in us),
                     "most_sensed": max(u["most_sensed"] for u in us),
                     "episodes_with_shield_action": sum(u["exercised"] for u in us),
                     "uncertified_time": float(np.mean(outside)) if outside else 0.0,
                     "spacing": [min(u["spacing"] for u in us), max(u["spacing"] for u in us)]})
    return rows


def _fmt_margin(x: float | None) -> str:
    return "–" if x is None else f"{x:.4g}"


def _finite(x: float) -> float | None:
    """``x``, or None for ±inf (nothing measured: JSON has no infinity)."""
    return x if math.isfinite(x) else None


def _goals_table(units: list[dict]) -> list[dict]:
    """The swarm campaign: one row per N. The claim's count is ``unflagged_violations``: the
    vehicles that entered an avoidance region at a period with no flag at or before it (what
    Theorem M excludes), bounded per episode by Wilson 95 % (an episode's vehicles share one
    world, so episodes are the independent trials). ``inside_*`` are the vehicles never flagged
    over the whole episode (their violations are unflagged ones too); their Wilson bound treats
    them as independent, which they are not, and is recorded only as such."""
    rows = []
    for n in sorted({u["agents"] for u in units if u["case"].startswith("goals_")}):
        us = [u for u in units if u["case"] == _goals_case(n)]
        e, inside = sum(u["episodes"] for u in us), sum(u["inside_vehicles"] for u in us)
        v_in = sum(u["inside_violations"] for u in us)
        e_in = sum(u["episodes_inside_violated"] for u in us)
        e_un = sum(v > 0 for u in us for v in u["metrics"]["unflagged_violation"])
        worst = min(us, key=lambda u: u["inside_min_margin"])
        outside = [x for u in us for x in u["metrics"]["uncertified_time"]]
        rows.append({"agents": n, "episodes": e, "vehicles": sum(u["vehicles"] for u in us),
                     "unflagged_violations": sum(u["unflagged_violations"] for u in us),
                     "episodes_unflagged": e_un,
                     "episodes_unflagged_ci95": list(wilson(e_un, e)),
                     "inside_vehicles": inside, "inside_violations": v_in,
                     "inside_collisions": sum(u["inside_collisions"] for u in us),
                     "episodes_inside_violated": e_in,
                     "inside_violation_ci95_as_independent":
                         list(wilson(v_in, inside)) if inside else None,
                     "inside_min_margin": _finite(worst["inside_min_margin"]),
                     "inside_min_margin_where": None if worst["inside_min_margin_where"] is None
                     else {"unit": worst["unit"], **worst["inside_min_margin_where"]},
                     "violating_vehicles": sum(u["violating_vehicles"] for u in us),
                     "colliding_vehicles": sum(u["colliding_vehicles"] for u in us),
                     "min_margin": min(u["min_margin"] for u in us),
                     "most_sensed": max(u["most_sensed"] for u in us),
                     "episodes_with_shield_action": sum(u["exercised"] for u in us),
                     "uncertified_time": float(np.mean(outside)) if outside else 0.0,
                     "metrics": _metrics(us)})
    return rows


def _rule_table(units: list[dict]) -> list[dict]:
    """The composition-rule sweep: one row per rule, violation rate per crossing N."""
    rows = []
    for rule in RULES:
        cells = {}
        for n in CROSSING_N:
            us = [u for u in units if u["case"] == _crossing_case(n, rule)]
            if us:
                e, v = sum(u["episodes"] for u in us), sum(u["violations"] for u in us)
                cells[str(n)] = {"episodes": e, "violations": v,
                                 "violation_rate": v / e, "ci95": list(wilson(v, e)),
                                 "min_margin": min(u["min_margin"] for u in us)}
        if cells:
            rows.append({"rule": rule, "unsafe": rule in UNSAFE_RULES, "crossing": cells})
    return rows


def _nominal(policy: str) -> str:
    """The nominal layer a report names."""
    inner = policy_path(policy)
    resolved = inner != policy or policy in RESOLVED_POLICIES
    what = ("law (10)" if inner == "tracking" or inner in RESOLVED_POLICIES
            else "a named baseline" if inner in NAMED_POLICIES else "a trained policy")
    if resolved:
        return f"{policy} (the deadlock resolution of unicycle_env.agents.resolve above {what})"
    return f"{policy} ({what})"


def markdown(res: dict) -> str:
    i = res["inside"]
    lo, hi = i["violation_ci95"]
    lines = [
        f"# unicycle certify: filter {res.get('shield', 'avoidance')}", "",
        *([f"Nominal layer: {_nominal(res['policy'])}.", ""]
          if res.get("policy", "tracking") != "tracking" else []),
        f"Inside the assumptions: {i['episodes']} episodes over {i['vehicle_types']} certified "
        f"vehicle types ({i['rejected_types']} draws redrawn: uncertified or no room); the shield "
        f"acted in "
        f"{i['episodes_with_shield_action']} episodes.", "",
        "| violations | collisions | violation rate 95 % | smallest margin [m] | "
        "peak requested τ/M |", "|---|---|---|---|---|",
        f"| {i['violations']} | {i['collisions']} | [{100 * lo:.3g} %, {100 * hi:.3g} %] | "
        f"{i['min_margin']:.4g} | {i['peak_torque_ratio']:.3g} |", "",
        *([f"**The shield never acted inside the assumptions: this run tests nothing** (the "
           f"episodes end before the references reach the obstacles or movers; use a longer "
           f"--duration, e.g. the default {DURATION:g} s).", ""]
          if i["episodes_with_shield_action"] == 0 else []),
        f"Control periods {i['control_dt'][0]:.3g}–{i['control_dt'][1]:.3g} s (each type draws "
        "one, log-uniform up to its hold bound 1/k, and is kept only if certified there):", "",
        "| k·control_dt | types | episodes | violations | smallest margin [m] |",
        "|---|---|---|---|---|"]
    lines += [f"| [{b['k_control_dt'][0]:g}, {b['k_control_dt'][1]:g}] | {b['vehicle_types']} | "
              f"{b['episodes']} | {b['violations']} | {b['min_margin']:.4g} |"
              for b in i["by_period"]]
    if res.get("neighbours"):
        lines += ["", "Several entities met at once inside Theorem M's assumptions (a cluster of "
                  "discs, converging movers, a box of parked movers and discs, spaced beyond D; "
                  "unicycle_env.safety.neighbours):", "",
                  "| m | episodes | violations | violation rate 95 % | smallest margin [m] | "
                  "most sensed at once | shield acted | outside (S) |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in res["neighbours"]:
            lo_n, hi_n = r["violation_ci95"]
            lines.append(f"| {r['neighbours']} | {r['episodes']} | {r['violations']} | "
                         f"[{100 * lo_n:.3g} %, {100 * hi_n:.3g} %] | {r['min_margin']:.4g} | "
                         f"{r['most_sensed']} | {r['episodes_with_shield_action']} | "
                         f"{100 * r['uncertified_time']:.3g} % |")
    if res.get("goals"):
        lines += ["", "The swarm: goals at GCBF+'s density, every vehicle running the filter and "
                  "judged on its own. goals' obstacles may overlap, so no episode is inside "
                  "Theorem M as a whole; the world flags each period a vehicle is outside its "
                  "certificate (uncertified). Claim: no unflagged violation (a vehicle inside an "
                  "avoidance region with no flag at or before that period); bound per episode "
                  "(an episode's vehicles share one world):", "",
                  "| N | episodes | vehicles | unflagged violations | episodes with one [95 %] "
                  "| never flagged | their violations | their smallest margin [m] | vehicles in "
                  "violation (all) | collided | time flagged |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in res["goals"]:
            lo_e, hi_e = r["episodes_unflagged_ci95"]
            lines.append(f"| {r['agents']} | {r['episodes']} | {r['vehicles']} | "
                         f"{r['unflagged_violations']} | {r['episodes_unflagged']} "
                         f"[{100 * lo_e:.3g} %, {100 * hi_e:.3g} %] | {r['inside_vehicles']} | "
                         f"{r['inside_violations']} | {_fmt_margin(r['inside_min_margin'])} | "
                         f"{r['violating_vehicles']} | {r['colliding_vehicles']} | "
                         f"{100 * r['uncertified_time']:.3g} % |")
        if res.get("shield", "avoidance") != "avoidance":
            lines += ["", f"Theorem M is the paper's law's: under {res['shield']} every period "
                      "with something sensed is flagged, so the vehicles never flagged are those "
                      "that never sensed anything."]
    if res["outside"]:
        lines += ["", "Outside the assumptions:", "",
                  "| case | episodes | violation rate [95 %] | collision rate [95 %] | smallest "
                  "margin [m] | peak τ/M |", "|---|---|---|---|---|---|"]
    for o in res["outside"]:
        v, c = o["ci95"]["violation"], o["ci95"]["collision"]
        lines.append(
            f"| {o['description']} | {o['episodes']} | {100 * o['violation_rate']:.3g} % "
            f"[{100 * v[0]:.3g}, {100 * v[1]:.3g}] | {100 * o['collision_rate']:.3g} % "
            f"[{100 * c[0]:.3g}, {100 * c[1]:.3g}] | {o['min_margin']:.4g} | "
            f"{o['peak_torque_ratio']:.3g} |")
    lines += _metric_table(res)
    if res.get("rules") and make_filter(res.get("shield", "avoidance")).uses_rule:
        lines += ["", "Composition rules, crossing with every vehicle on law (10): violation "
                  "rate per N", "", "| rule | " + " | ".join(f"N = {n}" for n in CROSSING_N)
                  + " |", "|---|" + "---|" * len(CROSSING_N)]
        for row in res["rules"]:
            cells = [row["crossing"].get(str(n)) for n in CROSSING_N]
            lines.append(f"| {row['rule']}{' (unsafe)' if row['unsafe'] else ''} | " + " | ".join(
                "-" if c is None else f"{100 * c['violation_rate']:.3g} %" for c in cells)
                + " |")
    if res.get("adversarial"):
        rows = [a for a in res["adversarial"] if "error" not in a]
        how = ""
        if rows:
            sensing = "their directions searched per neighbour" if rows[0].get(
                "sensing") == "searched" else "pointing away"
            horizons = sorted({float(a["horizon"]) for a in rows})
            span = (f"{horizons[0]:g} s" if len(horizons) == 1
                    else f"{horizons[0]:g}–{horizons[-1]:g} s")
            how = f" ({sensing}; horizon {span} per episode)"
        lines += ["", "Cross-entropy adversary (open-loop action sequences, in-bound worst-case "
                  f"sensing errors{how}) and the push baseline (full input toward the nearest "
                  "estimate); the smaller margin found:", "",
                  "| case | control_dt [s] | episodes | smallest margin [m] | violated |",
                  "|---|---|---|---|---|"]
        for a in res["adversarial"]:
            if "error" in a:
                lines.append(f"| {a['case']} | refused: {a['error']} | | | |")
                continue
            found = a.get("found", a["min_margin"])
            lines.append(f"| {a['case']} | {a['control_dt']:.4g} | {a['episodes']} | "
                         f"{found:+.4f} | {'yes' if a['violated'] else 'no'} |")
    return "\n".join(lines) + "\n"


def _metric_table(res: dict) -> list[str]:
    """Markdown lines: the registered metrics with ``table=True`` per case (95 % intervals)."""
    from .evaluate import _fmt

    cols = select_metrics(None)
    cases = [("inside the assumptions", res["inside"])]
    cases += [(o["description"], o) for o in res["outside"]]
    cases += [(f"goals, N = {g['agents']}", g) for g in res.get("goals", [])]
    if not cols or not all("metrics" in c for _, c in cases):
        return []
    lines = ["", "Every metric per episode (95 % intervals; unicycle_env.train.metrics):", "",
             "| case | episodes | " + " | ".join(m.header for m in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for name, c in cases:
        lines.append(f"| {name} | {c['episodes']} | " + " | ".join(
            _fmt(c["metrics"].get(m.key), m.percent) for m in cols) + " |")
    return lines


def _plot(res: dict, path: Path) -> None:
    plt = pyplot()

    i = res["inside"]
    rows = [("inside", i["violations"] / i["episodes"], i["violation_ci95"],
             i["collisions"] / i["episodes"],
             list(wilson(i["collisions"], i["episodes"])))]
    rows += [(o["case"], o["violation_rate"], o["ci95"]["violation"], o["collision_rate"],
              o["ci95"]["collision"]) for o in res["outside"]]
    fig, ax = plt.subplots(figsize=(min(MAX_WIDTH, max(9.0, 0.35 * len(rows) + 2.0)), 5.5))
    x = np.arange(len(rows))
    for off, idx, label, color in ((-0.2, 1, "avoidance violation", "tab:orange"),
                                   (0.2, 3, "collision", "tab:red")):
        vals = np.array([r[idx] for r in rows])
        ci = np.array([r[idx + 1] for r in rows])
        ax.bar(x + off, vals, 0.4, color=color, label=label,
               yerr=np.clip([vals - ci[:, 0], ci[:, 1] - vals], 0, None), capsize=3)
    ax.set_xticks(x)
    ax.set_xticklabels([r[0] for r in rows])  # turned as far as they need (save_png)
    ax.set_ylabel("share of episodes [-]")
    ax.set_ylim(0, 1.05)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(f"unicycle certify, filter {res.get('shield', 'avoidance')}: inside and outside "
                 "the theorems' assumptions (95 % Wilson)")
    save_png(fig, path)


def build_parser(prog: str = "unicycle certify") -> argparse.ArgumentParser:
    parser = make_parser(prog, __doc__)
    return add_dataclass_options(parser, CertifyArgs)


def main(argv: Sequence[str] | None = None, prog: str = "unicycle certify") -> int:
    """Entry point of ``unicycle certify`` / ``python -m unicycle_env.train.certify``."""
    args = parse_into(CertifyArgs, build_parser(prog), argv)

    def run() -> int:
        res = certify(args)
        if "filters" in res:
            print((Path(args.out) / "filters.md").read_text())
            print(f"results: {Path(args.out) / 'filters.json'} and one folder per filter")
            return 0
        print(markdown(res))
        print(f"results: {Path(args.out) / 'certify.json'}, {Path(args.out) / 'certify.md'}")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())

