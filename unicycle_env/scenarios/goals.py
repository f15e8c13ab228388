"""``goals``: GCBF+'s goal-reaching benchmark in this paper's units — N vehicles drive from
random starts to random set-points among random static discs in a square whose side grows as
√N at a fixed density.

The protocol is that of GCBF+ (Zhang, So, Garg & Fan, IEEE T-RO 2025; code
``MIT-REALM/gcbfplus``), read from its environment code:

* ``gcbfplus/env/utils.py``, ``get_node_goal_rng``: for each agent in turn a start, then a
  goal, uniform in the square ``[0, area_size]²`` and redrawn while closer than ``min_dist``
  to one drawn before (``dist <= min_dist``) or within ``min_dist`` of an obstacle
  (``inside_obstacles(node, obstacles, r=min_dist)``); starts are checked against starts and
  goals against goals only (so drawing all starts, then all goals, as here, gives the same
  law); ``max_iter = 1024`` draws per point, then it starts over.
* ``gcbfplus/env/double_integrator.py`` and ``dubins_car.py``, ``PARAMS`` and ``reset``:
  ``min_dist = 4 * car_radius`` (4 body radii); obstacles first, their centres uniform in the
  square (overlaps allowed), ``n_obs = 8`` rectangles with sides uniform in ``[0.1, 0.5]``
  (``obs_len_range``), ``comm_radius = 0.5``, ``car_radius = 0.05``; the Dubins car's
  heading is uniform in ``[−π, π]``. ``settings.yaml``: ``area_size = 4``; ``README.md``: 8
  agents in training (``test.py`` defaults to ``--obs 0``).
* ``max_step = 256`` steps of ``dt = 0.03`` s (``gcbfplus/env/__init__.py``): 7.68 s, about
  the square's diagonal (5.66 m) at the agents' top speed (0.5 m/s per axis for the double
  integrator, 0.8 m/s for the Dubins car: 8 s and 7 s); ``test.py`` asks for a longer
  ``--max-step`` in a larger square.

In this paper's units (:class:`Goals`): the density ``N·πR²/A`` (R the detection radius, A the
square's area) is GCBF+'s training density ``8·π·0.5²/4² ≈ 0.39`` by default, so the side is
``√(N·πR²/density)`` (6.0 m at N = 8 for R = 0.75 m); obstacles cover GCBF+'s share of the
area, ``8·0.3²/4² = 0.045`` (the mean rectangle is 0.3 × 0.3), as discs of 0.5 m (GCBF+'s mean
rectangle scaled by ``R/comm_radius = 1.5`` has the area of a 0.51 m disc), which gives GCBF+'s
8 obstacles at N = 8; starts and goals are at least 4 body radii (2d = 0.66 m) apart and as far
from an obstacle's surface (GCBF+'s ``inside_obstacles(node, r=min_dist)``); the horizon is
the diagonal at the free speed times :attr:`Goals.horizon_factor`.

:func:`place_points` is the sampler: random sequential addition with a grid, O(n) per call.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from ..sensing import SensingModel
from ..trajectories import SetPoint
from . import base
from ._common import _IROBOT, ARENA_MARGIN, DETECTION_RADIUS, OPTION_MAX, _positive
from .base import AgentSpec, Obstacle, Scenario
from .crossing import AntipodalSwap
from .published import GCBF_SUCCESS, PublishedCurve
from .registry import register_scenario, scenario_option

__all__ = ["Goals", "place_points", "DEFAULT_DENSITY", "SPARSE_DENSITY", "OBSTACLE_SHARE",
           "SEPARATION_RADII", "MAX_COVERAGE", "TRIES_PER_POINT"]

DEFAULT_DENSITY = 0.39
"""GCBF+'s training density N·πR²/A [-]: 8 agents of sensing radius 0.5 in a 4 × 4 square,
``8·π·0.25/16 = 0.3927`` (rounded)."""

SPARSE_DENSITY = DEFAULT_DENSITY / 4
"""Four times sparser [-] (0.0975): the side doubles."""

OBSTACLE_SHARE = 0.045
"""GCBF+'s obstacle share of the area [-]: 8 rectangles of mean area ``E[w]·E[h] = 0.3²``
(sides uniform in [0.1, 0.5]) in 16 m²."""

SEPARATION_RADII = 4.0
"""Least distance between two starts, between two goals, and from a start or goal to an
obstacle's surface, in body radii d/2 [-] (GCBF+'s ``min_dist = 4 * car_radius``)."""

MAX_COVERAGE = 0.4
"""Largest expected share [-] of the obstacle-free area that the starts' exclusion discs (radius
half the separation) may cover. Random sequential addition jams at about 0.547 of the plane;
below 0.4 it places every point within a few draws, so a larger share is refused up front as
an infeasible ``density`` (or ``obstacle_share``)."""

TRIES_PER_POINT = 1024
"""Candidate draws per point [-], pooled over the n points of a call (GCBF+'s ``max_iter``):
past ``TRIES_PER_POINT·n`` draws :func:`place_points` raises a ``ValueError``."""


_Grid = tuple[int, np.ndarray, np.ndarray, np.ndarray]


def _obstacle_grid(centres: np.ndarray, half: float, cell: float) -> _Grid:
    """Obstacle centres binned in square cells of side ``cell`` [m] over ``[-half, half]²``
    (compressed rows: the centres sorted by cell, each cell's first index and count)."""
    g = max(1, int(math.ceil(2 * half / cell)))
    ij = np.clip(np.floor((centres + half) / cell).astype(np.int64), 0, g - 1)
    flat = ij[:, 0] * g + ij[:, 1]
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=g * g)
    first = np.concatenate(([0], np.cumsum(counts)[:-1]))
    return g, centres[order], first, counts


def _clear_of_obstacles(points: np.ndarray, grid: _Grid, half: float, cell: float,
                        clearance: float) -> np.ndarray:
    """``(K,)`` whether each point is at least ``clearance`` [m] from every obstacle centre: the
    3 × 3 cells around its own (cells are at least ``clearance`` wide), vectorised over the
    points and looped over the few obstacles a cell holds."""
    g, sorted_centres, first, counts = grid
    ok = np.ones(len(points), bool)
    if len(sorted_centres) == 0 or len(points) == 0:
        return ok
    ij = np.clip(np.floor((points + half) / cell).astype(np.int64), 0, g - 1)
    most = int(counts.max())
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            ci, cj = ij[:, 0] + di, ij[:, 1] + dj
            inside = (ci >= 0) & (ci < g) & (cj >= 0) & (cj < g)
            flat = np.where(inside, ci * g + cj, 0)
            n_here = np.where(inside, counts[flat], 0)
            for k in range(most):
                has = n_here > k
                if not has.any():
                    break
                c = sorted_centres[np.where(has, first[flat] + k, 0)]
                near = np.hypot(points[:, 0] - c[:, 0], points[:, 1] - c[:, 1]) < clearance
                ok &= ~(has & near)
    return ok


def place_points(rng: np.random.Generator, n: int, side: float, separation: float,
                 obstacles: np.ndarray | None = None, clearance: float = 0.0, *,
                 what: str = "points", tries: int = TRIES_PER_POINT) -> np.ndarray:
    """``(n, 2)`` points [m] uniform in the square ``[−side/2, side/2]²``, each at least
    ``separation`` [m] from the others and ``clearance`` [m] from every obstacle centre of
    ``obstacles`` ``(M, 2)`` [m], drawn from ``rng`` alone (reproducible).

    Random sequential addition, as GCBF+'s ``get_node_goal_rng``: candidates uniform in the
    square, in order, each kept when it fits beside the points kept before it. The candidates
    come in chunks; the obstacle test is vectorised over a chunk with a grid of cells at least
    ``clearance`` wide (3 × 3 cells per candidate); the separation test keeps the points in a
    grid of cells ``separation/√2`` wide, which hold one point each, and looks at the 21 cells
    of the 5 × 5 block around a candidate's (the corners are too far). Each candidate costs
    O(1), so a call is O(n + M) for a feasible density.

    Raises:
        ValueError: naming ``what``, when ``tries·n`` candidates did not place ``n`` points
            (the density is too high for random sequential addition), or for bad arguments.
    """
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n!r}")
    if not (math.isfinite(side) and side > 0):
        raise ValueError(f"side must be a finite number > 0 [m], got {side!r}")
    if not (math.isfinite(separation) and separation > 0):
        raise ValueError(f"separation must be a finite number > 0 [m], got {separation!r}")
    if not (math.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"clearance must be a finite number >= 0 [m], got {clearance!r}")
    if int(tries) != tries or tries < 1:
        raise ValueError(f"tries must be a positive integer, got {tries!r}")
    half = 0.5 * side
    obs = np.zeros((0, 2)) if obstacles is None else np.asarray(obstacles, float).reshape(-1, 2)
    ocell = max(clearance, side / 1024)  # at least the clearance; at most 1024² cells
    ogrid = _obstacle_grid(obs, half, ocell) if clearance > 0 and len(obs) else None
    cell = separation / math.sqrt(2.0)
    sep2 = separation * separation
    grid: dict[tuple[int, int], tuple[float, float]] = {}
    offsets = [(a, b) for a in range(-2, 3) for b in range(-2, 3) if abs(a) + abs(b) < 4]
    out = np.empty((n, 2))
    kept, drawn, budget = 0, 0, int(tries) * max(n, 1)
    while kept < n:
        if drawn >= budget:
            raise ValueError(
                f"could place only {kept} of {n} {what} in {budget} draws (a {side:.4g} m "
                f"square, at least {separation:.4g} m apart and {clearance:.4g} m from the "
                f"obstacle centres): the density is too high; lower it")
        size = min(max(64, 2 * (n - kept)), budget - drawn)
        cand = rng.uniform(-half, half, (size, 2))
        drawn += size
        if ogrid is not None:
            cand = cand[_clear_of_obstacles(cand, ogrid, half, ocell, clearance)]
        ij = np.floor((cand + half) / cell).astype(np.int64)
        for (x, y), (i, j) in zip(cand.tolist(), ij.tolist(), strict=True):
            fits = True
            for a, b in offsets:
                p = grid.get((i + a, j + b))
                if p is not None and (p[0] - x) ** 2 + (p[1] - y) ** 2 < sep2:
                    fits = False
                    break
            if fits:
                grid[(i, j)] = (x, y)
                out[kept] = (x, y)
                kept += 1
                if kept == n:
                    break
    return out


