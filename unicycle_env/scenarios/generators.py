"""Scenario generators for research: each is a dataclass of options whose :meth:`sample` draws
an episode (a :class:`~unicycle_env.scenarios.base.Scenario`) from the injected rng.

* ``circle``: one vehicle on a random circle, no obstacles (the obstacle-free tracking task).
* ``crossing``: N vehicles swap places across a circle (set-points at the antipodes), all
  avoiding cooperatively — the symmetric deadlock case of Remark 4.4.
* ``clutter``: one vehicle on a circle among random static discs.
* ``intruder``: one vehicle on a circle crossed by a scripted non-cooperative mover.

Vehicles are the paper's iRobot Create (Table 2). Starts are outside every detection region,
so outside the conflict and avoidance regions the theorems assume.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..params import PRESETS, VehicleParams
from ..sensing import SensingModel
from ..trajectories import Circle, Lissajous, SetPoint
from .base import MAX_AGENTS, MAX_OBSTACLES, AgentSpec, Mover, Obstacle, Scenario

__all__ = ["feasible_omega", "CircleTracking", "Crossing", "Clutter", "Intruder", "GENERATORS"]

_IROBOT = PRESETS["irobot-create"]


OPTION_MAX = 1e6
"""Largest value of any generator option in its unit (m, s, 1/s², …) unless it has a tighter
bound: far beyond any sensible scene, and it keeps every derived quantity finite."""


def _positive(name, value, *, integer=False, minimum=None, maximum=None, limit_name=None):
    if maximum is None:
        maximum, limit_name = OPTION_MAX, "OPTION_MAX"
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if integer:
        ok = ok and int(value) == value
    lo = 0 if minimum is None else minimum
    if (not ok or value < lo or (minimum is None and value <= 0)
            or (maximum is not None and value > maximum)):
        kind = "an integer" if integer else "a number"
        bound = f">= {minimum}" if minimum is not None else "> 0"
        if maximum is not None:
            bound += f" and <= {maximum} ({limit_name})"
        raise ValueError(f"{name} must be {kind} {bound}, got {value!r}")


def feasible_omega(radius: float, p: VehicleParams, G: float, fraction: float) -> float:
    """Angular rate [rad/s] whose circle uses ``fraction`` of Theorem 3.1's budget mu_bar − G."""
    budget = fraction * (float(p.mu_bar) - G)
    k = float(p.k)
    # radius·ω·sqrt(ω² + k²) = budget, solved for ω² (a quadratic in ω²).
    a = (budget / radius) ** 2
    w2 = 0.5 * (-k**2 + math.sqrt(k**4 + 4 * a))
    return math.sqrt(w2)


@dataclasses.dataclass(frozen=True)
class CircleTracking:
    """One vehicle tracking a circle of random radius, phase and direction.

    Attributes:
        radius_range: (min, max) circle radius [m].
        speed_fraction: share of Theorem 3.1's budget the reference uses, in (0, 1].
        G: tracking bound [m/s^2]; kappa: gain of (23) [1/s^2].
        duration: episode length [s].
    """

    radius_range: tuple[float, float] = (0.8, 1.5)
    speed_fraction: float = 0.8
    G: float = 0.7
    kappa: float = 3.0
    duration: float = 60.0
    name: str = "circle"

    def __post_init__(self) -> None:
        lo, hi = self.radius_range
        _positive("radius_range[0]", lo)
        _positive("radius_range[1]", hi)
        if not hi >= lo:
            raise ValueError(
                f"radius_range must be (min, max) with max >= min, got {self.radius_range}")
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction must lie in (0, 1], got {self.speed_fraction!r}")
        if not 0 < self.G < float(_IROBOT.mu_bar):
            raise ValueError(
                f"G must lie in (0, mu_bar = {float(_IROBOT.mu_bar):.4g}), got {self.G!r}")
        _positive("kappa", self.kappa)
        _positive("duration", self.duration)

    def sample(self, rng: np.random.Generator) -> Scenario:
        radius = float(rng.uniform(*self.radius_range))
        w = feasible_omega(radius, _IROBOT, self.G, self.speed_fraction)
        w = w if rng.random() < 0.5 else -w
        start = rng.uniform(-0.5, 0.5, 2)
        ref = Circle(radius, w, phase=rng.uniform(-np.pi, np.pi))
        agent = AgentSpec(params=_IROBOT, reference=ref,
                          initial_state=(start[0], start[1], rng.uniform(-np.pi, np.pi), 0, 0),
                          G=self.G, kappa=self.kappa, shield=False)
        return Scenario(self.name, (agent,), duration=self.duration,
                        arena=self.radius_range[1] + 1.5,
                        description="one vehicle on a random circle, no obstacles")

    def bounds(self) -> dict[str, float]:
        radii = np.linspace(*self.radius_range, 201)
        w = np.array([feasible_omega(r, _IROBOT, self.G, self.speed_fraction) for r in radii])
        return {"arena": self.radius_range[1] + 1.5, "ref_velocity": float(np.max(radii * w)),
                "ref_acceleration": float(np.max(radii * w**2))}


