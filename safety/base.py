"""The safety-filter interface: what a shield is, and the registry that names them.

A *safety filter* maps the nominal linearised inputs u^o of a batch of vehicles to filtered ones
u, from what the vehicles sense. It sits between any policy and the wheels, in every env of the
package (``gymnasium.make(..., shield=...)``, ``multi_v0.parallel_env(shield=...)``, the vector
env, :class:`~unicycle_env.world.World`) and in every command (``unicycle eval|compare|certify|
train --shield ...``). A filter is chosen by name (:func:`make_filter`) or given as an instance.

Writing one (one new file)::

    import numpy as np
    from unicycle_env.safety import SafetyFilter, register_filter

    @register_filter("half-near")
    class HalfNear(SafetyFilter):
        '''Halve the input whenever anything is sensed.'''
        def filter(self, inputs):
            near = inputs.sensed.any(axis=-1, keepdims=True)           # (B, N, 1)
            return np.where(near, 0.5 * inputs.u_nominal, inputs.u_nominal)

The world does the rest, for every filter alike (so a filter cannot break these):

* It hands the filter :class:`FilterInputs`; ``u_nominal`` is already bounded to ‖u^o‖ <= mu_bar
  (the hypothesis of Theorems 4.1/4.2 for any nominal input).
* It bounds the returned u to ‖u‖ <= mu_bar (:func:`unicycle_env.safety.avoidance.clip_to_disc`),
  keeps ``u = u^o`` bit for bit where the vehicle's filter is off (``inputs.on`` False) or where the
  filter reports itself inactive, and maps u back to the action type (accelerations radially,
  wheel torques through the exact inverses of (5) and (2)).
* The filter's diagnostics must be finite ``(B, N)`` numbers (they become info values and
  table columns): report a stand-in such as R for "nothing sensed", not inf.
* the infos always show ``shield_active``, ``shield_u_nominal``, ``shield_u``,
  ``shield_intervention`` ‖u − u^o‖ and ``shield_nearest_estimate``, plus ``shield_<name>`` for
  the filter's own per-vehicle diagnostics (such as ``shield_V`` for the paper's law), named in
  :attr:`SafetyFilter.diagnostics` (``info["shield"][name]`` with ``info_format="nested"``).

How it runs. A filter's ``filter`` is the specification, and it runs as written, in Python,
between two compiled calls of the world's step (the stages before and after it stay
compiled): a filter of one's own pays for its own numpy and little more. A filter may name a
compiled stage that stands for its ``filter`` (:meth:`SafetyFilter.compiled`): the built-ins
do (the paper's law, the CBF-QP), and the world's compiled step then runs the filter inside
its one call. A subclass that overrides ``filter`` (or what the compiled stage implements)
runs its own Python. The world reads this when the filter is set
(:meth:`unicycle_env.world.World.set_filter`), never per step.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Mapping
from typing import Any, TypeAlias, TypeVar, overload

import numpy as np

__all__ = ["FilterInputs", "SafetyFilter", "CompiledFilter", "NoFilter", "register_filter",
           "unregister_filter", "make_filter", "filter_names", "filter_name", "is_no_filter",
           "SHIELD_ALIASES", "BUILTIN_FILTERS", "RESERVED_DIAGNOSTICS", "COMPILED_KINDS",
           "intervention_terms", "inherits", "freeze_compiled", "ShieldSpec", "FilterOutput"]


def intervention_terms(du1: float | np.ndarray, du2: float | np.ndarray) -> float | np.ndarray:
    """The intervention ‖u − u^o‖ [m/s^2] from the components of ``u − u^o`` (elementwise;
    numbers or arrays): how far a filter moved the nominal input (``shield_intervention``)."""
    return np.sqrt(du1 * du1 + du2 * du2)


RESERVED_DIAGNOSTICS = ("active", "u", "u_nominal", "intervention", "nearest_estimate")
"""Shield info keys (``shield_<key>``) the world fills itself; a filter's diagnostics cannot
take them (``"active"`` is the filter's activity flags, returned beside its diagnostics)."""

_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}")
_DEVICES = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)),
            *(f"lpt{i}" for i in range(10))}


