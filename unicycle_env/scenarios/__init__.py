"""Scenarios: plain data describing vehicles, references, sensing, designs and obstacles.

Every scenario is registered by name (:mod:`.registry`): the paper's five fixed ones
(:mod:`.paper`) first, then the generators ``circle``, ``crossing``, ``clutter``,
``intruder``, ``swap`` and ``goals`` (one module each; ``swap`` is ``crossing``'s construction
with the liveness benchmark's defaults; ``goals`` is GCBF+'s goal-reaching benchmark).
:func:`make_scenario` builds one from its name and options, :func:`options` lists a scenario's
options with units, and :func:`register_scenario` / :func:`register_fixed` add new ones.
:mod:`.conditions` holds the sensing conditions (``as-designed``, ``exact``, ``delta-2x``,
``delay+0.5``; :func:`register_condition`) and
:func:`conditioned`, a scenario played under one.
"""

import importlib

from .base import AgentSpec, Mover, Obstacle, Scenario, reference_bounds
from .registry import (
    GENERATORS,
    ScenarioInfo,
    ScenarioOption,
    describe,
    make_scenario,
    options,
    parse_assignments,
    register_fixed,
    register_scenario,
    scenario_names,
    scenario_option,
    task_items,
    task_specs,
    unregister_scenario,
)

# Registration order is this import order (SCENARIOS, the "allowed:" lists, unicycle scenarios).
for _module in ("paper", "circle", "crossing", "clutter", "intruder", "swap", "goals"):
    importlib.import_module(f"{__name__}.{_module}")
del _module

from .circle import CircleTracking  # noqa: E402
from .clutter import Clutter  # noqa: E402
from .conditions import (  # noqa: E402
    DEFAULT_CONDITION,
    ConditionedScenario,
    SensingCondition,
    apply_condition,
    condition_names,
    conditioned,
    describe_condition,
    design_model,
    each_agent,
    register_condition,
    unregister_condition,
)
from .crossing import Crossing  # noqa: E402
from .goals import Goals  # noqa: E402
from .intruder import Intruder  # noqa: E402
from .paper import PAPER_SCENARIOS, paper_scenario  # noqa: E402
from .swap import Swap  # noqa: E402

__all__ = ["AgentSpec", "Mover", "Obstacle", "Scenario", "reference_bounds", "PAPER_SCENARIOS",
           "paper_scenario", "GENERATORS", "CircleTracking", "Clutter", "Crossing", "Intruder",
           "Swap", "Goals", "SCENARIOS", "make_scenario", "options", "describe",
           "register_scenario", "register_fixed", "unregister_scenario", "scenario_option",
           "scenario_names", "parse_assignments", "task_items", "task_specs", "ScenarioOption",
           "ScenarioInfo",
           "DEFAULT_CONDITION",
           "SensingCondition", "ConditionedScenario", "register_condition",
           "unregister_condition", "condition_names", "describe_condition", "apply_condition",
           "conditioned", "each_agent", "design_model"]


def __getattr__(name: str) -> tuple[str, ...]:
    """``SCENARIOS``: every registered name (registration order, the paper's first), read
    afresh at each access, so a scenario registered later is included. ``from
    unicycle_env.scenarios import SCENARIOS`` at a module's top binds the names registered
    by then (the built-ins, unless the user's were imported first); use
    :func:`scenario_names` for the current ones."""
    if name == "SCENARIOS":
        return scenario_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
