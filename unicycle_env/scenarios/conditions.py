"""Sensing conditions: named, pure transforms of a sampled scenario's sensing.

A study of safety filters runs every scenario under several *sensing conditions*: what the
vehicles truly sense (:attr:`AgentSpec.sensing`, what the world simulates) against what their
avoidance design assumes (:attr:`AgentSpec.assumed_sensing`, from which
:func:`unicycle_env.safety.design.agent_designs` derives Δ and so r, h and K_a; ``None`` means the
design assumes the true model). A condition maps a sampled :class:`~.base.Scenario` to another
(``dataclasses.replace`` of the frozen data, nothing is mutated); the built-ins change every
vehicle's :class:`~.base.AgentSpec` and nothing else:

* ``as-designed`` (the default): the identity — the scenario as written.
* ``exact``: error-free true sensing (``SensingModel()``, the model's ``sample_period`` kept),
  and the design assumes it (``assumed_sensing=None``): the ideal case.
* ``delta-2x``: the true sensing's delay, disc and Gaussian noise and quantisation doubled
  (not ``sample_period``, ``noise_clip`` or dropouts), while the design keeps assuming the
  scenario's model (its ``assumed_sensing`` when set, else its ``sensing``): the design, r, h
  and K_a included, is that of ``as-designed``, and its Δ under-estimates the true Δ by 2×
  (exactly 2× when the model has no sample period and no dropouts, whose terms of
  :meth:`~unicycle_env.sensing.SensingModel.error_bound` are not doubled).
* ``delay+0.5``: the true delay is the design model's delay + 0.5 s (the other error sources
  stay the true model's), the design assumes the scenario's model.

:func:`conditioned` wraps a scenario (a :class:`~.base.Scenario`, a generator or a registered
name) into one whose ``sample(rng)`` is ``apply_condition(base.sample(rng), name)``: it draws
exactly the random numbers of the base, so runs under different conditions with the same seed
play the same episodes (same references, starts and obstacles). It is accepted wherever a
scenario is (:class:`~unicycle_env.world.World`, ``gym.make(..., scenario=...)``,
``multi_v0``, :func:`unicycle_env.train.rollout.run_episodes`); ``unicycle eval --condition`` and
``unicycle compare --conditions`` use it.

Example::

    from unicycle_env.scenarios import conditioned, design_model, each_agent, register_condition
    from unicycle_env.world import World

    world = World(conditioned("clutter", "delta-2x"), 16)   # 16 paired episodes per reset

    register_condition("noise+5cm", each_agent(lambda a: dataclasses.replace(
        a, sensing=dataclasses.replace(a.sensing, noise_radius=a.sensing.noise_radius + 0.05),
        assumed_sensing=design_model(a))),
        "5 cm more disc noise than the design assumes")
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import Any

import numpy as np

from ..sensing import SensingModel
from .base import AgentSpec, Scenario, ScenarioFamily

__all__ = ["DEFAULT_CONDITION", "SensingCondition", "ConditionedScenario", "register_condition",
           "unregister_condition", "condition_names", "describe_condition", "apply_condition",
           "conditioned", "each_agent", "design_model"]

DEFAULT_CONDITION = "as-designed"
"""The condition of every run that names none: the scenario as written (the identity)."""

DELAY_BEYOND = 0.5
"""How far the true delay exceeds the design's under ``delay+0.5`` [s]."""

ERROR_FACTOR = 2.0
"""Factor on the true sensing's error sources under ``delta-2x`` [-]."""

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
_RESERVED = ("all",)  # the CLIs' word for every registered condition


@dataclasses.dataclass(frozen=True)
class SensingCondition:
    """One registered condition.

    Attributes:
        name: the registered name (letters, digits, ``_ . + -``).
        transform: ``Scenario -> Scenario``, pure (a new object, the input untouched), keeping
            the structure (vehicles, obstacles and movers counts).
        description: one line.
    """

    name: str
    transform: Callable[[Scenario], Scenario] = dataclasses.field(repr=False)
    description: str


_REGISTRY: dict[str, SensingCondition] = {}


def _unknown(name: object) -> ValueError:
    return ValueError(f"unknown sensing condition {name!r}; allowed: {', '.join(_REGISTRY)}")