@dataclasses.dataclass(frozen=True)
class FilterInputs:
    """What a filter may use, for B worlds of N vehicles, each with C neighbour slots.

    Entities ``e = 0 … E−1`` are the N vehicles (a vehicle never senses itself), then the
    static obstacles, then the scripted movers (:mod:`unicycle_env.world`). Each vehicle holds
    what it senses in C *slots* (the last axis of the per-neighbour arrays): its sensed
    entities in increasing entity index, then empty slots (``sensed`` False, ``entities`` −1).
    So a filter written over that axis (sums, minima, masks with ``sensed``) costs O(N·C),
    not O(N·E), and C grows only with the densest neighbourhood.

    Every array is a read-only view or a copy: a filter cannot change the world through them
    (writing raises ``ValueError: assignment destination is read-only``). The per-slot arrays
    the world derives from ``entities`` (:data:`DERIVED_FIELDS`: ``kinds`` … ``Delta_hold``)
    are made at the first access to any of them, from the step's own copy of ``entities``, so
    a filter that reads none of them does not pay for them (about 15 µs a step in a single
    env), and a late read still sees the step they were made for. Until then ``vars(inputs)``
    holds a private ``_derive`` instead of them: :func:`dataclasses.asdict`,
    :func:`dataclasses.replace`, copies and pickles see every field.

    Attributes:
        u_nominal: ``(B, N, 2)`` nominal linearised inputs u^o of (6), ‖u^o‖ <= mu_bar [m/s^2].
        z: ``(B, N, 2)`` front points z_i (4) [m] (the vehicle's own state, known exactly).
        z_dot: ``(B, N, 2)`` front-point velocities ż_i [m/s].
        estimates: ``(B, N, C, 2)`` estimated entity centres ẑ_e (delayed, noisy, quantised,
            held over dropouts) [m]; meaningful where ``sensed``.
        sensed: ``(B, N, C)`` True where the slot holds an estimate (the entity's delayed
            centre z_e^c(t − T_i) within the detection radius R of z_i, see
            :mod:`unicycle_env.world`; never itself).
        entities: ``(B, N, C)`` the entity index of each slot (−1 where empty).
        on: ``(B, N)`` True where the vehicle's filter is switched on.
        shielding: ``(B, N)`` True where the vehicle runs a safety filter in this step (equal
            to ``on``: every filter runs inside the world's step). What a cooperative filter
            (the CBF-QP's reciprocal split) reads, at ``shielding[b, entities]`` for the
            slots that hold vehicles.
        kinds: ``(B, N, C)`` per slot: 0 for static obstacles, 1 for vehicles and movers.
        cooperative: ``(B, N, C)`` per slot: True for the vehicles (entities that run a filter
            of their own may share the avoidance effort; obstacles and movers do not).
        radii: ``(B, N, C)`` per slot: the entity's body radius [m].
        speed_bounds: ``(B, N, C)`` per slot: the bound on the entity's centre speed [m/s]:
            F/k (Lemma 2.1) for vehicles, the path's bound for movers, 0 for static obstacles.
        body_radius: ``(N,)`` the vehicles' own body radii [m].
        mu_bar: ``(N,)`` input bounds of (6) [m/s^2]; k: ``(N,)`` damping [1/s]; L: ``(N,)``
            front-point offsets [m].
        r, R, h, K_a, Delta: ``(B, N, C)`` per slot, the avoidance design of Section 4.3 of
            the vehicle against the slot's entity: avoidance radius r [m], detection radius R
            [m], inner radius h = r̄ + Δ [m] of (17), gain K_a of (18) [m^4/s^2], sensing error
            bound Δ of (24) [m] (the design against a moving entity in empty slots);
        Delta_hold: ``(B, N, C)`` what the torque hold adds to that error over one control
            period, ``(η_z + η_j^c)·dt`` [m]
            (:attr:`unicycle_env.safety.design.AvoidanceDesign.Delta_hold`).
        rule: the composition rule for several entities
            (:data:`unicycle_env.safety.avoidance.RULES`).
        dt: control period [s]; t: ``(B,)`` time [s].
    """

    u_nominal: np.ndarray
    z: np.ndarray
    z_dot: np.ndarray
    estimates: np.ndarray
    sensed: np.ndarray
    entities: np.ndarray
    on: np.ndarray
    shielding: np.ndarray
    kinds: np.ndarray
    cooperative: np.ndarray
    radii: np.ndarray
    speed_bounds: np.ndarray
    body_radius: np.ndarray
    mu_bar: np.ndarray
    k: np.ndarray
    L: np.ndarray
    r: np.ndarray
    R: np.ndarray
    h: np.ndarray
    K_a: np.ndarray
    Delta: np.ndarray
    Delta_hold: np.ndarray
    rule: str
    dt: float
    t: np.ndarray

    def __getattr__(self, name: str) -> Any:
        # (called only for a name not in the instance: a derived field not made yet)
        derive = self.__dict__.get("_derive")
        if derive is None or name not in DERIVED_FIELDS:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        self._materialise()
        return self.__dict__[name]

    def _materialise(self) -> None:
        """Make the derived fields (:data:`DERIVED_FIELDS`) now, if they are not yet."""
        derive = self.__dict__.pop("_derive", None)
        if derive is not None:
            self.__dict__.update(derive())

    def __getstate__(self) -> dict[str, Any]:
        self._materialise()  # (a copy or a pickle holds every field)
        return dict(self.__dict__)

    @property
    def offsets(self) -> np.ndarray:
        """``(B, N, C, 2)`` vectors ``z_i − ẑ_e`` from each slot's estimate to the front point
        [m]."""
        return self.z[:, :, None, :] - self.estimates


