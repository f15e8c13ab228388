"""Scenario data: vehicles with their references, controllers, sensing and avoidance designs.

A scenario is plain data (frozen dataclasses). The environments wire it into spaces and
stepping; :mod:`unicycle_env.safety.design` turns each shielding vehicle's entry into a design.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

from ..geometry import close_pairs
from ..params import VehicleParams
from ..sensing import SensingModel
from ..trajectories import Trajectory

__all__ = ["AgentSpec", "Obstacle", "Mover", "Scenario", "ScenarioFamily", "reference_bounds",
           "MAX_AGENTS", "MAX_OBSTACLES", "MAX_MOVERS"]

MAX_AGENTS = 4096
"""Most vehicles a scenario may have (``n_agents`` of ``crossing`` and ``goals``). Identical
vehicles share their avoidance designs and the world's neighbour search is a grid, so the
set-up and a step grow as N (GCBF+'s benchmark goes to 1,024 agents; 4,096 is the bench's
largest world)."""

MAX_OBSTACLES = 8192
"""Most static obstacles a scenario may have (``goals`` keeps about one per vehicle, up to
N = 4,096; ``clutter`` has its own, smaller, bound)."""

MAX_MOVERS = 256
"""Most scripted movers a scenario may have (same reasoning as :data:`MAX_OBSTACLES`)."""


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """One vehicle of a scenario.

    Attributes:
        params: physical parameters.
        reference: desired trajectory of the front point.
        initial_state: ``[x, y, phi, v, omega]`` at t = 0 [m, m, rad, m/s, rad/s].
        G: bound of the tracking function g [m/s^2]; kappa: gain of (23) [1/s^2].
        shield: whether this vehicle runs the avoidance law.
        R: detection radius [m]; r_star: antitarget radius [m]; r: avoidance radius [m].
        theta: θ [rad]; eps: ε [m] — the paper's design choices (``None``: automatic design).
        sensing: how this vehicle senses the others.
        other_speed: η_j^c used in its design [m/s] (the paper's figure, see the scenario).
        mode: ``"noncooperative"`` or ``"cooperative"``.
        assumed_sensing: the sensing model its design assumes (``None``: ``sensing``). A
            model with smaller errors than ``sensing`` under-estimates Δ and puts the vehicle
            outside the theorems' assumptions (``unicycle certify`` uses this).
        feasibility_tolerance: how far [m/s^2] the reference may exceed Theorem 3.1's bound
            ``max‖z̈^d + kż^d‖ <= mu_bar − G`` (0: not at all; the paper's Experiments 1–2
            need 2e-4, see the notes); beyond it the scenario is rejected.
    """

    params: VehicleParams
    reference: Trajectory
    initial_state: tuple[float, float, float, float, float]
    G: float
    kappa: float = 3.0
    shield: bool = True
    R: float = 0.75
    r_star: float | None = None
    r: float | None = None
    theta: float | None = None
    eps: float | None = None
    sensing: SensingModel = SensingModel()
    other_speed: float = 0.0
    mode: str = "noncooperative"
    assumed_sensing: SensingModel | None = None
    feasibility_tolerance: float = 0.0

    def __post_init__(self) -> None:
        if np.shape(self.initial_state) != (5,) or not np.all(np.isfinite(self.initial_state)):
            raise ValueError(
                "AgentSpec.initial_state must be 5 finite numbers [x, y, phi, v, omega], "
                f"got {self.initial_state!r}"
            )
        if not 0 < self.G <= float(self.params.mu_bar):
            raise ValueError(
                f"AgentSpec.G must lie in (0, mu_bar = {float(self.params.mu_bar):.4g}] m/s^2, "
                f"got {self.G!r}"
            )

    @property
    def design_sensing(self) -> SensingModel:
        """The sensing model the vehicle's avoidance design assumes: ``assumed_sensing`` when
        set, else ``sensing``."""
        return self.sensing if self.assumed_sensing is None else self.assumed_sensing

    @property
    def antitarget(self) -> float:
        """r* [m]: given, or ``d + L`` of the vehicle."""
        return float(self.params.r_star) if self.r_star is None else self.r_star


def _check_disc(what: str, diameter: object, center: object = None) -> None:
    """``TypeError``/``ValueError`` for a body that is not a finite disc (a NaN centre would be
    silently 'far away' in a compiled minimum)."""
    if isinstance(diameter, bool) or not isinstance(diameter, (int, float, np.floating,
                                                                  np.integer)):
        raise TypeError(f"{what}.diameter must be a number [m], got {diameter!r}")
    if not (math.isfinite(diameter) and diameter > 0):
        raise ValueError(f"{what}.diameter must be finite and > 0 [m], got {diameter!r}")
    if center is not None:
        try:
            c = np.asarray(center, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"{what}.center must be two numbers [m], got {center!r}") from None
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"{what}.center must be two finite numbers [m], got {center!r}")


@dataclasses.dataclass(frozen=True)
class Obstacle:
    """A static disc obstacle: centre [m] and diameter [m]."""

    center: tuple[float, float]
    diameter: float = 0.33

    def __post_init__(self) -> None:
        _check_disc("Obstacle", self.diameter, self.center)


@dataclasses.dataclass(frozen=True)
class Mover:
    """A scripted, non-cooperative moving disc: its centre follows ``path`` [m], it senses
    nothing and avoids nothing.

    Attributes:
        path: trajectory of the centre (a circle, figure-eight or set-point).
        diameter: body diameter [m].
    """

    path: Trajectory
    diameter: float = 0.33

    def __post_init__(self) -> None:
        _check_disc("Mover", self.diameter)

    @property
    def speed_bound(self) -> float:
        """Bound on the centre's speed [m/s] (exact for the Lissajous forms)."""
        return reference_bounds(self.path)[0]


def reference_bounds(ref: Trajectory) -> tuple[float, float, float]:
    """``(max ‖ż‖, max |ż_a|, max |z̈_a|)`` of a reference: speed [m/s], per-axis velocity
    [m/s] and acceleration [m/s^2] bounds, exact for circles, figure-eights and set-points,
    from a dense sample plus 5 % for other paths."""
    if hasattr(ref, "lissajous"):
        p = ref.lissajous()
        vel = np.abs(p["amp"] * p["freq"])
        acc = np.abs(p["amp"] * p["freq"] ** 2)
        return float(np.linalg.norm(vel)), float(vel.max()), float(acc.max())
    t = np.linspace(0.0, max(ref.horizon, 1e-9), 20001)
    _, zd, zdd = ref(t)
    return (1.05 * float(np.linalg.norm(zd, axis=-1).max()), 1.05 * float(np.abs(zd).max()),
            1.05 * float(np.abs(zdd).max()))


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A world: vehicles, static obstacles, scripted movers, a duration [s] and an arena.

    Attributes:
        name: identifier.
        agents: the vehicles.
        obstacles: static discs. movers: scripted non-cooperative discs.
        duration: episode length [s] (the time limit of the envs).
        arena: half-width W [m] of the square ``[-W, W]²``; a front point leaving it ends the
            episode.
        description: one line.
        until_horizon: the evaluation's episodes run to their horizon whatever happens
            (GCBF+'s protocol: each vehicle's contacts and exits are recorded, the others go
            on); False (the default): an episode ends at its first contact, exit or
            over-speed (:func:`unicycle_env.train.rollout.run_episodes`). The envs end a
            vehicle's episode at its own termination either way.

    :meth:`sample` returns the episode to play; a fixed scenario returns itself, generators
    (see :mod:`unicycle_env.scenarios.generators`) draw a new one from the rng.
    """

    name: str
    agents: tuple[AgentSpec, ...]
    obstacles: tuple[Obstacle, ...] = ()
    duration: float = 60.0
    description: str = ""
    movers: tuple[Mover, ...] = ()
    arena: float = 5.0
    until_horizon: bool = False

    def __post_init__(self) -> None:
        """Reject more entities than :data:`MAX_AGENTS`, :data:`MAX_OBSTACLES`,
        :data:`MAX_MOVERS`, references that break Theorem 3.1 and starts with overlapping
        bodies."""
        from ..trajectories import feasibility

        for what, items, limit, limit_name in (
                ("vehicles", self.agents, MAX_AGENTS, "MAX_AGENTS"),
                ("obstacles", self.obstacles, MAX_OBSTACLES, "MAX_OBSTACLES"),
                ("movers", self.movers, MAX_MOVERS, "MAX_MOVERS")):
            if len(items) > limit:
                raise ValueError(f"scenario {self.name!r} has {len(items)} {what}; at most "
                                 f"{limit} are allowed ({limit_name})")
        for i, a in enumerate(self.agents):
            f = feasibility(a.reference, float(a.params.k), float(a.params.mu_bar), a.G,
                            samples=2001)
            if f.worst_value > f.limit + a.feasibility_tolerance:
                raise ValueError(
                    f"scenario {self.name!r}: the reference of vehicle {i} is infeasible "
                    f"(Theorem 3.1): max ‖z̈^d + k ż^d‖ = {f.worst_value:.6g} m/s^2 at t = "
                    f"{f.worst_time:.4g} "
                    f"s exceeds mu_bar − G = {f.limit:.6g} m/s^2; slow the reference or "
                    "lower G")
        starts = [(f"vehicle {i}", np.asarray(a.initial_state[:2], float), float(a.params.d))
                  for i, a in enumerate(self.agents)]
        starts += [(f"obstacle {j}", np.asarray(o.center, float), o.diameter)
                   for j, o in enumerate(self.obstacles)]
        starts += [(f"mover {j}", np.asarray(m.path(0.0)[0], float), m.diameter)
                   for j, m in enumerate(self.movers)]
        if len(starts) > 1:  # a vehicle overlapping anything (cell lists: O(n))
            centres = np.array([c for _, c, _ in starts])
            diam = np.array([d for _, _, d in starts])
            ii, jj = close_pairs(centres, max(float(diam.max()), 1e-9))
            gap = np.linalg.norm(centres[ii] - centres[jj], axis=-1)
            bad = np.flatnonzero((gap < 0.5 * (diam[ii] + diam[jj])) & (ii < len(self.agents)))
            if bad.size:
                k = bad[0]
                i, j = int(ii[k]), int(jj[k])
                raise ValueError(
                    f"scenario {self.name!r}: {starts[i][0]} starts overlapping {starts[j][0]} "
                    f"(centres {gap[k]:.3g} m apart, bodies need "
                    f"{0.5 * (diam[i] + diam[j]):.3g} m)")

    @property
    def shielding(self) -> list[int]:
        """Indices of the vehicles that run the avoidance law."""
        return [i for i, a in enumerate(self.agents) if a.shield]

    def sample(self, rng: np.random.Generator) -> Scenario:
        """The episode to play: a fixed scenario is its own sample."""
        return self

    def bounds(self) -> dict[str, float]:
        """Bounds the observation space is built from (see the env docstrings)."""
        refs = [reference_bounds(a.reference) for a in self.agents]
        return {"arena": self.arena,
                "ref_velocity": max(b[1] for b in refs),
                "ref_acceleration": max(b[2] for b in refs)}


class ScenarioFamily(Protocol):
    """What the worlds and envs play (the type of their ``scenario`` argument, once a name is
    made): a :class:`Scenario` (its own sample), a registered generator, or any object with
    ``sample(rng)`` and ``bounds()``."""

    def sample(self, rng: np.random.Generator) -> Scenario:
        """One episode, drawn from ``rng``."""
        ...

    def bounds(self) -> dict[str, float]:
        """``{"arena": W [m], "ref_velocity": [m/s], "ref_acceleration": [m/s^2]}`` bounding
        every sample."""
        ...