def register_condition(name: str, fn: Callable[[Scenario], Scenario], description: str, *,
                       replace: bool = False) -> Callable[[Scenario], Scenario]:
    """Register ``fn`` (a pure ``Scenario -> Scenario`` transform; :func:`each_agent` lifts a
    transform of one :class:`AgentSpec`) as condition ``name`` with a one-line
    ``description``; returns ``fn``.

    Raises:
        ValueError: a bad name (letters, digits, ``_``, ``.``, ``+``, ``-``; not ``all``), a
            taken one without ``replace=True`` (``as-designed`` can never be replaced), a
            ``fn`` that is not callable or an empty or multi-line description.
    """
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name in _RESERVED:
        raise ValueError(f"a sensing condition name must be letters, digits, '_', '.', '+' or "
                         f"'-' (not starting with a punctuation mark, not "
                         f"{', '.join(map(repr, _RESERVED))}), got {name!r}")
    if name == DEFAULT_CONDITION and name in _REGISTRY:
        raise ValueError(f"sensing condition {DEFAULT_CONDITION!r} (the identity) cannot be "
                         "replaced")
    if name in _REGISTRY and not replace:
        raise ValueError(f"sensing condition {name!r} is already registered; pass replace=True "
                         "to override it")
    if not callable(fn):
        raise ValueError(f"register_condition({name!r}, fn, ...): fn must be callable "
                         f"(Scenario -> Scenario), got {type(fn).__name__}")
    if not isinstance(description, str) or not description.strip() or "\n" in description.strip():
        raise ValueError(f"register_condition({name!r}, ...): description must be one "
                         f"non-empty line, got {description!r}")
    _REGISTRY[name] = SensingCondition(name, fn, description.strip())
    return fn


def unregister_condition(name: str) -> None:
    """Remove a registered condition (``ValueError`` if unknown or ``as-designed``)."""
    if name == DEFAULT_CONDITION:
        raise ValueError(f"sensing condition {DEFAULT_CONDITION!r} cannot be unregistered")
    if name not in _REGISTRY:
        raise _unknown(name)
    del _REGISTRY[name]


def condition_names() -> tuple[str, ...]:
    """Every registered condition, in registration order (``as-designed`` first)."""
    return tuple(_REGISTRY)


def describe_condition(name: str) -> SensingCondition:
    """The record of condition ``name`` (``ValueError`` naming the allowed ones if unknown)."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise _unknown(name) from None


def apply_condition(scenario: Scenario, name: str) -> Scenario:
    """Sampled ``scenario`` under condition ``name`` (``as-designed``: ``scenario`` itself).

    Raises:
        ValueError: an unknown name (naming the allowed ones), a ``scenario`` that is no
            :class:`Scenario` (sample a generator first, or use :func:`conditioned`), or a
            transform that returned no Scenario or changed its structure.
    """
    cond = describe_condition(name)
    if not isinstance(scenario, Scenario):
        raise ValueError(f"apply_condition(scenario, {name!r}): scenario must be a sampled "
                         f"Scenario, got {type(scenario).__name__} (use conditioned() for a "
                         "generator)")
    if name == DEFAULT_CONDITION:
        return scenario
    out = cond.transform(scenario)
    if not isinstance(out, Scenario):
        raise ValueError(f"sensing condition {name!r} returned {type(out).__name__}, not a "
                         "Scenario")
    counts = [(len(s.agents), len(s.obstacles), len(s.movers)) for s in (scenario, out)]
    if counts[0] != counts[1]:
        raise ValueError(f"sensing condition {name!r} changed the scenario's structure "
                         f"(vehicles, obstacles, movers {counts[0]} -> {counts[1]})")
    return out


def each_agent(fn: Callable[[AgentSpec], AgentSpec]) -> Callable[[Scenario], Scenario]:
    """A scenario transform applying ``fn`` to every vehicle's :class:`AgentSpec`."""

    def transform(scenario: Scenario) -> Scenario:
        return dataclasses.replace(scenario, agents=tuple(fn(a) for a in scenario.agents))

    transform.__doc__ = fn.__doc__
    return transform


def design_model(spec: AgentSpec) -> SensingModel:
    """The sensing model ``spec``'s design assumes (:attr:`AgentSpec.design_sensing`, which
    :func:`unicycle_env.safety.design.agent_designs` reads)."""
    return spec.design_sensing


