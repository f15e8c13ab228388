"""``clutter``: one vehicle on a circle among random static discs near its path."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from ..sensing import SensingModel
from ..trajectories import Circle
from ._common import (
    _IROBOT,
    ARENA_MARGIN,
    DETECTION_RADIUS,
    SPEED_FRACTION,
    TRACKING_G,
    TRACKING_KAPPA,
    _positive,
    feasible_omega,
)
from .base import AgentSpec, Obstacle, Scenario
from .registry import register_scenario, scenario_option

__all__ = ["Clutter", "CLUTTER_MAX_OBSTACLES"]


CLUTTER_MAX_OBSTACLES = 256
"""Most discs of ``clutter`` (its rejection placement costs up to ``TRIES·n`` tries of O(n)
each: 256 take about 1.5 s before a clear "do not fit" error)."""


@register_scenario("clutter")
@dataclasses.dataclass(frozen=True)
class Clutter:
    """One vehicle on a circle among ``n_obstacles`` random static discs near its path.

    The vehicle tracks the circle with G = :data:`~._common.TRACKING_G`, κ =
    :data:`~._common.TRACKING_KAPPA` at :data:`~._common.SPEED_FRACTION` of Theorem 3.1's
    budget, and shields with R = :data:`~._common.DETECTION_RADIUS`.

    Attributes:
        n_obstacles: number of discs, an integer in ``[1, CLUTTER_MAX_OBSTACLES]`` (256:
            discs placed by rejection along one circle; many obstacles at a density are the
            ``goals`` scenario's) [-]; obstacle_diameter [m].
        radius: reference circle radius [m]; noise: sensing disc-noise radius [m].
        duration: episode length [s].
    """

    n_obstacles: int = scenario_option(4, "-",
                                       "number of static discs, in [1, CLUTTER_MAX_OBSTACLES]")
    obstacle_diameter: float = scenario_option(0.33, "m", "diameter of every disc")
    radius: float = scenario_option(1.5, "m", "reference circle radius")
    noise: float = scenario_option(0.05, "m", "radius of the uniform disc noise of sensing")
    duration: float = scenario_option(90.0, "s", "episode length")
    name: str = "clutter"

    START_CLEARANCE: ClassVar[float] = 0.6
    """No disc within this angle [rad] of the start, along the circle."""
    RADIAL_SPREAD: ClassVar[float] = 0.3
    """Disc centres lie within this distance [m] of the circle."""
    GAP: ClassVar[float] = 0.9
    """Disc centres are more than ``obstacle_diameter + GAP`` [m] apart."""
    TRIES: ClassVar[int] = 1000
    """Placement tries per disc [-] before a "do not fit" ``ValueError``."""

    def __post_init__(self) -> None:
        _positive("n_obstacles", self.n_obstacles, integer=True, minimum=1,
                  maximum=CLUTTER_MAX_OBSTACLES, limit_name="CLUTTER_MAX_OBSTACLES")
        _positive("obstacle_diameter", self.obstacle_diameter)
        _positive("radius", self.radius)
        _positive("noise", self.noise, minimum=0)
        _positive("duration", self.duration)

    @property
    def omega(self) -> float:
        """Angular rate of the reference circle [rad/s]."""
        return feasible_omega(self.radius, _IROBOT, TRACKING_G, SPEED_FRACTION)

    @property
    def arena(self) -> float:
        """Arena half-width W [m]: the circle plus :data:`~._common.ARENA_MARGIN`."""
        return self.radius + ARENA_MARGIN

    def sample(self, rng: np.random.Generator) -> Scenario:
        """One episode, its random draws from ``rng`` (see the class docstring)."""
        w = self.omega
        phase = float(rng.uniform(-np.pi, np.pi))
        start_angle = phase
        # Obstacles on the path, away from the start, never overlapping each other.
        obstacles: list[Obstacle] = []
        for _ in range(self.TRIES * self.n_obstacles):
            if len(obstacles) == self.n_obstacles:
                break
            a = start_angle + rng.uniform(self.START_CLEARANCE,
                                          2 * np.pi - self.START_CLEARANCE)
            rr = self.radius + rng.uniform(-self.RADIAL_SPREAD, self.RADIAL_SPREAD)
            c = (float(rr * np.cos(a)), float(rr * np.sin(a)))
            if all(math.dist(c, o.center) > self.obstacle_diameter + self.GAP
                   for o in obstacles):
                obstacles.append(Obstacle(c, self.obstacle_diameter))
        if len(obstacles) < self.n_obstacles:
            raise ValueError(f"n_obstacles = {self.n_obstacles} discs do not fit around a "
                             f"circle of radius {self.radius} m; use fewer or a larger radius")
        start = self.radius * np.array([np.cos(start_angle), np.sin(start_angle)])
        agent = AgentSpec(params=_IROBOT, reference=Circle(self.radius, w, phase=phase),
                          initial_state=(start[0], start[1], phase + np.pi / 2, 0.0, 0.0),
                          G=TRACKING_G, kappa=TRACKING_KAPPA, shield=True, R=DETECTION_RADIUS,
                          sensing=SensingModel(noise_radius=self.noise))
        return Scenario(self.name, (agent,), tuple(obstacles), duration=self.duration,
                        arena=self.arena, description="one vehicle among static discs")

    def bounds(self) -> dict[str, float]:
        """Arena [m], reference speed [m/s] and acceleration [m/s^2] of the circle."""
        w = self.omega
        return {"arena": self.arena, "ref_velocity": self.radius * w,
                "ref_acceleration": self.radius * w**2}