DERIVED_FIELDS = frozenset({"kinds", "cooperative", "radii", "speed_bounds", "r", "R", "h",
                            "K_a", "Delta", "Delta_hold"})
"""The :class:`FilterInputs` fields a world makes at their first access (per-slot tables
derived from the step's ``entities``)."""

COMPILED_KINDS = ("avoidance", "cbf-qp")
"""The compiled filter stages the world's kernels implement (:class:`CompiledFilter`)."""


@dataclasses.dataclass(frozen=True)
class CompiledFilter:
    """A compiled stage that stands for a filter's ``filter`` (:meth:`SafetyFilter.compiled`).

    Attributes:
        kind: one of :data:`COMPILED_KINDS`: ``"avoidance"`` (the paper's law with the world's
            designs and rule) or ``"cbf-qp"`` (the CBF-QP with these options and the
            filter's ``distances``).
        gamma, boundary_layer, robust: the CBF-QP's options.
    """

    kind: str
    gamma: float = 0.0
    boundary_layer: float = 1.0
    robust: bool = False

    def __post_init__(self) -> None:
        if self.kind not in COMPILED_KINDS:
            raise ValueError(f"CompiledFilter.kind must be one of {COMPILED_KINDS}, got "
                             f"{self.kind!r}")


def inherits(obj: object, originals: Mapping[str, Callable[..., Any]]) -> bool:
    """Whether ``obj``'s methods are the ``originals`` (name -> function, as the class defined
    them): not overridden by a subclass, set on the instance or patched on the class. Then a
    compiled stage written for them still stands for them."""
    return all(getattr(type(obj), n, None) is fn and n not in vars(obj)
               for n, fn in originals.items())


_FROZEN_CLASSES: set[type] = set()
"""Filter classes of which a World runs an instance compiled (:func:`freeze_compiled`)."""


class _FilterClass(type):
    """The metaclass of :class:`SafetyFilter`: a class of which a World runs an instance
    compiled (or a base of it) refuses a new or replaced attribute, other than ``name``, from
    then on — a patched ``filter`` or option would otherwise reach the worlds that run it in
    Python and not those that run its compiled twin. A patch before any such world is made
    counts: that class has no compiled stage then (:func:`inherits`)."""

    def __setattr__(cls, name: str, value: Any) -> None:
        if cls in _FROZEN_CLASSES and name != "name":
            raise AttributeError(
                f"{cls.__name__}.{name} cannot be assigned: a World runs a {cls.__name__} "
                "compiled, from the class as it was when the filter was set; patch a new "
                "subclass of it instead")
        super().__setattr__(name, value)

    def __delattr__(cls, name: str) -> None:
        if cls in _FROZEN_CLASSES:
            raise AttributeError(f"{cls.__name__}.{name} cannot be deleted: a World runs a "
                                 f"{cls.__name__} compiled")
        super().__delattr__(name)


def freeze_compiled(f: SafetyFilter) -> None:
    """Mark ``f`` as run compiled by a World: from now on ``f`` refuses new attributes and its
    class and bases (up to :class:`SafetyFilter`) refuse patches (``AttributeError``), so the
    compiled copy of what the world read cannot go stale."""
    object.__setattr__(f, "_compiled_in", True)
    for cls in type(f).__mro__:
        if isinstance(cls, _FilterClass) and cls is not SafetyFilter:
            _FROZEN_CLASSES.add(cls)


