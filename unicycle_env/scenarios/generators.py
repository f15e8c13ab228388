"""Scenario generators for research: each is a dataclass of options whose ``sample`` draws
an episode (a :class:`~unicycle_env.scenarios.base.Scenario`) from the injected rng.

* ``circle`` (:mod:`.circle`): one vehicle on a random circle, no obstacles (the obstacle-free
  tracking task).
* ``crossing`` (:mod:`.crossing`): N vehicles swap places across a circle (set-points at the
  antipodes), all avoiding cooperatively — the symmetric deadlock case of Remark 4.4.
* ``clutter`` (:mod:`.clutter`): one vehicle on a circle among random static discs.
* ``intruder`` (:mod:`.intruder`): one vehicle on a circle crossed by a scripted
  non-cooperative mover.

Each lives in its own module and registers itself (:func:`.registry.register_scenario`); this
module re-exports them, their shared helpers (:mod:`._common`) and :data:`GENERATORS`, the
live read-only view of every registered generator (a user's included).

Vehicles are the paper's iRobot Create (Table 2). Starts are outside every detection region,
so outside the conflict and avoidance regions the theorems assume.
"""

from __future__ import annotations

from ._common import OPTION_MAX, feasible_omega
from .circle import CircleTracking
from .clutter import Clutter
from .crossing import Crossing
from .intruder import Intruder
from .registry import GENERATORS

__all__ = ["feasible_omega", "OPTION_MAX", "CircleTracking", "Crossing", "Clutter", "Intruder",
           "GENERATORS"]