@register_scenario("goals")
@dataclasses.dataclass(frozen=True)
class Goals:
    """N vehicles drive to random set-points among random discs in a square of side ∝ √N.

    GCBF+'s goal-reaching protocol (module docstring, with its sources) in this paper's units.
    The square ``[−s/2, s/2]²`` has the side ``s = √(N·πR²/density)`` [m] (:attr:`side`). Its
    obstacles are ``round(obstacle_share·s²/(π·D²/4))`` discs of diameter D (:attr:`n_obstacles`),
    centres uniform in the square, overlaps allowed; then the N starts (centroids) and the N
    goals (set-points of the front points z) are drawn by :func:`place_points`: at least
    :attr:`separation` = 4 body radii (2d = 0.66 m) apart among themselves (start–start,
    goal–goal) and at least :attr:`clearance` = separation + D/2 from every obstacle centre
    (body radius + obstacle radius + a margin of 3 body radii; 4 body radii from the disc's
    surface, so a parked vehicle, whose centroid is within L = 0.12 m of its goal, is clear
    too). A vehicle's start heading is uniform in [−π, π] (GCBF+'s Dubins car). Random draws:
    obstacles, starts, goals, headings, all from the given rng.

    Every vehicle is the iRobot Create of ``crossing`` (G = mu_bar, κ = 6 1/s², r* = 0.453 m),
    tracks the set-point :class:`~unicycle_env.trajectories.SetPoint` at its goal with law
    (10), and shields in cooperative mode, sensing with ``delay`` and ``noise``. A vehicle
    parked at its goal stays an entity the others sense and must pass.

    The episode lasts ``duration``, or when None (the default) :attr:`episode_duration` =
    ``horizon_factor·√2·s/v_free``: the square's diagonal at the free speed v_free = G/k =
    mu_bar/k = 0.19 m/s (law (10) far from the goal drives ``z̈ = −kż − G·z̃/‖z̃‖``, whose
    terminal speed is G/k), times 2 by default, against GCBF+'s horizon of about one diagonal
    at top speed: 90 s at N = 8, 1,014 s at N = 1,024.

    Attributes:
        n_agents: N, an integer in ``[1, MAX_AGENTS]`` (:data:`~.base.MAX_AGENTS`, read when
            the options are checked) [-].
        density: ``N·πR²/A`` [-], R the detection radius and A = s² the square's area; 0.39
            (:data:`DEFAULT_DENSITY`, GCBF+'s) by default, :data:`SPARSE_DENSITY` (0.0975) is
            4× sparser (a side twice as long).
        obstacle_share: share of the square's area covered by the discs [-], kept as N grows
            (0.045, :data:`OBSTACLE_SHARE`; 0: none).
        obstacle_diameter: D [m]. detection_radius: R of every vehicle [m].
        delay: sensing delay [s]; noise: disc noise radius [m].
        duration: episode length [s], or None: :attr:`episode_duration`.
        horizon_factor: the automatic duration in diagonals at the free speed [-].
    """

    n_agents: int = scenario_option(8, "-", "number of vehicles N, in [1, MAX_AGENTS]")
    density: float = scenario_option(
        DEFAULT_DENSITY, "-", "N·πR²/A, R the detection radius and A the square's area "
                              "(0.39: GCBF+'s; 0.0975: 4x sparser); the side is √(N·πR²/density)")
    obstacle_share: float = scenario_option(
        OBSTACLE_SHARE, "-", "share of the square's area covered by obstacle discs, in [0, 1) "
                             "(0: none)")
    obstacle_diameter: float = scenario_option(0.5, "m", "diameter of every obstacle disc")
    detection_radius: float = scenario_option(DETECTION_RADIUS, "m",
                                              "detection radius R of every vehicle")
    delay: float = scenario_option(0.2, "s", "sensing delay")
    noise: float = scenario_option(0.02, "m", "radius of the uniform disc noise of sensing")
    duration: float | None = scenario_option(
        None, "s", "episode length (None: horizon_factor × the square's diagonal / the free "
                   "speed mu_bar/k)")
    horizon_factor: float = scenario_option(
        2.0, "-", "automatic episode length in diagonals of the square at the free speed")
    name: str = "goals"

    published: ClassVar[tuple[PublishedCurve, ...]] = GCBF_SUCCESS
    """The field's results beside this benchmark (:mod:`unicycle_env.scenarios.published`):
    GCBF's success rates against N, under their dynamics and sensing."""
    KAPPA: ClassVar[float] = AntipodalSwap.KAPPA
    """Gain κ of (23) of every vehicle [1/s^2] (``crossing``'s)."""
    R_STAR: ClassVar[float] = float(_IROBOT.r_star)
    """Antitarget radius r* of every vehicle against another [m]: d + L (0.4531 m), outside
    which two bodies cannot touch (GCBF+'s safety is no contact); against the obstacle discs,
    larger than a vehicle, the design raises it to L + (d + D)/2
    (:func:`~unicycle_env.safety.design.body_antitarget`)."""

    def __post_init__(self) -> None:
        _positive("n_agents", self.n_agents, integer=True, minimum=1,
                  maximum=base.MAX_AGENTS, limit_name="MAX_AGENTS")
        _positive("density", self.density)
        share = self.obstacle_share
        if (isinstance(share, bool) or not isinstance(share, (int, float))
                or not (0 <= share < 1)):
            raise ValueError(f"obstacle_share must be a number >= 0 and < 1, got {share!r}")
        _positive("obstacle_diameter", self.obstacle_diameter)
        _positive("detection_radius", self.detection_radius)
        _positive("delay", self.delay, minimum=0)
        _positive("noise", self.noise, minimum=0)
        if self.duration is not None:
            try:
                _positive("duration", self.duration)
            except ValueError as exc:
                raise ValueError(str(exc).replace(", got", " or None (automatic), got", 1)) \
                    from None
        _positive("horizon_factor", self.horizon_factor)
        if not self.side <= OPTION_MAX:
            raise ValueError(f"density = {self.density!r} is too low: the side "
                             f"{self.side:.4g} m exceeds OPTION_MAX = {OPTION_MAX:g} m")
        if self.n_obstacles > base.MAX_OBSTACLES:
            raise ValueError(
                f"obstacle_share = {share!r} gives {self.n_obstacles} obstacles of "
                f"{self.obstacle_diameter} m for n_agents = {self.n_agents}; at most "
                f"{base.MAX_OBSTACLES} are allowed (MAX_OBSTACLES): lower obstacle_share or "
                "n_agents, or raise obstacle_diameter")
        free = self.free_share
        coverage = self.coverage
        if not coverage <= MAX_COVERAGE:
            most = self.density * MAX_COVERAGE / coverage
            raise ValueError(
                f"density = {self.density!r} is infeasible with obstacle_share = {share!r}: "
                f"the starts' exclusion discs would need {100 * coverage:.3g} % of the area "
                f"clear of obstacles ({100 * free:.3g} % of the square), more than "
                f"MAX_COVERAGE = {100 * MAX_COVERAGE:g} % (random placement jams near 55 %); "
                f"use density <= {most:.4g}, or a lower obstacle_share")

    # --- the geometry -----------------------------------------------------------------------
    @property
    def side(self) -> float:
        """Side s of the square [m]: ``√(N·πR²/density)``."""
        return math.sqrt(self.n_agents * math.pi * self.detection_radius ** 2 / self.density)

    @property
    def separation(self) -> float:
        """Least distance between two starts and between two goals [m]: 4 body radii, 2d."""
        return SEPARATION_RADII * 0.5 * float(_IROBOT.d)

    @property
    def clearance(self) -> float:
        """Least distance from a start or goal to an obstacle centre [m]: :attr:`separation`
        + D/2 (4 body radii from the surface: body radius + obstacle radius + 3 body radii)."""
        return self.separation + 0.5 * self.obstacle_diameter

    @property
    def n_obstacles(self) -> int:
        """Number of discs [-]: ``round(obstacle_share·s²/(π·D²/4))``."""
        disc = math.pi * self.obstacle_diameter ** 2 / 4
        return int(round(self.obstacle_share * self.side ** 2 / disc))

    @property
    def free_share(self) -> float:
        """Expected share [-] of the square farther than :attr:`clearance` from every
        obstacle centre: ``exp(−M·π·clearance²/s²)`` for M independent uniform centres (edge
        effects neglected, which leaves more room)."""
        return math.exp(-self.n_obstacles * math.pi * self.clearance ** 2 / self.side ** 2)

    @property
    def coverage(self) -> float:
        """Expected share [-] of the obstacle-free area that N exclusion discs of radius half
        the separation cover: ``N·π(separation/2)²/(s²·free_share)``; refused above
        :data:`MAX_COVERAGE`."""
        return (self.n_agents * math.pi * (0.5 * self.separation) ** 2
                / (self.side ** 2 * self.free_share))

    @property
    def free_speed(self) -> float:
        """v_free = G/k = mu_bar/k [m/s]: the front point's terminal speed under law (10) far
        from its set-point (η of Lemma 2.2, 0.19 m/s for the iRobot Create)."""
        return float(_IROBOT.mu_bar) / float(_IROBOT.k)

    @property
    def episode_duration(self) -> float:
        """Episode length [s]: ``duration``, or ``horizon_factor·√2·s/v_free``."""
        if self.duration is not None:
            return float(self.duration)
        return self.horizon_factor * math.sqrt(2.0) * self.side / self.free_speed

    @property
    def arena(self) -> float:
        """Arena half-width W [m]: s/2 plus :data:`~._common.ARENA_MARGIN`."""
        return 0.5 * self.side + ARENA_MARGIN

    # --- the episodes -----------------------------------------------------------------------
    def layout(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """One episode's geometry from ``rng``: ``obstacles`` ``(M, 2)``, ``starts`` ``(N,
        2)`` (centroids) and ``goals`` ``(N, 2)`` (front-point set-points) [m], ``headings``
        ``(N,)`` [rad]; O(N) (:func:`place_points`), no Scenario built (so no entity limit).

        Raises:
            ValueError: when the starts or goals do not fit (see :func:`place_points`).
        """
        half = 0.5 * self.side
        obstacles = rng.uniform(-half, half, (self.n_obstacles, 2))
        starts, goals = (
            place_points(rng, self.n_agents, self.side, self.separation, obstacles,
                         self.clearance, what=f"{what} (density = {self.density})")
            for what in ("starts", "goals"))
        headings = rng.uniform(-np.pi, np.pi, self.n_agents)
        return {"obstacles": obstacles, "starts": starts, "goals": goals, "headings": headings}

    def sample(self, rng: np.random.Generator) -> Scenario:
        """One episode, its random draws from ``rng`` (see the class docstring)."""
        lay = self.layout(rng)
        sensing = SensingModel(delay=self.delay, noise_radius=self.noise)
        G = float(_IROBOT.mu_bar)
        agents = tuple(
            AgentSpec(params=_IROBOT, reference=SetPoint((float(g[0]), float(g[1]))),
                      initial_state=(float(s[0]), float(s[1]), float(h), 0.0, 0.0),
                      G=G, kappa=self.KAPPA, shield=True, R=self.detection_radius,
                      r_star=self.R_STAR, sensing=sensing, mode="cooperative")
            for s, g, h in zip(lay["starts"], lay["goals"], lay["headings"], strict=True))
        obstacles = tuple(Obstacle((float(c[0]), float(c[1])), self.obstacle_diameter)
                          for c in lay["obstacles"])
        return Scenario(self.name, agents, obstacles, duration=self.episode_duration,
                        arena=self.arena, until_horizon=True,
                        description=f"{self.n_agents} vehicles to random goals among "
                                    f"{len(obstacles)} discs")

    def bounds(self) -> dict[str, float]:
        """Arena [m]; set-points have zero reference velocity and acceleration."""
        return {"arena": self.arena, "ref_velocity": 0.0, "ref_acceleration": 0.0}