class SafetyFilter(metaclass=_FilterClass):
    """Base class of the safety filters (see the module docstring).

    Subclasses implement :meth:`filter`. Class attributes:

    * ``name``: the registered name (set by :func:`register_filter`), used in tables and info.
    * ``diagnostics``: names of the per-vehicle ``(B, N)`` arrays :meth:`filter` returns besides
      u, exactly these (each appears in the infos as ``shield_<name>``; the world refuses a
      missing or an undeclared one); ``"active"`` is reserved for the activity flags.
    * ``uses_rule``: whether the filter reads ``inputs.rule`` (the composition rule of several
      entities); ``unicycle certify`` sweeps the rules only for filters that do.

    A filter should be stateless (the same instance may serve several worlds); state that
    depends on the episode belongs in the observation of the policy, not here.
    """

    name: str = "custom"
    diagnostics: tuple[str, ...] = ()
    uses_rule: bool = False

    def __setattr__(self, name: str, value: Any) -> None:
        if getattr(self, "_compiled_in", False) and name != "name":
            raise AttributeError(
                f"{type(self).__name__}.{name} cannot be assigned: a World runs this filter "
                "compiled, from what it read when the filter was set; make a new filter and "
                "set it (world.set_filter)")
        object.__setattr__(self, name, value)

    def filter(self, inputs: FilterInputs) -> FilterOutput:
        """Filtered inputs from :class:`FilterInputs`.

        Returns:
            ``u`` ``(B, N, 2)`` [m/s^2], or ``(u, diagnostics)`` with a dict of named ``(B, N)``
            arrays; an ``"active"`` entry (bools) says where the filter acted (default: where
            u differs from ``inputs.u_nominal``).
        """
        raise NotImplementedError(f"{type(self).__name__} must implement filter(inputs)")

    def compiled(self) -> CompiledFilter | None:
        """The compiled stage that stands for :meth:`filter`, or None (the default: the world
        runs :meth:`filter` itself, in Python, between two compiled calls). Read when the
        filter is set on a world; a filter a world runs compiled refuses new attributes from
        then on (``AttributeError``), so no later patch is silently ignored."""
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


FilterOutput: TypeAlias = np.ndarray | tuple[np.ndarray, Mapping[str, np.ndarray]]
"""What :meth:`SafetyFilter.filter` returns: ``u`` ``(B, N, 2)`` [m/s^2], or ``(u,
diagnostics)`` with named ``(B, N)`` arrays."""

ShieldSpec: TypeAlias = bool | np.bool_ | str | SafetyFilter
"""What a ``shield`` argument takes (:func:`make_filter`): ``True``/``False``, a registered name
(or ``"on"``/``"off"``), or a :class:`SafetyFilter` instance."""

_F = TypeVar("_F", bound=Callable[[], SafetyFilter])
_C = TypeVar("_C", bound="SafetyFilter | type[SafetyFilter]")

_REGISTRY: dict[str, Callable[[], SafetyFilter]] = {}

SHIELD_ALIASES = {True: "avoidance", False: "none", "on": "avoidance", "off": "none"}
"""What the booleans and the CLI's ``on``/``off`` mean: the paper's law, or no filter."""

BUILTIN_FILTERS = ("none", "avoidance")
"""Names that cannot be replaced or removed: ``shield=True``/``False`` always mean them."""


@overload
def register_filter(name: str, factory: None = None, *,
                    replace: bool = False) -> Callable[[_F], _F]: ...


@overload
def register_filter(name: str, factory: _F, *, replace: bool = False) -> _F: ...


def register_filter(name: str, factory: Callable[[], SafetyFilter] | None = None, *,
                    replace: bool = False) -> Any:
    """Register a filter under ``name``: ``register_filter("x")(cls)`` (a decorator) or
    ``register_filter("x", factory)`` for a callable returning a configured instance (for
    example ``lambda: MyFilter(gain=2)``). ``ValueError`` for an empty name, a name with a comma
    (the CLIs split on commas), a taken name unless ``replace=True``, and the built-in names
    (:data:`BUILTIN_FILTERS`) once registered."""
    if (not isinstance(name, str) or not _NAME.fullmatch(name) or name.endswith(".")
            or name.split(".")[0].lower() in _DEVICES):
        raise ValueError(f"a filter name must be at most 64 letters, digits and _ . + - (not "
                         f"starting with . + -, not ending with ., not a device name: it names "
                         f"folders and CSV cells), got {name!r}")
    clash = [n for n in _REGISTRY if n.lower() == name.lower() and n != name]
    if clash:
        raise ValueError(f"filter name {name!r} differs from the registered {clash[0]!r} only "
                         "by case (one folder on some file systems)")
    if name in ("on", "off", "both"):
        raise ValueError(f"{name!r} is a shield alias of the CLIs, not a filter name")

    def add(obj: _F) -> _F:
        if name in _REGISTRY and name in BUILTIN_FILTERS:
            raise ValueError(f"{name!r} is a built-in safety filter and cannot be replaced "
                             "(shield=True/False mean it); register yours under another name")
        if name in _REGISTRY and not replace:
            raise ValueError(f"a safety filter named {name!r} is already registered; pass "
                             "replace=True to replace it")
        if isinstance(obj, type) and issubclass(obj, SafetyFilter):
            check_filter(obj)
            if "name" not in vars(obj):  # the class's own name: its first registration
                obj.name = name
        elif not callable(obj):
            raise TypeError(f"register_filter needs a SafetyFilter subclass or a factory, got "
                            f"{type(obj).__name__}")
        _REGISTRY[name] = obj
        return obj

    return add if factory is None else add(factory)