@dataclasses.dataclass(frozen=True)
class Crossing:
    """N vehicles on a circle swap to the antipodal points, all avoiding cooperatively.

    Attributes:
        n_agents: N, an integer in ``[2, MAX_AGENTS]`` (256, :data:`~.base.MAX_AGENTS`).
        radius: radius of the start circle [m].
        jitter: random start angle perturbation [rad] (0 keeps the exact symmetry).
        delay: sensing delay [s]; noise: disc noise radius [m].
        detection_radius: R of every vehicle [m].
        duration: episode length [s].
    """

    n_agents: int = 4
    radius: float = 1.5
    jitter: float = 0.05
    delay: float = 0.2
    noise: float = 0.02
    detection_radius: float = 0.75
    duration: float = 60.0
    name: str = "crossing"

    def __post_init__(self) -> None:
        _positive("n_agents", self.n_agents, integer=True, minimum=2, maximum=MAX_AGENTS,
                  limit_name="MAX_AGENTS")
        _positive("radius", self.radius)
        _positive("jitter", self.jitter, minimum=0)
        _positive("delay", self.delay, minimum=0)
        _positive("noise", self.noise, minimum=0)
        _positive("detection_radius", self.detection_radius)
        _positive("duration", self.duration)
        spacing = (2 * self.radius * math.sin(math.pi / self.n_agents)
                   - 2 * self.jitter * self.radius)
        need = self.detection_radius + float(_IROBOT.L)
        if spacing <= need:
            raise ValueError(
                f"radius = {self.radius} m is too small for n_agents = {self.n_agents}: the "
                f"starts must be more than R + L = {need:.3f} m apart (now {spacing:.3f} m)"
            )

    def sample(self, rng: np.random.Generator) -> Scenario:
        n = int(self.n_agents)
        ang = 2 * np.pi * np.arange(n) / n + rng.uniform(-self.jitter, self.jitter, n)
        agents = []
        for a in ang:
            start = self.radius * np.array([np.cos(a), np.sin(a)])
            goal = -start
            heading = float(np.arctan2(goal[1] - start[1], goal[0] - start[0]))
            agents.append(AgentSpec(
                params=_IROBOT, reference=SetPoint(tuple(goal)),
                initial_state=(start[0], start[1], heading, 0.0, 0.0),
                G=float(_IROBOT.mu_bar), kappa=6.0, shield=True, R=self.detection_radius,
                r_star=0.453,
                sensing=SensingModel(delay=self.delay, noise_radius=self.noise),
                mode="cooperative"))
        return Scenario(self.name, tuple(agents), duration=self.duration,
                        arena=self.radius + 1.5, description=f"{n} vehicles swap places")

    def bounds(self) -> dict[str, float]:
        return {"arena": self.radius + 1.5, "ref_velocity": 0.0, "ref_acceleration": 0.0}


