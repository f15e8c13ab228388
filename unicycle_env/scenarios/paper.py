"""The five scenarios of the paper, with the parameters of Tables 1 and 2.

What the paper leaves open, and the choices made here (notes §5):

* Example 2's references are figure-eights ``[3.0 sin ωt, 1.5 sin 2ωt]`` (notes §2).
* Δ is derived from each sensing model and the other agent's centroid speed bound η_j^c. The
  paper sizes η_j^c as F/k = 0.155 m/s in Example 2 (its Table 1 lists it as "η"), as the
  regulated 0.255 m/s in Experiments 1–2, and Table 2's Δ = 0.191 m with a 1.0 s delay implies
  0.191 m/s in Experiment 3 (≈ η = mu_bar/k = 0.190 m/s, the bound of
  :attr:`~unicycle_env.params.VehicleParams.centroid_speed_bound`). Those figures are used.
* ε is not tabulated; it is read off r_ε and r̄ (notes §3): 0.01 m (Example 1, Experiments 1–2),
  0.001 m (Example 2, r_ε = 0.408), 0.006 m (Experiment 3, r̄ = 0.511).
* Experiment 2 is designed "according to Theorem 4.1" as the paper says, so its mode is
  non-cooperative although both vehicles avoid.
* Initial states of Experiments 1–2 ("started outside of their circular paths") and 3 ("at
  opposite corners") are chosen outside each other's detection region; see each builder.
"""

from __future__ import annotations

import numpy as np

from ..params import PRESETS
from ..sensing import SensingModel
from ..trajectories import Circle, FigureEight, SetPoint
from .base import AgentSpec, Obstacle, Scenario
from .registry import register_fixed

__all__ = ["PAPER_SCENARIOS", "paper_scenario"]

_IROBOT = PRESETS["irobot-create"]
_EX2 = PRESETS["paper-example2"]


def example1() -> Scenario:
    """Example 1 (Section 6.1): one vehicle on a circle, two static obstacles, 0.2 m disc noise."""
    d = 0.33
    vehicle = AgentSpec(
        params=_IROBOT,
        reference=Circle(radius=1.5, omega=np.pi / 45.0),
        initial_state=(0.0, 0.0, np.pi / 2, 0.0, 0.0),
        G=0.7, kappa=3.0, R=0.75, r_star=0.443, r=0.443, theta=0.040, eps=0.01,
        sensing=SensingModel(noise_radius=0.2), other_speed=0.0, mode="noncooperative",
    )
    obstacles = (Obstacle((-1.5 - d / 2, 0.0), d), Obstacle((1.5 + d / 2, 0.0), d))
    return Scenario("paper-example1", (vehicle,), obstacles, duration=180.0, arena=2.5,
                    description="Example 1: one vehicle on a circle, two static obstacles")


def example2() -> Scenario:
    """Example 2 (Section 6.2): two cooperative vehicles on figure-eights, delays and noise."""
    w = np.pi / 230.0
    common = dict(params=_EX2, kappa=3.0, R=0.75, r_star=0.407, r=0.407, eps=0.001,
                  other_speed=0.155, mode="cooperative")
    v1 = AgentSpec(reference=FigureEight(A=3.0, B=1.5, omega=w),
                   initial_state=(-0.5, -0.25, np.pi / 2, 0.0, 0.0), G=0.469, theta=0.070,
                   sensing=SensingModel(delay=1.0, noise_radius=0.1), **common)
    v2 = AgentSpec(reference=FigureEight(A=-2.5, B=-1.25, omega=w),
                   initial_state=(0.25, 0.25, -np.pi / 4, 0.0, 0.0), G=0.273, theta=0.076,
                   sensing=SensingModel(delay=1.25, noise_radius=0.1), **common)
    return Scenario("paper-example2", (v1, v2), duration=500.0, arena=3.5,
                    description="Example 2: two cooperative vehicles on figure-eights")


def _experiment12(name: str, both_avoid: bool) -> Scenario:
    w = np.pi / 40.0
    sensing = SensingModel(delay=0.5)
    # G1 = 0.787 breaks Theorem 3.1 by 1.2e-4 m/s^2 (README, notes); the law projects u^o.
    design = dict(R=0.80, r_star=0.443, r=0.443, theta=0.090, eps=0.01, sensing=sensing,
                  other_speed=0.255, mode="noncooperative", feasibility_tolerance=2e-4)
    # Both start off their circles (radius 1.2 m and 1.0 m), 1.4 m apart: outside each other's
    # detection region, so outside the conflict and avoidance regions as the theorems assume.
    v1 = AgentSpec(params=_IROBOT, reference=Circle(radius=1.2, omega=w),
                   initial_state=(1.6, 0.4, np.pi / 2, 0.0, 0.0), G=0.787, kappa=6.0,
                   shield=True, **design)
    v2 = AgentSpec(params=_IROBOT, reference=Circle(radius=1.0, omega=-w),
                   initial_state=(0.5, -0.4, -np.pi / 2, 0.0, 0.0), G=0.916, kappa=6.0,
                   shield=both_avoid, **design)
    what = "both avoid" if both_avoid else "only vehicle 1 avoids"
    return Scenario(name, (v1, v2), duration=180.0, arena=2.5,
                    description=f"Experiment {'2' if both_avoid else '1'}: concentric circles, "
                                f"{what}, 0.5 s delay")


def experiment1() -> Scenario:
    """Experiment 1 (Section 7.2): non-cooperative; only vehicle 1 avoids, 0.5 s delay."""
    return _experiment12("paper-experiment1", both_avoid=False)


def experiment2() -> Scenario:
    """Experiment 2 (Section 7.3): both avoid, 0.5 s delays, designed by Theorem 4.1."""
    return _experiment12("paper-experiment2", both_avoid=True)


def experiment3() -> Scenario:
    """Experiment 3 (Section 7.4): set-points at opposite corners, cooperative, 1.0 s delay."""
    mu = float(_IROBOT.mu_bar)
    common = dict(params=_IROBOT, G=mu, kappa=6.0, R=0.75, r_star=0.443, r=0.463, theta=0.090,
                  eps=0.006, sensing=SensingModel(delay=1.0), other_speed=0.191,
                  mode="cooperative")
    v1 = AgentSpec(reference=SetPoint((1.25, 1.25)),
                   initial_state=(-1.5, -1.5, np.pi / 4, 0.0, 0.0), **common)
    v2 = AgentSpec(reference=SetPoint((-1.25, -1.25)),
                   initial_state=(1.5, 1.5, -3 * np.pi / 4, 0.0, 0.0), **common)
    return Scenario("paper-experiment3", (v1, v2), duration=60.0, arena=2.5,
                    description="Experiment 3: set-points at opposite corners, cooperative")


PAPER_SCENARIOS = {
    "paper-example1": example1,
    "paper-example2": example2,
    "paper-experiment1": experiment1,
    "paper-experiment2": experiment2,
    "paper-experiment3": experiment3,
}


def paper_scenario(name: str) -> Scenario:
    """Build a paper scenario by name; unknown names raise ``ValueError`` listing the allowed."""
    try:
        return PAPER_SCENARIOS[name]()
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; allowed: {', '.join(PAPER_SCENARIOS)}"
        ) from None


for _name, _build in PAPER_SCENARIOS.items():
    register_fixed(_name, _build)
