"""``crossing``: N vehicles swap places across a circle (set-points at the antipodes), all
avoiding cooperatively — the symmetric deadlock case of Remark 4.4.

:class:`AntipodalSwap` is what ``crossing`` and ``swap`` (:mod:`.swap`) share: the option
checks, the start circle, the vehicles and the bounds; each of them declares only its options
(their defaults) and, for ``swap``, how an automatic radius and duration are chosen.
"""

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

__all__ = ["AntipodalSwap", "Crossing", "START_RADIUS"]

START_RADIUS = 1.5
"""Radius [m] of ``crossing``'s start circle (its default) and the smallest automatic radius of
``swap``."""


@dataclasses.dataclass(frozen=True)
class AntipodalSwap:
    """N vehicles on a circle swap to the antipodal set-points, all avoiding cooperatively.

    Not a scenario itself: its options, with ``crossing``'s defaults, and their use, which a
    registered subclass inherits (overriding the defaults that differ and ``name``). Vehicle i
    starts at the angle ``2πi/N`` plus a uniform draw in ``[−jitter, jitter]`` on the circle of
    radius :attr:`start_radius`, heading for its set-point, the antipodal point; every vehicle is
    the iRobot Create with G = mu_bar, κ = :attr:`KAPPA`, r* = :attr:`R_STAR`, shields with the
    paper's law in cooperative mode and senses with ``delay`` and ``noise``.

    A subclass may let ``None`` mean automatic for ``radius`` and ``duration`` (its
    :attr:`AUTOMATIC` names them) and then defines :meth:`automatic_radius` and
    :meth:`automatic_duration`.

    Attributes:
        n_agents: N [-]; radius: of the start circle [m]; jitter: start angle perturbation
            [rad]; delay: sensing delay [s]; noise: disc noise radius [m]; detection_radius: R
            of every vehicle [m]; duration: episode length [s].
    """

    n_agents: int = scenario_option(4, "-", "number of vehicles N, in [2, MAX_AGENTS]")
    radius: float = scenario_option(START_RADIUS, "m",
                                    "radius of the circle the vehicles start on")
    jitter: float = scenario_option(0.05, "rad", "random start angle perturbation (0: exact "
                                                 "symmetry)")
    delay: float = scenario_option(0.2, "s", "sensing delay")
    noise: float = scenario_option(0.02, "m", "radius of the uniform disc noise of sensing")
    detection_radius: float = scenario_option(DETECTION_RADIUS, "m",
                                              "detection radius R of every vehicle")
    duration: float = scenario_option(60.0, "s", "episode length")
    name: str = "antipodal-swap"

    KAPPA: ClassVar[float] = 6.0
    """Gain κ of (23) of every vehicle [1/s^2]."""
    R_STAR: ClassVar[float] = 0.453
    """Antitarget radius r* of every vehicle [m]."""
    MAX_N: ClassVar[tuple[int, str]] = (MAX_AGENTS, "MAX_AGENTS")
    """The largest ``n_agents`` [-] and the name the error message gives it."""
    AUTOMATIC: ClassVar[tuple[str, ...]] = ()
    """Options (``radius``, ``duration``) for which ``None`` means automatic."""

    def __post_init__(self) -> None:
        limit, limit_name = self.MAX_N
        _positive("n_agents", self.n_agents, integer=True, minimum=2, maximum=limit,
                  limit_name=limit_name)
        self._check_automatic("radius")
        _positive("jitter", self.jitter, minimum=0)
        _positive("delay", self.delay, minimum=0)
        _positive("noise", self.noise, minimum=0)
        _positive("detection_radius", self.detection_radius)
        self._check_automatic("duration")
        if self.start_spacing(1.0) <= 0:
            raise ValueError(
                f"jitter must be < sin(pi/n_agents) = {math.sin(math.pi / self.n_agents):.4g} "
                f"rad for n_agents = {self.n_agents} (neighbouring starts could meet on any "
                f"circle), got {self.jitter!r}")
        spacing = self.start_spacing(self.start_radius)
        need = self.start_gap
        if spacing <= need:
            raise ValueError(
                f"radius = {self.radius} m is too small for n_agents = {self.n_agents}: the "
                f"starts must be more than R + L = {need:.3f} m apart (now {spacing:.3f} m)"
            )

    def _check_automatic(self, name: str) -> None:
        """``ValueError`` naming option ``name`` unless it is a number > 0, or None when it is
        one of :attr:`AUTOMATIC`."""
        value = getattr(self, name)
        if name not in self.AUTOMATIC:
            _positive(name, value)
        elif value is not None:
            try:
                _positive(name, value)
            except ValueError as exc:
                raise ValueError(str(exc).replace(", got", " or None (automatic), got", 1)) \
                    from None

    def start_spacing(self, radius: float) -> float:
        """Smallest distance [m] between neighbouring starts on a circle of ``radius`` [m] with
        the jitter: the chord ``2·radius·sin(π/N)`` less ``2·jitter·radius`` (each start moves
        by at most ``jitter·radius`` along the circle)."""
        return (2 * radius * math.sin(math.pi / self.n_agents)
                - 2 * self.jitter * radius)

    @property
    def start_gap(self) -> float:
        """R + L [m]: neighbouring starts must be farther apart than this."""
        return self.detection_radius + float(_IROBOT.L)

    @property
    def start_radius(self) -> float:
        """Radius of the start circle [m]: ``radius``, or :meth:`automatic_radius`."""
        return self.automatic_radius() if self.radius is None else self.radius

    @property
    def episode_duration(self) -> float:
        """Episode length [s]: ``duration``, or :meth:`automatic_duration`."""
        return self.automatic_duration() if self.duration is None else self.duration

    def automatic_radius(self) -> float:
        """Start radius [m] when ``radius`` is None (only in a subclass that allows it)."""
        raise NotImplementedError(f"{type(self).__name__} has no automatic radius")

    def automatic_duration(self) -> float:
        """Episode length [s] when ``duration`` is None (only in a subclass that allows it)."""
        raise NotImplementedError(f"{type(self).__name__} has no automatic duration")

    @property
    def arena(self) -> float:
        """Arena half-width W [m]: the start circle plus :data:`~._common.ARENA_MARGIN`."""
        return self.start_radius + ARENA_MARGIN

    def sample(self, rng: np.random.Generator) -> Scenario:
        """One episode, its random draws from ``rng`` (see the class docstring)."""
        n = int(self.n_agents)
        radius = self.start_radius
        ang = 2 * np.pi * np.arange(n) / n + rng.uniform(-self.jitter, self.jitter, n)
        agents = []
        for a in ang:
            start = radius * np.array([np.cos(a), np.sin(a)])
            goal = -start
            heading = float(np.arctan2(goal[1] - start[1], goal[0] - start[0]))
            agents.append(AgentSpec(
                params=_IROBOT, reference=SetPoint(tuple(goal)),
                initial_state=(start[0], start[1], heading, 0.0, 0.0),
                G=float(_IROBOT.mu_bar), kappa=self.KAPPA, shield=True,
                R=self.detection_radius, r_star=self.R_STAR,
                sensing=SensingModel(delay=self.delay, noise_radius=self.noise),
                mode="cooperative"))
        return Scenario(self.name, tuple(agents), duration=self.episode_duration,
                        arena=self.arena, description=f"{n} vehicles swap places")

    def bounds(self) -> dict[str, float]:
        """Arena [m]; set-points have zero reference velocity and acceleration."""
        return {"arena": self.arena, "ref_velocity": 0.0, "ref_acceleration": 0.0}


@register_scenario("crossing")
@dataclasses.dataclass(frozen=True)
class Crossing(AntipodalSwap):
    """N vehicles on a circle swap to the antipodal points, all avoiding cooperatively.

    The options and their defaults are :class:`AntipodalSwap`'s.

    Attributes:
        n_agents: N, an integer in ``[2, MAX_AGENTS]`` (4096, :data:`~.base.MAX_AGENTS`) [-].
        radius: radius of the start circle [m].
        jitter: random start angle perturbation [rad] (0 keeps the exact symmetry).
        delay: sensing delay [s]; noise: disc noise radius [m].
        detection_radius: R of every vehicle [m].
        duration: episode length [s].
    """

    name: str = "crossing"