def unregister_filter(name: str) -> None:
    """Remove a registered filter (``KeyError`` if absent; ``ValueError`` for a built-in)."""
    if name in BUILTIN_FILTERS:
        raise ValueError(f"{name!r} is a built-in safety filter and cannot be removed")
    del _REGISTRY[name]


def filter_names() -> tuple[str, ...]:
    """The registered filter names, in registration order (``none`` and ``avoidance`` first)."""
    return tuple(_REGISTRY)


def make_filter(spec: ShieldSpec | None) -> SafetyFilter:
    """The filter ``spec`` names: ``False``/``"none"`` (:class:`NoFilter`), ``True``/
    ``"avoidance"`` (the paper's law (16)), another registered name, or a
    :class:`SafetyFilter` instance (returned as is).

    Raises:
        TypeError: another type (arrays of booleans included: which vehicles shield is a
            separate argument, ``shielded_agents``). ValueError: an unknown name, listing the
            registered ones.
    """
    if isinstance(spec, SafetyFilter):
        return check_filter(spec)
    if isinstance(spec, (bool, np.bool_)):
        spec = SHIELD_ALIASES[bool(spec)]
    if spec is None:
        raise TypeError("shield=None is not a filter: give False/'none' (no filter) or True/"
                        "'avoidance' (the paper's law), another registered name or an instance")
    if isinstance(spec, type) and issubclass(spec, SafetyFilter):
        raise TypeError(f"shield must be a filter instance, got the class {spec.__name__} "
                        f"(write {spec.__name__}())")
    if not isinstance(spec, str):
        raise TypeError(
            f"shield must be a filter name ({', '.join(filter_names())}), True/False or a "
            f"unicycle_env.safety.SafetyFilter instance, got {type(spec).__name__}; which vehicles "
            "shield is a separate argument (shielded_agents)")
    spec = SHIELD_ALIASES.get(spec, spec)
    if spec not in _REGISTRY:
        raise ValueError(f"unknown safety filter {spec!r}; registered: "
                         f"{', '.join(filter_names())} (or True/False, 'on'/'off')")
    made = _REGISTRY[spec]()
    if not isinstance(made, SafetyFilter):
        raise TypeError(f"the factory registered as {spec!r} returned "
                        f"{type(made).__name__}, not a unicycle_env.safety.SafetyFilter")
    made.name = spec  # the instance is named by its registration
    return check_filter(made)


def check_filter(f: _C) -> _C:
    """``f`` (a filter or its class) with ``diagnostics`` a tuple of distinct strings, none of
    :data:`RESERVED_DIAGNOSTICS`; ``ValueError`` naming the filter otherwise."""
    diags = getattr(f, "diagnostics", ())
    label = f.__name__ if isinstance(f, type) else type(f).__name__
    if (not isinstance(diags, (tuple, list)) or not all(isinstance(d, str) for d in diags)
            or len(set(diags)) != len(diags)):
        raise ValueError(f"{label}.diagnostics must be a tuple of distinct names, got {diags!r}")
    reserved = set(diags) & set(RESERVED_DIAGNOSTICS)
    if reserved:
        raise ValueError(f"{label}.diagnostics uses reserved name(s) {sorted(reserved)} (the "
                         f"world fills {', '.join(RESERVED_DIAGNOSTICS)})")
    return f


def is_no_filter(f: object) -> bool:
    """Whether ``f`` is the built-in :class:`NoFilter`, unpatched (a subclass, or a patched
    ``filter``, is a filter that runs)."""
    return (type(f) is NoFilter and NoFilter.filter is _NOFILTER_FN
            and "filter" not in vars(f))


def filter_name(spec: ShieldSpec) -> str:
    """The name a filter spec stands for in tables and run records (``"none"``,
    ``"avoidance"``, a registered name, or an instance's ``name``)."""
    return make_filter(spec).name


@register_filter("none")
class NoFilter(SafetyFilter):
    """No safety filter: u = u^o (the vehicles it is given to do not shield)."""

    def filter(self, inputs: FilterInputs) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """``u = u^o``, never active."""
        return inputs.u_nominal, {"active": np.zeros(inputs.on.shape, dtype=bool)}


_NOFILTER_FN = NoFilter.filter
