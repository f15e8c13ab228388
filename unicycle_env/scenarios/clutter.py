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
"""Most discs of ``clutter`` (its rejection placement draws a disc at most ``TRIES`` times, O(n)
each; a count that does not fit is refused within about 0.05 s)."""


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
            ``goals`` scenario's) [-]; obstacle_diameter [m]. A count the circle's band
            cannot hold, or that jams one of :attr:`TRIALS` first placements, is refused when
            the scenario is made (up to 5 discs of 0.33 m at the default radius, not 6).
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
    """Draws per disc [-] before the placement counts as jammed and starts over."""
    RESTARTS: ClassVar[int] = 20
    """Placements started over [-] before a "do not fit" ``ValueError``."""
    TRIALS: ClassVar[int] = 8
    """First placements tried at construction [-]: a count that jams in one is refused."""

    def __post_init__(self) -> None:
        _positive("n_obstacles", self.n_obstacles, integer=True, minimum=1,
                  maximum=CLUTTER_MAX_OBSTACLES, limit_name="CLUTTER_MAX_OBSTACLES")
        _positive("obstacle_diameter", self.obstacle_diameter)
        _positive("radius", self.radius)
        _positive("noise", self.noise, minimum=0)
        _positive("duration", self.duration)
        # Refused here, not at a reset: more discs than the band along the circle can hold
        # (each keeps a disc of half the spacing to itself), or a count that jams one of
        # TRIALS first placements. With all of them placed at the first attempt the chance of
        # a jam is below 1 − 0.05^(1/TRIALS) = 0.31 (95 % confidence), so a reset's RESTARTS
        # attempts all jam with probability below 0.31^20 ≈ 1e-10.
        spacing = self.obstacle_diameter + self.GAP
        arc = (2 * np.pi - 2 * self.START_CLEARANCE) * self.radius
        room = (arc + spacing) * (2 * self.RADIAL_SPREAD + spacing) / (np.pi * spacing**2 / 4)
        if self.n_obstacles > room or any(
                self._place(np.random.default_rng(k), 0.0, restarts=1) is None
                for k in range(self.TRIALS)):
            raise ValueError(f"n_obstacles = {self.n_obstacles} discs of {self.obstacle_diameter} "
                             f"m do not fit around a circle of radius {self.radius} m (centres "
                             f"more than {spacing:g} m apart); use fewer, smaller discs or a "
                             "larger radius")
        try:  # a trial episode: discs too large for the start, or the arena, are refused here
            self.sample(np.random.default_rng(0))
        except ValueError as exc:
            raise ValueError(f"clutter with these options cannot start an episode: {exc}") from None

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
        obstacles = self._place(rng, start_angle)
        if obstacles is None:  # (the trial at construction placed them: rare)
            raise ValueError(f"n_obstacles = {self.n_obstacles} discs did not fit around the "
                             f"circle in {self.RESTARTS} placements; use fewer or a larger "
                             "radius")
        start = self.radius * np.array([np.cos(start_angle), np.sin(start_angle)])
        agent = AgentSpec(params=_IROBOT, reference=Circle(self.radius, w, phase=phase),
                          initial_state=(start[0], start[1], phase + np.pi / 2, 0.0, 0.0),
                          G=TRACKING_G, kappa=TRACKING_KAPPA, shield=True, R=DETECTION_RADIUS,
                          sensing=SensingModel(noise_radius=self.noise))
        return Scenario(self.name, (agent,), tuple(obstacles), duration=self.duration,
                        arena=self.arena, description="one vehicle among static discs")

    def _place(self, rng: np.random.Generator, start_angle: float,
               restarts: int | None = None) -> list[Obstacle] | None:
        """The discs on the path, away from the start, never overlapping each other: random
        sequential addition, a disc drawn until it fits (at most :attr:`TRIES` draws, else the
        placement jammed and starts over; None after ``restarts``, default
        :attr:`RESTARTS`)."""
        for _ in range(self.RESTARTS if restarts is None else restarts):
            obstacles: list[Obstacle] = []
            while len(obstacles) < self.n_obstacles:
                for _ in range(self.TRIES):
                    a = start_angle + rng.uniform(self.START_CLEARANCE,
                                                  2 * np.pi - self.START_CLEARANCE)
                    rr = self.radius + rng.uniform(-self.RADIAL_SPREAD, self.RADIAL_SPREAD)
                    c = (float(rr * np.cos(a)), float(rr * np.sin(a)))
                    if all(math.dist(c, o.center) > self.obstacle_diameter + self.GAP
                           for o in obstacles):
                        obstacles.append(Obstacle(c, self.obstacle_diameter))
                        break
                else:
                    break  # jammed
            if len(obstacles) == self.n_obstacles:
                return obstacles
        return None

    def bounds(self) -> dict[str, float]:
        """Arena [m], reference speed [m/s] and acceleration [m/s^2] of the circle."""
        w = self.omega
        return {"arena": self.arena, "ref_velocity": self.radius * w,
                "ref_acceleration": self.radius * w**2}