@dataclasses.dataclass(frozen=True)
class Clutter:
    """One vehicle on a circle among ``n_obstacles`` random static discs near its path.

    Attributes:
        n_obstacles: number of discs, an integer in ``[1, MAX_OBSTACLES]`` (256,
            :data:`~.base.MAX_OBSTACLES`); obstacle_diameter [m].
        radius: reference circle radius [m]; noise: sensing disc-noise radius [m].
        duration: episode length [s].
    """

    n_obstacles: int = 4
    obstacle_diameter: float = 0.33
    radius: float = 1.5
    noise: float = 0.05
    duration: float = 90.0
    name: str = "clutter"

    def __post_init__(self) -> None:
        _positive("n_obstacles", self.n_obstacles, integer=True, minimum=1,
                  maximum=MAX_OBSTACLES, limit_name="MAX_OBSTACLES")
        _positive("obstacle_diameter", self.obstacle_diameter)
        _positive("radius", self.radius)
        _positive("noise", self.noise, minimum=0)
        _positive("duration", self.duration)

    def sample(self, rng: np.random.Generator) -> Scenario:
        w = feasible_omega(self.radius, _IROBOT, 0.7, 0.8)
        phase = float(rng.uniform(-np.pi, np.pi))
        start_angle = phase
        # Obstacles on the path, away from the start, never overlapping each other.
        obstacles: list[Obstacle] = []
        for _ in range(1000 * self.n_obstacles):
            if len(obstacles) == self.n_obstacles:
                break
            a = start_angle + rng.uniform(0.6, 2 * np.pi - 0.6)
            rr = self.radius + rng.uniform(-0.3, 0.3)
            c = (float(rr * np.cos(a)), float(rr * np.sin(a)))
            if all(math.dist(c, o.center) > self.obstacle_diameter + 0.9 for o in obstacles):
                obstacles.append(Obstacle(c, self.obstacle_diameter))
        if len(obstacles) < self.n_obstacles:
            raise ValueError(f"n_obstacles = {self.n_obstacles} discs do not fit around a "
                             f"circle of radius {self.radius} m; use fewer or a larger radius")
        start = self.radius * np.array([np.cos(start_angle), np.sin(start_angle)])
        agent = AgentSpec(params=_IROBOT, reference=Circle(self.radius, w, phase=phase),
                          initial_state=(start[0], start[1], phase + np.pi / 2, 0.0, 0.0),
                          G=0.7, kappa=3.0, shield=True, R=0.75,
                          sensing=SensingModel(noise_radius=self.noise))
        return Scenario(self.name, (agent,), tuple(obstacles), duration=self.duration,
                        arena=self.radius + 1.5, description="one vehicle among static discs")

    def bounds(self) -> dict[str, float]:
        w = feasible_omega(self.radius, _IROBOT, 0.7, 0.8)
        return {"arena": self.radius + 1.5, "ref_velocity": self.radius * w,
                "ref_acceleration": self.radius * w**2}


@dataclasses.dataclass(frozen=True)
class Intruder:
    """One vehicle on a circle, crossed back and forth by a scripted non-cooperative mover.

    Attributes:
        intruder_speed: the mover's peak speed [m/s] (its path is ``[A sin(ωt), y0]``).
        radius: reference circle radius [m]; delay: sensing delay [s].
        duration: episode length [s].
    """

    intruder_speed: float = 0.1
    radius: float = 1.2
    delay: float = 0.2
    duration: float = 90.0
    name: str = "intruder"

    def __post_init__(self) -> None:
        _positive("intruder_speed", self.intruder_speed)
        _positive("radius", self.radius)
        _positive("delay", self.delay, minimum=0)
        _positive("duration", self.duration)

    def sample(self, rng: np.random.Generator) -> Scenario:
        w = feasible_omega(self.radius, _IROBOT, 0.7, 0.8)
        amp = self.radius + 0.8
        y0 = float(rng.uniform(-0.5, 0.5) * self.radius)
        path = Lissajous(center=(0.0, y0), amp=(amp, 0.0),
                         freq=(self.intruder_speed / amp, 0.0),
                         phase=(float(rng.uniform(-np.pi, np.pi)), 0.0))
        mover = Mover(path, 0.33)
        start = np.array([self.radius, 0.0])
        agent = AgentSpec(params=_IROBOT, reference=Circle(self.radius, w),
                          initial_state=(start[0], start[1], np.pi / 2, 0.0, 0.0),
                          G=0.7, kappa=3.0, shield=True, R=0.75,
                          sensing=SensingModel(delay=self.delay), mode="noncooperative")
        return Scenario(self.name, (agent,), movers=(mover,), duration=self.duration,
                        arena=amp + 1.0, description="one vehicle crossed by a mover")

    def bounds(self) -> dict[str, float]:
        w = feasible_omega(self.radius, _IROBOT, 0.7, 0.8)
        return {"arena": self.radius + 1.8, "ref_velocity": self.radius * w,
                "ref_acceleration": self.radius * w**2}


GENERATORS = {"circle": CircleTracking, "crossing": Crossing, "clutter": Clutter,
              "intruder": Intruder}
