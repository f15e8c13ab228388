"""Residual policies: a base policy plus a learned, bounded correction.

A residual run of ``unicycle train --residual BASE`` learns a correction on top of a base
policy (law (10), law (10) with the deadlock resolution of :mod:`unicycle_env.agents.resolve`,
or any policy :func:`unicycle_env.agents.registry.make_policy` builds) instead of an action from
nothing, so training starts where the base is (the base arrives; the correction learns to make
it faster, or to mend where it does not). Per observation row, with the base action a_b in
``[-1, 1]²`` and the learned output c:

    a = clip(a_b + scale · clip(c, −1, 1), −1, 1)                           (the residual action)

and the learned part sees the row with a_b appended (``D + 2`` entries, :func:`residual_input`),
so it knows what it corrects (a resolution holding its tangential component, say). ``scale``
bounds the correction: each action entry moves by at most ``scale`` (in action units: for
acceleration actions ``scale·mu_bar`` per axis before the square-to-disc map). The safety filter
acts after it, on the combined action, like on any nominal input: Theorems 4.1/4.2 hold for
any ‖u^o‖ <= mu_bar.

Near its reference the correction fades out: it is multiplied by ``min(1, (‖z − z^d‖/ρ)²)``
with ρ = ``fade`` [m] (default 0.3 m, the deadlock rule's "far" threshold), so a vehicle at its
reference is held by the base alone — law (10)'s error decays exponentially there (Theorem 3.1),
and a correction of order ‖z − z^d‖² cannot move its equilibrium. Without the fade a learned
correction that is small but not zero at the reference leaves the vehicle standing a few
centimetres off it: close in tracking error, but never arrived (0 % arrivals within
:data:`unicycle_env.train.metrics.ARRIVAL_TOLERANCE` in ``crossing`` and ``swap`` N = 4).

Both the training env (:class:`unicycle_env.train.sb3.ResidualVecEnv`) and the evaluated policy
(:class:`ResidualPolicy`) call these two functions: the one copy of the composition.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["RESIDUAL_SCALE", "RESIDUAL_FADE", "residual_input", "residual_action",
           "ResidualPolicy"]

RESIDUAL_SCALE = 0.5
"""Default bound of the learned correction, in action units per entry [-]."""
RESIDUAL_FADE = 0.3
"""Default fade radius ρ [m]: within it of its reference a vehicle's correction falls as
(‖z − z^d‖/ρ)²."""


def check_scale(scale: Any) -> float:
    """``scale`` as a float in (0, 2] (``ValueError`` otherwise: 2 lets the correction reach
    any action from any base action)."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)) \
            or not np.isfinite(scale) or not 0.0 < float(scale) <= 2.0:
        raise ValueError(f"residual scale must be a number in (0, 2], got {scale!r}")
    return float(scale)


def residual_input(obs: ArrayLike, base_action: ArrayLike) -> np.ndarray:
    """The learned part's input: observation rows ``(..., D)`` with the base action
    ``(..., 2)`` appended, ``(..., D + 2)`` float32."""
    obs = np.asarray(obs, dtype=np.float32)
    base = np.asarray(base_action, dtype=np.float32).reshape(obs.shape[:-1] + (2,))
    return np.concatenate([obs, base], axis=-1)


def check_fade(fade: Any) -> float:
    """``fade`` as a float >= 0 [m] (``ValueError`` otherwise; 0: no fade)."""
    if isinstance(fade, bool) or not isinstance(fade, (int, float, np.integer, np.floating)) \
            or not np.isfinite(fade) or float(fade) < 0.0:
        raise ValueError(f"residual fade must be a number >= 0 [m], got {fade!r}")
    return float(fade)


def residual_action(base_action: ArrayLike, correction: ArrayLike, scale: float,
                    obs: ArrayLike | None = None, fade: float = 0.0) -> np.ndarray:
    """``clip(a_b + scale·φ·clip(c, −1, 1), −1, 1)`` ``(..., 2)`` float32 with the fade
    ``φ = min(1, (‖z − z^d‖/fade)²)`` of the observation rows ``obs`` (module docstring;
    φ = 1 with ``fade = 0``)."""
    from unicycle_env.world.consts import OBS

    a = np.asarray(base_action, dtype=np.float64)
    c = np.clip(np.asarray(correction, dtype=np.float64), -1.0, 1.0)
    if fade > 0.0 and obs is not None:
        err = np.asarray(obs, dtype=np.float64)[..., OBS["err"]:OBS["err"] + 2]
        phi = np.minimum(1.0, (err * err).sum(axis=-1) / (fade * fade))
        c = c * phi.reshape(a.shape[:-1])[..., None]
    return np.clip(a + scale * c, -1.0, 1.0).astype(np.float32)


