"""The scenario registry: every name :func:`make_scenario`, :class:`~unicycle_env.world.World`,
``gym.make("unicycle_env/Tracking-v0", scenario=...)``, ``multi_v0.parallel_env`` and the
``unicycle`` commands accept.

A scenario is registered where it is defined, never in a central dict:

* **Generators** — a dataclass whose fields are its options, decorated with
  :func:`register_scenario`. Each option field has a default and ``metadata={"unit": ...,
  "help": ...}`` (:func:`scenario_option` writes both; unit ``"-"`` when dimensionless). The
  class has ``sample(rng) -> Scenario`` (one episode from the injected rng) and ``bounds() ->
  {"arena": W [m], "ref_velocity": [m/s], "ref_acceleration": [m/s^2]}`` bounding every sample
  (the observation space is built from it). A field called ``name`` is the label of the
  sampled scenarios, not an option.
* **Fixed scenarios** — a :class:`~unicycle_env.scenarios.base.Scenario` or a builder without
  arguments, registered with :func:`register_fixed`. They take no options (the paper's five).

:func:`options` lists a scenario's options as :class:`ScenarioOption` records (``unicycle
scenarios`` prints them all); :data:`SCENARIOS` is the tuple of names in registration order,
the paper's first, read afresh at each access (a scenario registered later is included; a
module binding ``SCENARIOS`` at its top, as ``unicycle_env.train.evaluate``'s ``--scenario`` choices
do, holds the names registered by then — :func:`scenario_names` gives the current ones).
Registering a name twice is a ``ValueError`` unless ``replace=True``.

Option vocabulary of the built-in generators — one name for one concept:

* ``radius`` [m]: radius of the scene's circle — the reference circle (``clutter``,
  ``intruder``) or the circle the vehicles start on (``crossing``, ``swap``; ``swap``'s
  ``None`` chooses it, as its ``duration``'s does the episode length). ``circle`` draws it per
  episode from ``[min_radius, max_radius]`` [m] (formerly the tuple ``radius_range``, which now
  raises a ``ValueError`` naming them).
* ``noise`` [m]: radius of the uniform disc noise of sensing
  (:attr:`~unicycle_env.sensing.SensingModel.noise_radius`); ``delay`` [s]: sensing delay.
* ``detection_radius`` [m]: the detection radius R of the paper.
* ``n_agents``, ``n_obstacles`` [-]: counts; ``obstacle_diameter`` [m].
* ``G`` [m/s^2], ``kappa`` [1/s^2]: tracking bound and gain of (23); ``speed_fraction`` [-]:
  share of Theorem 3.1's budget ``mu_bar − G`` the reference uses.
* ``duration`` [s]: episode length; ``jitter`` [rad]; ``intruder_speed`` [m/s].

Example::

    @register_scenario("ring")
    @dataclasses.dataclass(frozen=True)
    class Ring:
        \"\"\"One vehicle on a circle.\"\"\"
        radius: float = scenario_option(1.0, "m", "reference circle radius")
        def sample(self, rng): ...
        def bounds(self): ...
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
import typing
from collections.abc import Callable, Iterable, Mapping
from types import MappingProxyType
from typing import Any, TypeVar, cast

import numpy as np

from ..errors import OptionError
from .base import Scenario, ScenarioFamily

__all__ = ["ScenarioOption", "ScenarioInfo", "register_scenario", "register_fixed",
           "unregister_scenario", "scenario_option", "make_scenario", "options", "describe",
           "scenario_names", "parse_assignments", "task_specs", "GENERATORS",
           "KINDS"]  # and SCENARIOS (__getattr__)

KINDS = ("fixed", "generator")
"""The two kinds of scenario: fixed (no options) and generator (a dataclass of options)."""

_T = TypeVar("_T")

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclasses.dataclass(frozen=True)
class ScenarioOption:
    """One option of a generator.

    Attributes:
        name: keyword of :func:`make_scenario` (and ``--option NAME=VALUE`` of the CLIs).
        type: the field's annotation (``float``, ``int``, ...; the annotation text when it
            cannot be resolved).
        default: the value used when the option is not given.
        unit: physical unit (``"m"``, ``"s"``, ``"rad"``, ``"m/s"``, ``"m/s^2"``, ``"1/s^2"``;
            ``"-"`` when dimensionless).
        help: one line.
    """

    name: str
    type: Any
    default: Any
    unit: str
    help: str


@dataclasses.dataclass(frozen=True)
class ScenarioInfo:
    """What the registry knows of one scenario.

    Attributes:
        name: the registered name. kind: ``"fixed"`` or ``"generator"`` (:data:`KINDS`).
        description: one line. options: its :class:`ScenarioOption` records (none if fixed).
        renamed: former option names -> what replaced them (their use is a ``ValueError``).
        factory: the generator class, or the builder of a fixed scenario.
    """

    name: str
    kind: str
    description: str
    options: tuple[ScenarioOption, ...]
    renamed: Mapping[str, str]
    factory: Callable[..., Any] = dataclasses.field(repr=False)


_REGISTRY: dict[str, ScenarioInfo] = {}
_GENERATOR_CLASSES: dict[str, type] = {}

GENERATORS: Mapping[str, type] = MappingProxyType(_GENERATOR_CLASSES)
"""Name -> generator class of every registered generator: a live, read-only view (register
with :func:`register_scenario`)."""


def scenario_option(default: Any, unit: str, help: str, **metadata: Any) -> Any:
    """A dataclass field for a generator option: ``default`` in ``unit`` (``"-"`` when
    dimensionless), with a one-line ``help``."""
    return dataclasses.field(default=default, metadata={"unit": unit, "help": help, **metadata})


def scenario_names() -> tuple[str, ...]:
    """Every registered name, in registration order (the paper's five first)."""
    return tuple(_REGISTRY)


def __getattr__(name: str) -> tuple[str, ...]:
    if name == "SCENARIOS":  # read afresh: a scenario registered later is included
        return scenario_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _unknown(name: object) -> ValueError:
    return ValueError(f"unknown scenario {name!r}; allowed: {', '.join(_REGISTRY)}")


def _check_name(name: object, replace: bool) -> None:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"a scenario name must be letters, digits, '_', '.' or '-' (not "
                         f"starting with a punctuation mark), got {name!r}")
    if name in _REGISTRY and not replace:
        old = _REGISTRY[name].factory
        raise ValueError(f"scenario {name!r} is already registered (by "
                         f"{getattr(old, '__qualname__', type(old).__name__)}); pass "
                         "replace=True to override it")


