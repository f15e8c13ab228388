"""Argument checks the envs share: reset seeds and options, and when ``step()`` may be called."""

from __future__ import annotations

import numbers

import gymnasium as gym

__all__ = ["ResetNeeded", "check_seed", "check_options", "check_count"]


class ResetNeeded(gym.error.ResetNeeded, ValueError):
    """``step()`` while no episode runs: before the first ``reset()``, after the episode ended
    (terminated or truncated), or after ``close()``; ``reset()`` starts a new one.

    Gymnasium's own error for a step out of order (its ``OrderEnforcing`` wrapper raises
    ``gymnasium.error.ResetNeeded`` for a step before ``reset()``), and a ``ValueError`` like
    every call the package cannot take (Python itself raises ``ValueError`` for I/O on a closed
    file), so ``except ValueError`` and ``except gymnasium.error.ResetNeeded`` both catch it.
    """


def check_seed(seed: object, name: str = "seed", allow_none: bool = True) -> int | None:
    """``seed`` as an int or None: ``TypeError`` unless it is an int (a Python or numpy
    integer, not a bool) or None (when ``allow_none``), ``ValueError`` if it is negative."""
    allowed = "an int >= 0 or None" if allow_none else "an int >= 0"
    if seed is None and allow_none:
        return None
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"{name} must be {allowed}, got {seed!r} ({type(seed).__name__})")
    if seed < 0:
        raise ValueError(f"{name} must be {allowed}, got {seed!r}")
    return int(seed)


def check_count(name: str, value: object, minimum: int = 1) -> int:
    """``value`` as an int: ``TypeError`` unless it is an int (Python or numpy, not a bool),
    ``ValueError`` if it is below ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int >= {minimum}, got {value!r} "
                        f"({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def check_options(options: object, allowed: tuple[str, ...] = (), where: str = "reset()",
                  check_keys: bool = True) -> dict:
    """``options`` as a dict: ``TypeError`` unless it is None or a dict, ``ValueError`` for a
    key outside ``allowed`` (when ``check_keys``)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise TypeError(f"options of {where} must be None or a dict, got {options!r} "
                        f"({type(options).__name__})")
    unknown = [k for k in options if k not in allowed]
    if check_keys and unknown:
        what = ", ".join(allowed) if allowed else "none (pass None or {})"
        raise ValueError(f"unknown key(s) {', '.join(sorted(map(repr, unknown)))} in the "
                         f"options of {where}; allowed: {what}")
    return options


def reward_options(constrained: object, reward_weights: object) -> dict:
    """The :class:`~unicycle_env.world.World` keywords of an env's ``constrained`` option and
    ``reward_weights``: with ``constrained=True`` (the constrained-RL configuration) the reward
    leaves out the safety and contact terms (:func:`~unicycle_env.world.constrained_weights`)
    and a contact is charged as cost instead of ending the episode (``contact_ends=False``);
    ``TypeError`` for a ``constrained`` that is not a bool."""
    import numpy as np

    from ..world import constrained_weights

    if not isinstance(constrained, (bool, np.bool_)):
        raise TypeError(f"constrained must be a bool, got {constrained!r}")
    if not constrained:
        return {"reward_weights": reward_weights}
    return {"reward_weights": constrained_weights(reward_weights),  # type: ignore[arg-type]
            "contact_ends": False}
