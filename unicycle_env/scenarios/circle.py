"""``circle``: one vehicle on a random circle, no obstacles (the obstacle-free tracking task)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..trajectories import Circle
from ._common import (
    _IROBOT,
    ARENA_MARGIN,
    SPEED_FRACTION,
    TRACKING_G,
    TRACKING_KAPPA,
    _positive,
    feasible_omega,
)
from .base import AgentSpec, Scenario
from .registry import register_scenario, scenario_option

__all__ = ["CircleTracking"]


@register_scenario("circle", renamed={"radius_range": "min_radius and max_radius [m]"})
@dataclasses.dataclass(frozen=True)
class CircleTracking:
    """One vehicle tracking a circle of random radius, phase and direction.

    Each episode draws the radius uniformly from ``[min_radius, max_radius]`` [m] (these two
    replace the former tuple ``radius_range``), a phase, a direction, and a start within 0.5 m
    of the centre.

    Attributes:
        min_radius, max_radius: bounds of the circle radius [m], ``max_radius >= min_radius``.
        speed_fraction: share of Theorem 3.1's budget the reference uses, in (0, 1] [-].
        G: tracking bound [m/s^2]; kappa: gain of (23) [1/s^2].
        duration: episode length [s].
    """

    min_radius: float = scenario_option(0.8, "m", "smallest circle radius drawn")
    max_radius: float = scenario_option(1.5, "m", "largest circle radius drawn (>= min_radius)")
    speed_fraction: float = scenario_option(
        SPEED_FRACTION, "-", "share of Theorem 3.1's budget mu_bar - G the reference uses, (0, 1]")
    G: float = scenario_option(TRACKING_G, "m/s^2", "tracking bound G, in (0, mu_bar)")
    kappa: float = scenario_option(TRACKING_KAPPA, "1/s^2", "gain kappa of the tracking law (23)")
    duration: float = scenario_option(60.0, "s", "episode length")
    name: str = "circle"

    def __post_init__(self) -> None:
        _positive("min_radius", self.min_radius)
        _positive("max_radius", self.max_radius)
        if not self.max_radius >= self.min_radius:
            raise ValueError(f"max_radius must be >= min_radius = {self.min_radius!r} m, got "
                             f"{self.max_radius!r}")
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction must lie in (0, 1], got {self.speed_fraction!r}")
        if not 0 < self.G < float(_IROBOT.mu_bar):
            raise ValueError(
                f"G must lie in (0, mu_bar = {float(_IROBOT.mu_bar):.4g}), got {self.G!r}")
        _positive("kappa", self.kappa)
        _positive("duration", self.duration)

    def omega_at(self, radius: float) -> float:
        """Angular rate [rad/s] (unsigned) of a circle of ``radius`` [m]."""
        return feasible_omega(radius, _IROBOT, self.G, self.speed_fraction)

    @property
    def arena(self) -> float:
        """Arena half-width W [m]: the largest circle plus :data:`~._common.ARENA_MARGIN`."""
        return self.max_radius + ARENA_MARGIN

    def sample(self, rng: np.random.Generator) -> Scenario:
        """One episode, its random draws from ``rng`` (see the class docstring)."""
        radius = float(rng.uniform(self.min_radius, self.max_radius))
        w = self.omega_at(radius)
        w = w if rng.random() < 0.5 else -w
        start = rng.uniform(-0.5, 0.5, 2)
        ref = Circle(radius, w, phase=rng.uniform(-np.pi, np.pi))
        agent = AgentSpec(params=_IROBOT, reference=ref,
                          initial_state=(start[0], start[1], rng.uniform(-np.pi, np.pi), 0, 0),
                          G=self.G, kappa=self.kappa, shield=True)
        return Scenario(self.name, (agent,), duration=self.duration, arena=self.arena,
                        description="one vehicle on a random circle, no obstacles")

    def bounds(self) -> dict[str, float]:
        """Arena [m] and the largest reference speed [m/s] and acceleration [m/s^2] over every
        radius in ``[min_radius, max_radius]``."""
        radii = np.linspace(self.min_radius, self.max_radius, 201)
        w = np.array([self.omega_at(r) for r in radii])
        return {"arena": self.arena, "ref_velocity": float(np.max(radii * w)),
                "ref_acceleration": float(np.max(radii * w**2))}
