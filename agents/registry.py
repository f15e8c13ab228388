"""The policies known by name, and the one function that makes a policy from a name or a path.

``--policy`` of every command goes through :func:`make_policy`: ``tracking`` (law (10),
:class:`unicycle_env.agents.tracking.TrackingAgent`), ``tracking-resolve`` (law (10) with the
deadlock resolution of :mod:`unicycle_env.agents.resolve`, its tangential rule),
``tracking-detour`` (law (10) with its detour rule), ``tracking-navigate`` (law (10) with the
detour toward a carrot on the static map, :mod:`unicycle_env.agents.navigate`), ``zero``,
``random``, a trained run folder or SB3 model (:func:`unicycle_env.agents.learned.load_policy`),
or any of them behind :data:`RESOLVE_PREFIX`, :data:`DETOUR_PREFIX` or
:data:`NAVIGATE_PREFIX`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .named import NAMED_POLICIES, RESOLVED_POLICIES

if TYPE_CHECKING:
    from unicycle_env.scenarios.base import ScenarioFamily

    from .base import Policy

__all__ = ["NAMED_POLICIES", "RESOLVE_PREFIX", "DETOUR_PREFIX", "NAVIGATE_PREFIX", "policy_path",
           "check_policy", "make_policy"]

RESOLVE_PREFIX = "resolve:"
"""``--policy resolve:NAME`` is policy NAME (a name or a run folder) with the deadlock
resolution of :mod:`unicycle_env.agents.resolve` in its nominal layer; ``tracking-resolve`` is
``resolve:tracking``."""

DETOUR_PREFIX = "detour:"
"""``--policy detour:NAME`` is policy NAME with the detour rule of
:mod:`unicycle_env.agents.resolve` in its nominal layer; ``tracking-detour`` is
``detour:tracking``."""

NAVIGATE_PREFIX = "navigate:"
"""``--policy navigate:NAME`` is policy NAME with the navigation rule
(:mod:`unicycle_env.agents.navigate`) in its nominal layer; ``tracking-navigate`` is
``navigate:tracking``."""

_PREFIXES = {RESOLVE_PREFIX: "tangent", DETOUR_PREFIX: "detour", NAVIGATE_PREFIX: "navigate"}
_RESOLVED = {name: next(p for p, r in _PREFIXES.items() if r == rule)
             for name, rule in RESOLVED_POLICIES.items()}  # tracking-detour: "detour:", ...


def _prefix(name: str) -> str | None:
    return next((p for p in _PREFIXES if name.startswith(p)), None)


def policy_path(name: str) -> str:
    """The policy a ``--policy`` value names, without its prefix (:data:`RESOLVE_PREFIX`,
    :data:`DETOUR_PREFIX`, :data:`NAVIGATE_PREFIX`): what a fingerprint or a label is taken
    of."""
    prefix = _prefix(name)
    return name if prefix is None else name[len(prefix):]


def check_policy(name: str) -> None:
    """``ValueError`` unless ``name`` is a policy :func:`make_policy` can build: a name of
    :data:`NAMED_POLICIES`, an existing path, or either behind one prefix once
    (:data:`RESOLVE_PREFIX`, :data:`DETOUR_PREFIX`, :data:`NAVIGATE_PREFIX`; checked without
    loading a model)."""
    inner = policy_path(name)
    if _prefix(inner) is not None or (inner != name and inner in _RESOLVED):
        raise ValueError(f"policy {name!r} resolves a policy twice; give it once")
    if not inner.strip():
        raise ValueError(f"the policy name is empty ({name!r}); give one of "
                         f"{', '.join(NAMED_POLICIES)} or a run folder")
    if inner not in NAMED_POLICIES and not Path(inner).exists():
        raise ValueError(f"policy must be one of {', '.join(NAMED_POLICIES)}, an existing "
                         f"path, or one of them after {RESOLVE_PREFIX!r}, {DETOUR_PREFIX!r} or "
                         f"{NAVIGATE_PREFIX!r} "
                         f"(the deadlock resolution over it); {name!r} is none of them")


def make_policy(name: str, scenario: ScenarioFamily, action_type: str = "acceleration",
                seed: int = 0, control_dt: float = 0.02) -> Policy:
    """A policy from a name of :data:`NAMED_POLICIES`, a path to a trained model, or either
    behind :data:`RESOLVE_PREFIX`, :data:`DETOUR_PREFIX` or :data:`NAVIGATE_PREFIX`:
    ``tracking-resolve`` =
    ``resolve:tracking`` is law (10) with the deadlock resolution of
    :mod:`unicycle_env.agents.resolve` (its tangential rule, default parameters, called every
    ``control_dt`` [s]), ``tracking-detour`` = ``detour:tracking`` with its detour rule,
    ``tracking-navigate`` = ``navigate:tracking`` with the navigation rule;
    ``resolve:runs/ppo`` resolves a trained policy's actions."""
    from .named import make_named, shared_params
    from .resolve import ResolvingPolicy

    check_policy(name)
    prefix = _prefix(name)
    if prefix is not None and policy_path(name) == "tracking":  # resolve:tracking, ...
        name = next(n for n, p in _RESOLVED.items() if p == prefix)
    if name in NAMED_POLICIES:
        return make_named(name, scenario, action_type, seed, control_dt)
    if prefix is not None:
        base = make_policy(policy_path(name), scenario, action_type, seed, control_dt)
        under = getattr(base, "run", {}).get("residual", {}).get("base")
        if under in _RESOLVED:
            raise ValueError(f"policy {name!r} resolves a policy twice: the run is a residual "
                             f"over {under}; give it without {prefix!r}")
        kind = getattr(base, "action_type", None) or action_type
        policy = ResolvingPolicy(base, action_type=kind,
                                 params=shared_params(scenario) if kind == "wheel_torque"
                                 else None, control_dt=control_dt, rule=_PREFIXES[prefix])
        policy.n_neighbours = getattr(base, "n_neighbours", None)
        policy.agents = getattr(base, "agents", None)
        policy.team_size = getattr(base, "team_size", None)
        return policy
    from .learned import load_policy

    return load_policy(Path(name), control_dt=control_dt, scenario=scenario)