@dataclasses.dataclass(frozen=True)
class ConditionedScenario:
    """A scenario (fixed or generator) played under a sensing condition.

    ``sample(rng)`` is ``apply_condition(base.sample(rng), condition)``: the base draws every
    random number (the same ones as unconditioned), so episodes are paired across conditions;
    ``bounds()`` is the base's (a condition changes sensing only, never the arena or the
    references).

    Attributes:
        base: a :class:`Scenario` or an object with ``sample(rng)`` and ``bounds()``.
        condition: a registered condition name.
    """

    base: Any
    condition: str = DEFAULT_CONDITION

    def __post_init__(self) -> None:
        describe_condition(self.condition)
        if not (callable(getattr(self.base, "sample", None))
                and callable(getattr(self.base, "bounds", None))):
            raise ValueError(f"conditioned(scenario, {self.condition!r}): scenario must be a "
                             "name, a Scenario or a generator with sample(rng) and bounds(), "
                             f"got {type(self.base).__name__}")

    @property
    def name(self) -> str:
        """The base's name (the label of its sampled scenarios)."""
        return getattr(self.base, "name", type(self.base).__name__)

    def sample(self, rng: np.random.Generator | None) -> Scenario:
        """One episode of the base under the condition (the base's draws from ``rng``)."""
        return apply_condition(self.base.sample(rng), self.condition)

    def bounds(self) -> dict[str, float]:
        """The base's bounds: arena [m], reference velocity [m/s] and acceleration [m/s^2]."""
        return self.base.bounds()


def conditioned(scenario: str | ScenarioFamily,
                name: str = DEFAULT_CONDITION) -> ConditionedScenario:
    """``scenario`` (a registered name with its default options, a :class:`Scenario` or a
    generator) under sensing condition ``name``; see :class:`ConditionedScenario`.

    Raises:
        ValueError: an unknown condition or scenario name (naming the allowed ones), or an
            object without ``sample`` and ``bounds``.
    """
    describe_condition(name)  # the condition's error first: it is this call's own argument
    if isinstance(scenario, str):
        from .registry import make_scenario

        scenario = make_scenario(scenario)
    return ConditionedScenario(scenario, name)


# --- the built-ins ---------------------------------------------------------------------------
def _exact(spec: AgentSpec) -> AgentSpec:
    """Error-free true sensing (sample period kept), assumed by the design."""
    return dataclasses.replace(spec, sensing=SensingModel(sample_period=spec.sensing.sample_period),
                               assumed_sensing=None)


def _errors_doubled(spec: AgentSpec) -> AgentSpec:
    """True delay, noise and quantisation × :data:`ERROR_FACTOR`; the design's model kept."""
    s, f = spec.sensing, ERROR_FACTOR
    truth = dataclasses.replace(s, delay=f * s.delay, noise_radius=f * s.noise_radius,
                                noise_std=f * s.noise_std, quantization=f * s.quantization)
    return dataclasses.replace(spec, sensing=truth, assumed_sensing=design_model(spec))


def _delay_beyond(spec: AgentSpec) -> AgentSpec:
    """True delay = the design model's + :data:`DELAY_BEYOND`; the design's model kept."""
    assumed = design_model(spec)
    truth = dataclasses.replace(spec.sensing, delay=assumed.delay + DELAY_BEYOND)
    return dataclasses.replace(spec, sensing=truth, assumed_sensing=assumed)


register_condition(DEFAULT_CONDITION, lambda scenario: scenario,
                   "the scenario as written: its true sensing, and the model its design assumes")
register_condition("exact", each_agent(_exact),
                   "error-free sensing (no delay, noise, quantisation or dropouts; sample period "
                   "kept), assumed by the design: the ideal case")
register_condition("delta-2x", each_agent(_errors_doubled),
                   "true delay, noise and quantisation doubled; the design assumes the "
                   "scenario's model, so its Δ under-estimates the true one by 2x")
register_condition(f"delay+{DELAY_BEYOND:g}", each_agent(_delay_beyond),
                   f"true delay {DELAY_BEYOND:g} s beyond the design's; the design assumes the "
                   "scenario's model")
