"""``swap``: the liveness benchmark — N = 2 … 16 vehicles on a circle swap to the antipodal
set-points (the classic test of reciprocal avoidance), all avoiding cooperatively.

The vehicles, the start circle and the checks are ``crossing``'s (:class:`.crossing.
AntipodalSwap`); ``swap`` differs in its defaults: the exact symmetry (``jitter = 0``, the
hardest case), and a radius and duration chosen for N, so that every N up to 16 runs out of
the box.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

from ._common import _IROBOT, OPTION_MAX
from .crossing import START_RADIUS, AntipodalSwap
from .registry import register_scenario, scenario_option

__all__ = ["Swap", "SWAP_MAX_AGENTS"]

SWAP_MAX_AGENTS = 16
"""Largest ``n_agents`` of ``swap`` [-]: the benchmark's range (issue 14); more vehicles on a
circle are ``crossing``'s, with a radius given."""


@register_scenario("swap")
@dataclasses.dataclass(frozen=True)
class Swap(AntipodalSwap):
    """The liveness benchmark: N vehicles on a circle swap to the antipodal set-points.

    Attributes:
        n_agents: N, an integer in ``[2, SWAP_MAX_AGENTS]`` (16) [-].
        radius: radius of the start circle [m]; ``None``: :meth:`automatic_radius`.
        jitter: random start angle perturbation [rad] (0, the default: the exact symmetry).
        delay: sensing delay [s]; noise: disc noise radius [m]; detection_radius: R of every
            vehicle [m] (``crossing``'s options and defaults, :class:`~.crossing.AntipodalSwap`).
        duration: episode length [s]; ``None``: :meth:`automatic_duration`.
    """

    n_agents: int = scenario_option(8, "-", "number of vehicles N, in [2, 16]")
    # (None: automatic, AUTOMATIC; AntipodalSwap's options are numbers)
    radius: float | None = scenario_option(  # type: ignore[assignment]
        None, "m", "radius of the start circle (None: the smallest keeping neighbouring starts "
                   "more than R + L apart, at least 1.5 m)")
    jitter: float = scenario_option(0.0, "rad", "random start angle perturbation (0: exact "
                                                "symmetry)")
    duration: float | None = scenario_option(  # type: ignore[assignment]
        None, "s", "episode length (None: 4 half-circle roundabouts of the start radius at the "
                   "speed bound eta)")
    name: str = "swap"

    MAX_N: ClassVar[tuple[int, str]] = (SWAP_MAX_AGENTS, "SWAP_MAX_AGENTS")
    AUTOMATIC: ClassVar[tuple[str, ...]] = ("radius", "duration")
    CLEARANCE: ClassVar[float] = 0.01
    """How much farther apart than R + L [m] the automatic radius puts neighbouring starts (the
    starts must be strictly farther apart; 1 cm keeps it so through rounding)."""
    ROUNDABOUT_FACTOR: ClassVar[float] = 4.0
    """Automatic duration in half-circle roundabouts of the start radius at the speed bound
    [-] (see :meth:`automatic_duration`)."""

    def automatic_radius(self) -> float:
        """The smallest radius [m], but at least :data:`~.crossing.START_RADIUS` (1.5 m), whose
        neighbouring starts are :attr:`CLEARANCE` more than R + L apart with the jitter (at
        R + L no vehicle senses a neighbour at the start): :meth:`start_spacing` is
        proportional to the radius. 1.5 m up to N = 10 with the defaults; 2.26 m at N = 16.

        Raises:
            ValueError: naming jitter, for a jitter of ``sin(π/N)`` or more (no radius can
                absorb it) or one so close to it that the radius would exceed OPTION_MAX.
        """
        per_metre = self.start_spacing(1.0)
        radius = (math.inf if per_metre <= 0
                  else max(START_RADIUS, (self.start_gap + self.CLEARANCE) / per_metre))
        if not radius <= OPTION_MAX:
            raise ValueError(
                f"jitter = {self.jitter!r} rad leaves no room for n_agents = {self.n_agents}: "
                f"it must be < sin(pi/n_agents) = {math.sin(math.pi / self.n_agents):.4g} rad "
                f"and small enough that the automatic radius stays <= {OPTION_MAX:g} m")
        return radius

    def automatic_duration(self) -> float:
        """Episode length [s]: :attr:`ROUNDABOUT_FACTOR` times ``π·r/η``, the time to go round
        half the start circle (radius r, the path of a roundabout about the centre, longer
        than the diameter 2r) at the front point's speed bound η = mu_bar/k (Lemma 2.2; 0.19
        m/s for the iRobot Create). The rest is for slowing near the others and for the final,
        exponential approach of law (10). It grows with r, so with N: 99 s up to N = 10, 150 s
        at N = 16."""
        return self.ROUNDABOUT_FACTOR * math.pi * self.start_radius / float(_IROBOT.eta)