def _first_line(obj: object) -> str:
    doc = (getattr(obj, "__doc__", None) or "").strip()
    return doc.splitlines()[0].strip().replace("``", "") if doc else ""


def _add(info: ScenarioInfo) -> None:
    _REGISTRY[info.name] = info
    if info.kind == "generator":
        _GENERATOR_CLASSES[info.name] = cast(type, info.factory)  # (a generator's is its class)
    else:
        _GENERATOR_CLASSES.pop(info.name, None)


def _generator_options(cls: type, name: str) -> tuple[ScenarioOption, ...]:
    where = f"generator {cls.__qualname__} (scenario {name!r})"
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - annotations naming local types: keep their text
        hints = {}
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            raise ValueError(f"{where}: field {f.name!r} needs a default (make_scenario({name!r}) "
                             "takes no option)")
        if f.name == "name":
            if default != name:
                raise ValueError(f"{where}: field 'name' defaults to {default!r}, not the "
                                 f"registered name {name!r}")
            continue
        unit, text = f.metadata.get("unit"), f.metadata.get("help")
        if not (isinstance(unit, str) and unit and isinstance(text, str) and text):
            raise ValueError(f"{where}: option {f.name!r} needs metadata 'unit' and 'help' "
                             "(scenario_option(default, unit, help); unit '-' when "
                             "dimensionless)")
        out.append(ScenarioOption(f.name, hints.get(f.name, f.type), default, unit, text))
    return tuple(out)


