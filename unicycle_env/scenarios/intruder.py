"""``intruder``: one vehicle on a circle crossed back and forth by a scripted non-cooperative
mover."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from ..sensing import SensingModel
from ..trajectories import Circle, Lissajous
from ._common import (
    _IROBOT,
    DETECTION_RADIUS,
    SPEED_FRACTION,
    TRACKING_G,
    TRACKING_KAPPA,
    _positive,
    feasible_omega,
)
from .base import AgentSpec, Mover, Scenario
from .registry import register_scenario, scenario_option

__all__ = ["Intruder"]


@register_scenario("intruder")
@dataclasses.dataclass(frozen=True)
class Intruder:
    """One vehicle on a circle, crossed back and forth by a scripted non-cooperative mover.

    The mover's centre follows ``[A sin(ωt + ψ), y0]`` with amplitude A = ``radius +
    OVERSHOOT`` [m], ω = ``intruder_speed / A`` and ``y0`` drawn from ``±radius/2``; the arena
    is ``A + ARENA_MARGIN`` [m]. A draw whose mover would start within the detection radius R
    (+ :attr:`START_CLEARANCE`) of the vehicle is drawn again, so every episode starts outside
    the avoidance regions, as the theorems assume. The vehicle tracks and shields as in
    ``clutter``; its design assumes the mover's true speed bound (``other_speed`` =
    ``intruder_speed``: Theorem 4.1's speed condition and the delay's share of Δ).

    Attributes:
        intruder_speed: the mover's peak speed [m/s].
        radius: reference circle radius [m]; delay: sensing delay [s].
        duration: episode length [s].
    """

    intruder_speed: float = scenario_option(0.1, "m/s", "peak speed of the mover")
    radius: float = scenario_option(1.2, "m", "reference circle radius")
    delay: float = scenario_option(0.2, "s", "sensing delay")
    duration: float = scenario_option(90.0, "s", "episode length")
    name: str = "intruder"

    OVERSHOOT: ClassVar[float] = 0.8
    """How far the mover's path reaches beyond the circle [m]."""
    ARENA_MARGIN: ClassVar[float] = 1.0
    """Arena half-width beyond the mover's path [m]."""
    MOVER_DIAMETER: ClassVar[float] = 0.33
    """Body diameter of the mover [m]."""
    TRIES: ClassVar[int] = 1000
    """Draws of the mover's start before giving up (about one in four starts too close)."""
    START_CLEARANCE: ClassVar[float] = 0.1
    """How far beyond R [m] the mover starts from the vehicle's front point."""

    def __post_init__(self) -> None:
        _positive("intruder_speed", self.intruder_speed)
        _positive("radius", self.radius)
        _positive("delay", self.delay, minimum=0)
        _positive("duration", self.duration)

    @property
    def omega(self) -> float:
        """Angular rate of the reference circle [rad/s]."""
        return feasible_omega(self.radius, _IROBOT, TRACKING_G, SPEED_FRACTION)

    @property
    def amplitude(self) -> float:
        """Amplitude A of the mover's path [m]."""
        return self.radius + self.OVERSHOOT

    @property
    def arena(self) -> float:
        """Arena half-width W [m]: the mover's path plus :attr:`ARENA_MARGIN`."""
        return self.amplitude + self.ARENA_MARGIN

    def sample(self, rng: np.random.Generator) -> Scenario:
        """One episode, its random draws from ``rng`` (see the class docstring)."""
        w = self.omega
        amp = self.amplitude
        start = np.array([self.radius, 0.0])
        front = start + np.array([0.0, float(_IROBOT.L)])  # heading π/2
        clear = DETECTION_RADIUS + self.START_CLEARANCE
        for _ in range(self.TRIES):  # redraw a mover starting within R of the vehicle
            y0 = float(rng.uniform(-0.5, 0.5) * self.radius)
            path = Lissajous(center=(0.0, y0), amp=(amp, 0.0),
                             freq=(self.intruder_speed / amp, 0.0),
                             phase=(float(rng.uniform(-np.pi, np.pi)), 0.0))
            if np.linalg.norm(np.asarray(path(0.0)[0], float) - front) >= clear:
                break
        else:
            raise ValueError(f"intruder: no mover start {clear:.3g} m from the vehicle in "
                             f"{self.TRIES} draws")
        mover = Mover(path, self.MOVER_DIAMETER)
        agent = AgentSpec(params=_IROBOT, reference=Circle(self.radius, w),
                          initial_state=(start[0], start[1], np.pi / 2, 0.0, 0.0),
                          G=TRACKING_G, kappa=TRACKING_KAPPA, shield=True, R=DETECTION_RADIUS,
                          sensing=SensingModel(delay=self.delay),
                          other_speed=self.intruder_speed, mode="noncooperative")
        return Scenario(self.name, (agent,), movers=(mover,), duration=self.duration,
                        arena=self.arena, description="one vehicle crossed by a mover")

    def bounds(self) -> dict[str, float]:
        """Arena [m], reference speed [m/s] and acceleration [m/s^2] of the circle."""
        w = self.omega
        return {"arena": self.arena, "ref_velocity": self.radius * w,
                "ref_acceleration": self.radius * w**2}