class ResidualPolicy:
    """A base policy plus a learned correction (module docstring).

    Args:
        base: the base policy (SB3's ``predict``; a recurrent one such as
            :class:`~unicycle_env.agents.resolve.ResolvingPolicy` carries its state through
            :meth:`predict`).
        learned: the correction, a policy with ``act(rows, deterministic)`` on rows of
            ``D + 2`` entries (:class:`~unicycle_env.agents.learned.LearnedPolicy`).
        scale: the correction's bound (:data:`RESIDUAL_SCALE`).
        fade: the fade radius ρ [m] (:data:`RESIDUAL_FADE`; 0: none).
        run: the run's ``run.json`` (what :attr:`n_neighbours`, :attr:`agents`,
            :attr:`action_type` read).

    The state is the base's (SB3's recurrent convention): pass it back with ``state=`` and
    ``episode_start``, or let the base keep it (calls without ``state``).
    """

    def __init__(self, base: Any, learned: Any, scale: float = RESIDUAL_SCALE,
                 run: Mapping[str, Any] | None = None, fade: float = RESIDUAL_FADE) -> None:
        if not callable(getattr(base, "predict", None)):
            raise ValueError(f"base must be a policy with predict(), got {type(base).__name__}")
        if not callable(getattr(learned, "act", None)):
            raise ValueError("learned must have act(rows, deterministic), got "
                             f"{type(learned).__name__}")
        self.base, self.learned, self.scale = base, learned, check_scale(scale)
        self.fade = check_fade(fade)
        self.run = dict(run or {})

    @property
    def action_type(self) -> str | None:
        """The run's action space (``run.json``)."""
        return self.run.get("action_type")

    @property
    def n_neighbours(self) -> int | None:
        """The neighbour slots of the run's observations (``run.json``)."""
        return self.run.get("n_neighbours")

    @property
    def agents(self) -> str | None:
        """``"ego"`` or ``"all"``, from the run's ``run.json``."""
        return self.run.get("agents")

    team_size = None  # shared weights: any number of vehicles

    def reset(self) -> None:
        """Forget the state the base keeps for calls without ``state``."""
        reset = getattr(self.base, "reset", None)
        if reset is not None:
            reset()

    def reseed(self, c: int) -> None:
        """Reseed the base for batch ``c``, if it has seeds."""
        reseed = getattr(self.base, "reseed", None)
        if reseed is not None:
            reseed(c)

    def predict(self, observation: ArrayLike | Mapping[str, ArrayLike], state: Any = None,
                episode_start: Any = None, deterministic: bool = True,
                ) -> tuple[np.ndarray | dict[str, np.ndarray], Any]:
        """SB3's ``predict`` on arrays of rows ``(..., D)`` or agent dicts: the base's action
        and state, the learned correction added (deterministic by default)."""
        width = getattr(self.learned, "obs_dim", None)
        rows = (next(iter(observation.values()), None) if isinstance(observation, Mapping)
                else observation)
        if width is not None and rows is not None and np.shape(rows)[-1] + 2 != width:
            raise ValueError(f"the residual policy takes observation rows of {width - 2} "
                             f"entries (n_neighbours={self.n_neighbours}), got "
                             f"{np.shape(rows)[-1]}")
        base, state = self.base.predict(observation, state=state, episode_start=episode_start,
                                        deterministic=True)
        if isinstance(observation, Mapping):
            names = list(observation)
            obs = np.stack([np.asarray(observation[n]) for n in names])
            a_b = np.stack([np.asarray(base[n]) for n in names])
        else:
            names, obs, a_b = None, np.asarray(observation), np.asarray(base)
        c = self.learned.act(residual_input(obs, a_b), deterministic)
        action = residual_action(a_b, c, self.scale, obs, self.fade)
        if names is not None:
            return {n: action[i] for i, n in enumerate(names)}, state
        return action, state