def register_scenario(name: str, *, description: str | None = None, replace: bool = False,
                      renamed: Mapping[str, str] | None = None,
                      ) -> Callable[[type[_T]], type[_T]]:
    """Class decorator: register a generator dataclass under ``name``.

    Arguments:
        name: letters, digits, ``_``, ``.``, ``-``.
        description: one line (default: the first line of the class docstring).
        replace: allow overriding a registered name (otherwise a ``ValueError``).
        renamed: former option names -> their replacement, e.g. ``{"radius_range":
            "min_radius and max_radius"}``: ``make_scenario`` rejects the old name naming the
            new one.

    Raises:
        ValueError: a bad or taken name, a class that is no dataclass or lacks ``sample`` or
            ``bounds``, an option without a default, unit or help.
    """
    _check_name(name, replace)

    def decorate(cls: type[_T]) -> type[_T]:
        _check_name(name, replace)
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            raise ValueError(f"register_scenario({name!r}) decorates a dataclass, got {cls!r}")
        missing = [m for m in ("sample", "bounds") if not callable(getattr(cls, m, None))]
        if missing:
            raise ValueError(f"generator {cls.__qualname__} (scenario {name!r}) needs "
                             f"{' and '.join(m + '()' for m in missing)}")
        opts = _generator_options(cls, name)
        old = dict(renamed or {})
        clash = sorted(set(old) & {o.name for o in opts})
        if clash:
            raise ValueError(f"scenario {name!r}: renamed options {clash} are still options")
        _add(ScenarioInfo(name, "generator", description or _first_line(cls), opts,
                          MappingProxyType(old), cls))
        return cls

    return decorate


def register_fixed(name: str, scenario: Scenario | Callable[[], Scenario], *,
                   description: str | None = None, replace: bool = False,
                   ) -> Scenario | Callable[[], Scenario]:
    """Register a fixed scenario (no options): a :class:`Scenario`, or a builder called with no
    argument each time the name is made (its docstring's first line is the default
    ``description``; a Scenario's own ``description`` is). Returns ``scenario``.

    Raises:
        ValueError: a bad or taken name (without ``replace=True``), neither a Scenario nor a
            callable.
    """
    _check_name(name, replace)
    factory: Callable[[], Scenario]
    if isinstance(scenario, Scenario):
        def build(_s: Scenario = scenario) -> Scenario:
            return _s
        factory, text = build, description or scenario.description
    elif callable(scenario):
        factory, text = scenario, description or _first_line(scenario)
    else:
        raise ValueError(f"register_fixed({name!r}, ...) takes a Scenario or a builder without "
                         f"arguments, got {type(scenario).__name__}")
    _add(ScenarioInfo(name, "fixed", text, (), MappingProxyType({}), factory))
    return scenario


def unregister_scenario(name: str) -> None:
    """Remove a registered name (``ValueError`` if unknown)."""
    if name not in _REGISTRY:
        raise _unknown(name)
    del _REGISTRY[name]
    _GENERATOR_CLASSES.pop(name, None)


