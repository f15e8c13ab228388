"""``crossing``: N vehicles swap places across a circle (set-points at the antipodes), all
avoiding cooperatively — the symmetric deadlock case of Remark 4.4."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from ..sensing import SensingModel
from ..trajectories import SetPoint
from ._common import _IROBOT, ARENA_MARGIN, DETECTION_RADIUS, _positive
from .base import MAX_AGENTS, AgentSpec, Scenario
from .registry import register_scenario, scenario_option

__all__ = ["Crossing"]


@register_scenario("crossing")
@dataclasses.dataclass(frozen=True)
class Crossing:
    """N vehicles on a circle swap to the antipodal points, all avoiding cooperatively.

    Attributes:
        n_agents: N, an integer in ``[2, MAX_AGENTS]`` (256, :data:`~.base.MAX_AGENTS`) [-].
        radius: radius of the start circle [m].
        jitter: random start angle perturbation [rad] (0 keeps the exact symmetry).
        delay: sensing delay [s]; noise: disc noise radius [m].
        detection_radius: R of every vehicle [m].
        duration: episode length [s].
    """

    n_agents: int = scenario_option(4, "-", "number of vehicles N, in [2, MAX_AGENTS]")
    radius: float = scenario_option(1.5, "m", "radius of the circle the vehicles start on")
    jitter: float = scenario_option(0.05, "rad", "random start angle perturbation (0: exact "
                                                 "symmetry)")
    delay: float = scenario_option(0.2, "s", "sensing delay")
    noise: float = scenario_option(0.02, "m", "radius of the uniform disc noise of sensing")
    detection_radius: float = scenario_option(DETECTION_RADIUS, "m",
                                              "detection radius R of every vehicle")
    duration: float = scenario_option(60.0, "s", "episode length")
    name: str = "crossing"

    KAPPA: ClassVar[float] = 6.0
    """Gain κ of (23) of every vehicle [1/s^2]."""
    R_STAR: ClassVar[float] = 0.453
    """Antitarget radius r* of every vehicle [m]."""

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

    @property
    def arena(self) -> float:
        """Arena half-width W [m]: the start circle plus :data:`~._common.ARENA_MARGIN`."""
        return self.radius + ARENA_MARGIN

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
                G=float(_IROBOT.mu_bar), kappa=self.KAPPA, shield=True,
                R=self.detection_radius, r_star=self.R_STAR,
                sensing=SensingModel(delay=self.delay, noise_radius=self.noise),
                mode="cooperative"))
        return Scenario(self.name, tuple(agents), duration=self.duration,
                        arena=self.arena, description=f"{n} vehicles swap places")

    def bounds(self) -> dict[str, float]:
        """Arena [m]; set-points have zero reference velocity and acceleration."""
        return {"arena": self.arena, "ref_velocity": 0.0, "ref_acceleration": 0.0}
