"""Scenarios: plain data describing vehicles, references, sensing, designs and obstacles."""

from .base import AgentSpec, Mover, Obstacle, Scenario, reference_bounds
from .paper import PAPER_SCENARIOS, paper_scenario

__all__ = ["AgentSpec", "Mover", "Obstacle", "Scenario", "reference_bounds", "PAPER_SCENARIOS",
           "paper_scenario"]

from .generators import GENERATORS, CircleTracking, Clutter, Crossing, Intruder  # noqa: E402

__all__ += ["GENERATORS", "CircleTracking", "Clutter", "Crossing", "Intruder", "SCENARIOS",
            "make_scenario"]

SCENARIOS = tuple(PAPER_SCENARIOS) + tuple(GENERATORS)
"""Every scenario name ``make_scenario`` accepts."""


def make_scenario(scenario="paper-example1", **options):
    """A scenario from a name (with generator options as keywords) or an object with ``sample``.

    Raises:
        ValueError: an unknown name, an unknown option (naming the allowed ones), options for
            a fixed paper scenario, or an invalid option value.
    """
    import dataclasses

    if not isinstance(scenario, str):
        if not hasattr(scenario, "sample"):
            raise ValueError(f"scenario must be a name or an object with sample(rng), "
                             f"got {type(scenario).__name__}")
        if options:
            raise ValueError(f"options {sorted(options)} apply to scenario names only")
        return scenario
    if scenario in PAPER_SCENARIOS:
        if options:
            raise ValueError(f"scenario {scenario!r} takes no options, got {sorted(options)}")
        return paper_scenario(scenario)
    if scenario not in GENERATORS:
        raise ValueError(f"unknown scenario {scenario!r}; allowed: {', '.join(SCENARIOS)}")
    cls = GENERATORS[scenario]
    allowed = [f.name for f in dataclasses.fields(cls) if f.name != "name"]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for scenario {scenario!r}; "
                         f"allowed: {', '.join(allowed)}")
    return cls(**options)