def describe(name: str) -> ScenarioInfo:
    """The registry's record of ``name`` (``ValueError`` naming the allowed names if unknown)."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise _unknown(name) from None


def options(name: str) -> list[ScenarioOption]:
    """The options of scenario ``name``, in field order (empty for a fixed scenario).

    Raises:
        ValueError: an unknown name (naming the allowed ones).
    """
    return list(describe(name).options)


def _unexpected(names: Iterable[str]) -> str:
    """Python's own words for unexpected keywords, ``"unexpected keyword argument 'x': "``:
    clients such as TorchRL's ``GymEnv`` drop an option an env refuses only when the
    ``TypeError`` says so (it tries ``frameskip``)."""
    return "".join(f"unexpected keyword argument {n!r}: " for n in sorted(names))


def make_scenario(scenario: str | ScenarioFamily = "paper-example1",
                  **options: Any) -> ScenarioFamily:
    """A scenario from a name (with generator options as keywords) or an object with ``sample``.

    Raises:
        OptionError: (a ``TypeError`` and a ``ValueError``) an unknown option (naming the
            allowed ones) or a renamed one (naming its replacement), options for a fixed
            scenario or for a scenario object.
        ValueError: an unknown name or an invalid option value.
    """
    if not isinstance(scenario, str):
        if not hasattr(scenario, "sample"):
            raise ValueError(f"scenario must be a name or an object with sample(rng), "
                             f"got {type(scenario).__name__}")
        if options:
            raise OptionError(f"{_unexpected(options)}options {sorted(options)} apply to "
                              "scenario names only")
        return scenario
    info = describe(scenario)
    if info.kind == "fixed":
        if options:
            raise OptionError(f"{_unexpected(options)}scenario {scenario!r} takes no options, "
                              f"got {sorted(options)}")
        return info.factory()
    old = sorted(set(options) & set(info.renamed))
    if old:
        raise OptionError("; ".join(f"option {o!r} of scenario {scenario!r} was renamed: use "
                                    f"{info.renamed[o]}" for o in old))
    allowed = [o.name for o in info.options]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise OptionError(f"{_unexpected(unknown)}unknown option(s) {unknown} for scenario "
                          f"{scenario!r}; allowed: {', '.join(allowed)}")
    for o in info.options:  # the declared type; the value's range is the scenario's to check
        if o.name in options:
            options[o.name] = _typed(scenario, o, options[o.name])
    return info.factory(**options)


def parse_assignments(items: Iterable[str] | None, what: str) -> dict:
    """``["key=value", ...]`` with TOML values (bare words are strings) -> dict, the one
    reading of ``KEY=VALUE`` of every command's ``--option``/``--hp`` and of a task's
    ``NAME:KEY=VALUE``; a key given twice is a ``ValueError`` (the last would silently win).
    ``what`` names the source in the error."""
    if isinstance(items, str):
        raise ValueError(f"{what}: give a list of KEY=VALUE strings, not one string ({items!r})")
    out: dict = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{what} must be KEY=VALUE, got {item!r}")
        if key in out:
            raise ValueError(f"{what} {key!r} is given twice; give it once")
        try:
            out[key] = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = raw.strip()
    return out


def task_items(spec: str, what: str = "task mix") -> list[str]:
    """The tasks of a task mix as written, spaces around each dropped: ``spec`` split at the
    commas outside its TOML values (what :func:`task_specs` parses one by one). ``ValueError``
    (naming ``what``) for a spec that is not a string, an empty task or a value left open."""
    if not isinstance(spec, str):
        raise ValueError(f"{what} must be a string NAME[:KEY=VALUE...][,...], got {spec!r}")
    items = [n.strip() for n in _split_top(spec, ",", what)]
    if any(not n for n in items):
        raise ValueError(f"{what} {spec!r} has an empty task (two commas in a row, or one at "
                         "an end); a task mix is NAME or NAME:KEY=VALUE:..., comma-separated")
    return items


def task_specs(spec: str, options: Mapping[str, Any] | None = None,
               what: str = "task mix") -> list[tuple[str, dict]]:
    """``(scenario name, its options)`` of each task of ``spec``: tasks comma-separated, each
    ``NAME`` or ``NAME:KEY=VALUE:KEY=VALUE...`` (a training run's task mix,
    ``crossing:n_agents=4:radius=2,swap``; spaces around the parts are dropped); ``options``
    (the run's ``--option`` values) under each task's own. ``ValueError`` (naming ``what``)
    for an empty task or name and for a task given twice (the same name and options in any
    order, a registered generator's declared defaults filled in: ``crossing`` and
    ``crossing:n_agents=4`` are one task where 4 is the default). Commas and colons inside a
    TOML array, table or string are part of the value (``swap:radius=[2, 3]`` is one task).
    An unknown name is not refused here (:func:`make_scenario` does)."""
    items = task_items(spec, what)
    tasks: list[tuple[str, dict]] = []
    given: list[str] = []
    for item in items:
        name, *assignments = (part.strip() for part in _split_top(item, ":", what))
        if not name:
            raise ValueError(f"{what} {spec!r}: the task {item!r} has no scenario name")
        task = (name, {**(options or {}), **parse_assignments(assignments, f"{what} {item}")})
        same = [g for g, t in zip(given, tasks, strict=True) if _same_task(task, t)]
        if same:
            raise ValueError(f"{what} {spec!r} lists the task {item!r} more than once ("
                             f"{same[0]!r} is the same scenario and options, defaults filled "
                             "in); give each task once")
        tasks.append(task)
        given.append(item)
    return tasks


def _split_top(text: str, sep: str, what: str) -> list[str]:
    """``text`` split at each ``sep`` outside the TOML arrays, inline tables and strings of its
    values: a quote or bracket opens one only where a value or an element starts (after
    ``=``, ``[``, ``{`` or ``,``), so a bare word keeps its apostrophes and brackets
    (``label=don't``); ``ValueError`` for one left open."""
    parts, closers, start, i = [], [], 0, 0
    quote, prev = "", sep  # prev: the last character outside strings that is not a space
    while i < len(text):
        ch = text[i]
        if quote:
            if ch == "\\" and quote == '"':
                i += 1  # (an escaped character of a basic string)
            elif ch == quote:
                quote, prev = "", ch
        elif ch in "\"'" and (prev in "=[{," or prev == ch):  # (prev == ch: a ''' string)
            quote = ch
        elif ch in "[{" and prev in "=[{,":
            closers.append("]" if ch == "[" else "}")
        elif closers and ch == closers[-1]:
            closers.pop()
        elif ch == sep and not closers:
            parts.append(text[start:i])
            start = i + 1
        if not quote and not ch.isspace():
            prev = ch if not (ch == sep and not closers) else sep
        i += 1
    if quote or closers:
        raise ValueError(f"{what} {text!r} leaves a {'string' if quote else 'TOML array or table'} "
                         f"open (a missing {quote or closers[-1]}); close it, or quote the "
                         "value")
    parts.append(text[start:])
    return parts


def _same_task(a: tuple[str, dict], b: tuple[str, dict]) -> bool:
    """Two tasks of a mix with the same name and the same options once a registered
    generator's defaults are filled in and its declared types applied (:func:`_filled`);
    other values compare as :func:`_same_value` (``flag=true`` and ``flag=1`` are two tasks)."""
    (na, oa), (nb, ob) = _filled(a), _filled(b)
    return na == nb and oa.keys() == ob.keys() and all(_same_value(oa[k], ob[k]) for k in oa)


def _same_value(x: Any, y: Any) -> bool:
    """Whether two option values are the same: numbers by value (``2`` and ``2.0``; a bool is
    not a number here), arrays element by element, anything else of one type by ``==``."""
    number = (int, float, np.integer, np.floating)
    if (isinstance(x, number) and isinstance(y, number)
            and not isinstance(x, (bool, np.bool_)) and not isinstance(y, (bool, np.bool_))):
        return bool(x == y)
    if type(x) is not type(y):
        return False
    if isinstance(x, np.ndarray):
        return x.shape == y.shape and bool(np.array_equal(x, y))
    try:
        return bool(x == y)
    except (TypeError, ValueError):  # (a value whose == is not a truth value)
        return x is y


def _filled(task: tuple[str, dict]) -> tuple[str, dict]:
    """``task`` with the declared defaults of its generator's options that it does not give,
    and its values of declared options in their declared type (a value of the wrong type
    stays as given: :func:`make_scenario` refuses it). Unknown names and fixed scenarios are
    returned as they are."""
    name, given = task
    info = _REGISTRY.get(name)
    if info is None or info.kind == "fixed":
        return task
    full = {o.name: o.default for o in info.options}
    declared = {o.name: o for o in info.options}
    for key, value in given.items():
        try:
            full[key] = _typed(name, declared[key], value) if key in declared else value
        except ValueError:
            full[key] = value
    return name, full


def _typed(scenario: str, option: ScenarioOption, value: Any) -> Any:
    """``value`` of ``option`` checked against its declared ``int``/``float``/``bool``/``str``
    type (an int is a float too; a float with an integral value is an int); ``ValueError``
    naming the option otherwise. Other annotations are passed through."""
    tp = option.type
    bad = ValueError(f"option {option.name!r} of scenario {scenario!r} must be "
                     f"{getattr(tp, '__name__', tp)} [{option.unit}], got {value!r} "
                     f"({type(value).__name__})")
    if tp is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise bad
        return bool(value)
    if tp in (int, float) and (isinstance(value, (bool, np.bool_))
                               or not isinstance(value, (int, float, np.integer, np.floating))):
        raise bad
    if tp is int:
        if isinstance(value, (int, np.integer)):
            return int(value)
        if not (np.isfinite(value) and float(value).is_integer()):
            raise bad
        return int(value)
    if tp is float:
        return float(value)
    if tp is str and not isinstance(value, str):
        raise bad
    return value
