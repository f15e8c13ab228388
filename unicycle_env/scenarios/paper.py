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
* Experiment 3's headings are not given. The start is point-symmetric, as the paper describes
  the run ("nearly identical position errors and opposite headings"), with both vehicles along
  the square's edge (φ_1 = 0, φ_2 = π) rather than along the diagonal: starts, headings and
  set-points all on y = x add a mirror symmetry the closed loop never leaves (a deadlock).
* The paper states no horizons. Example 2 runs 600 s, past the end of its third conflict
  (≈ 454–508 s); Experiment 3 60 s, past its convergence (≈ 35 s). Example 1's 180 s end
  inside its fifth encounter (≈ 173–187 s), so its tracking claim is not shown at the horizon.
"""

from __future__ import annotations

from typing import Any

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
    """Example 2 (Section 6.2): two cooperative vehicles on figure-eights, delays and noise.

    Duration 600 s: the references cross the origin at t = 0, 230 and 460 s, and the last
    conflict lasts until t ≈ 508 s; at 500 s the vehicles would still be in it (errors of
    about 2 m), at 600 s both tracking errors are below 1e-5 m. The paper states no horizon
    (it reports conflicts near 225 s and 450 s and convergence once apart, Fig. 7).
    """
    w = np.pi / 230.0
    common: dict[str, Any] = dict(params=_EX2, kappa=3.0, R=0.75, r_star=0.407, r=0.407,
                                  eps=0.001, other_speed=0.155, mode="cooperative")
    v1 = AgentSpec(reference=FigureEight(A=3.0, B=1.5, omega=w),
                   initial_state=(-0.5, -0.25, np.pi / 2, 0.0, 0.0), G=0.469, theta=0.070,
                   sensing=SensingModel(delay=1.0, noise_radius=0.1), **common)
    v2 = AgentSpec(reference=FigureEight(A=-2.5, B=-1.25, omega=w),
                   initial_state=(0.25, 0.25, -np.pi / 4, 0.0, 0.0), G=0.273, theta=0.076,
                   sensing=SensingModel(delay=1.25, noise_radius=0.1), **common)
    return Scenario("paper-example2", (v1, v2), duration=600.0, arena=3.5,
                    description="Example 2: two cooperative vehicles on figure-eights")


def _experiment12(name: str, both_avoid: bool) -> Scenario:
    w = np.pi / 40.0
    sensing = SensingModel(delay=0.5)
    # G1 = 0.787 breaks Theorem 3.1 by 5.6e-6 m/s^2 (docs/paper.md); the law projects u^o.
    design: dict[str, Any] = dict(R=0.80, r_star=0.443, r=0.443, theta=0.090, eps=0.01,
                                  sensing=sensing, other_speed=0.255, mode="noncooperative",
                                  feasibility_tolerance=2e-4)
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
    """Experiment 3 (Section 7.4): set-points at opposite corners, cooperative, 1.0 s delay.

    The centroids start at the corners (∓1.5, ∓1.5) m, at rest, headings φ_1 = 0 and
    φ_2 = π [rad]: along the square's edge, point-symmetric (z_2 = −z_1, φ_2 = φ_1 + π, as the
    paper's "nearly identical position errors and opposite headings"), but not mirror-symmetric
    about y = x (φ_1 = π/2, its mirror image, gives the mirrored run). The paper gives no
    headings. Headings along the diagonal (π/4, −3π/4) put
    starts, headings and set-points on y = x, a symmetry the closed loop never leaves: the
    vehicles deadlock face to face (Remark 4.4; errors of 2.07 m after 400 s). With the edge
    headings they sense each other from t ≈ 9.7 s (the paper: t ≈ 12 s), the conflict ends at
    t ≈ 26 s and both errors stay below 0.05 m from t ≈ 35 s (1 cm from ≈ 37 s); other
    point-symmetric headings converge too (π/8: 40 s, −π/4: 33 s, π/4 + 0.01: 76 s). The
    60 s duration covers that; the paper states no horizon.
    """
    mu = float(_IROBOT.mu_bar)
    common: dict[str, Any] = dict(params=_IROBOT, G=mu, kappa=6.0, R=0.75, r_star=0.443,
                                  r=0.463, theta=0.090, eps=0.006,
                                  sensing=SensingModel(delay=1.0), other_speed=0.191,
                                  mode="cooperative")
    v1 = AgentSpec(reference=SetPoint((1.25, 1.25)),
                   initial_state=(-1.5, -1.5, 0.0, 0.0, 0.0), **common)
    v2 = AgentSpec(reference=SetPoint((-1.25, -1.25)),
                   initial_state=(1.5, 1.5, np.pi, 0.0, 0.0), **common)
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
