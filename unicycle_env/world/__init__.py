"""The simulator: B worlds × N vehicles as arrays, one control period as named stages.

* :class:`World` (:mod:`.world`): the batched world — its construction, reset and step.
* :mod:`.consts`: the stages (:data:`~.consts.STAGES`: command, filter, actuate, sense,
  observe) and the arrays they read and write.
* :mod:`.stages` (numpy, the specification) and :mod:`.kernels` (compiled with numba): each
  stage twice, with the same signature.
* :mod:`.columns`: the step's output, named columns, and the infos as views of them.
* :mod:`.noise`: the sensing-noise hook; :mod:`.shielding`: who shields;
  :mod:`.observations`: the observation rows and their bounds.

The extension points are objects — a :class:`unicycle_env.safety.SafetyFilter`, a
:class:`~.noise.SensingNoise`, :class:`RewardWeights`, a scenario, a metric — not methods of
the World, which is closed.
"""

from .columns import StepOutput
from .consts import STAGES, StepDraws
from .noise import RandomNoise, SensingNoise, SensingView
from .shielding import Shielding, scenario_flags, who_shields
from .world import (
    BACKENDS,
    MAX_SUBSTEPS,
    MAX_WORLD_BYTES,
    MOVING,
    SPEED_LIMIT_FACTOR,
    STATIC,
    RewardWeights,
    StepPlan,
    StepSwitches,
    World,
    charge_contact,
    constrained_weights,
    world_bytes,
)

__all__ = ["World", "RewardWeights", "StepOutput", "StepSwitches", "StepPlan", "StepDraws",
           "STAGES", "SensingNoise", "RandomNoise", "SensingView", "Shielding", "who_shields",
           "scenario_flags", "STATIC", "MOVING", "MAX_SUBSTEPS", "MAX_WORLD_BYTES", "world_bytes",
           "SPEED_LIMIT_FACTOR", "BACKENDS", "charge_contact", "constrained_weights"]
