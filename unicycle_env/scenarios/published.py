"""Published results of other methods, drawn beside this package's sweeps as reference rows.

A :class:`PublishedCurve` is one plotted curve of a paper: a metric against a scenario option
(the number of agents), under **that paper's dynamics, sensing and task**, not this
package's. A scenario generator lists the curves comparable to it in its class attribute
``published`` (``goals``: :data:`GCBF_SUCCESS`); ``unicycle compare --sweep`` draws them in
``sweep.png`` (grey, dashed, labelled as theirs) in the panels of their metric, against the
swept option they are given in, where the other swept options are at the scenario's defaults.
"""

from __future__ import annotations

import dataclasses

__all__ = ["PublishedCurve", "GCBF_SUCCESS", "GCBF_SOURCE"]


@dataclasses.dataclass(frozen=True)
class PublishedCurve:
    """One published curve.

    Attributes:
        label: the legend's text: the method and its task (their dynamics).
        metric: the key of the metric of :mod:`unicycle_env.train.metrics` it compares with.
        option: the scenario option its x values are (``"n_agents"``).
        points: ``(x, value)`` pairs, the values as shares in [0, 1].
        source: where the numbers were read.
    """

    label: str
    metric: str
    option: str
    points: tuple[tuple[float, float], ...]
    source: str

    def __post_init__(self) -> None:
        if not self.points or any(not 0.0 <= v <= 1.0 for _, v in self.points):
            raise ValueError(f"points of {self.label!r} must be (x, share in [0, 1]) pairs, "
                             f"got {self.points!r}")


GCBF_SOURCE = ("Zhang, Garg & Fan, 'Neural graph control barrier functions guided distributed "
               "collision-avoidance multi-agent control', CoRL 2023: the plotted means of the "
               "'keep density' panels of figs/success_rate.pdf in MIT-REALM/gcbf-website, read "
               "from the figure's vector data (to about 1 %)")

_N = (16, 32, 64, 128, 256, 512, 1024)

GCBF_SUCCESS = tuple(
    PublishedCurve(label, "goal_success_rate", "n_agents",
                   tuple(zip(_N, values, strict=True)), GCBF_SOURCE)
    for label, values in (
        ("GCBF, Dubins car (their dynamics and sensing)",
         (0.99, 1.00, 0.98, 0.95, 0.91, 0.82, 0.68)),
        ("GCBF, double integrator (their dynamics and sensing)",
         (0.98, 0.97, 0.96, 0.94, 0.88, 0.72, 0.56)),
        ("MDCBF (hand-crafted CBF), Dubins car (GCBF's baseline)",
         (0.89, 0.87, 0.83, 0.78, 0.70, 0.57, 0.43)),
    ))
"""GCBF's success rates at a fixed density, N = 16 … 1,024 (:data:`GCBF_SOURCE`): point
agents or Dubins cars of radius 0.05 with exact sensing within 0.5–1 m and trained neural
CBFs — no delay, noise or torque limit, no guarantee. GCBF+'s (T-RO 2025) per-N 2D figures
were not available to this project."""
