"""The sensing noise hook: where a world's random sensing errors come from.

At every sensing update (each step, and each reset) a world needs, for every vehicle i and
entity e it measures, the random part of the error model of vehicle i's
:class:`~unicycle_env.sensing.SensingModel`: a point in the unit disc (``u`` in [0, 1] and an
angle) for the disc noise, a standard normal pair for the Gaussian noise (truncated by the
world at ``noise_clip`` standard deviations), and a uniform draw in [0, 1) that loses the
sample when below ``dropout_prob``. The delay and the quantisation are not random. A
:class:`SensingNoise` supplies those draws (:class:`~unicycle_env.world.consts.StepDraws`); the
world turns them into estimates, so whatever a noise returns, every estimate stays within the
model's bound Δ (:meth:`~unicycle_env.sensing.SensingModel.error_bound`): the world refuses
draws outside their ranges (``ValueError``).

:class:`RandomNoise` (the default) draws from the env's generator in a fixed order, whatever
the geometry; it runs inside the world's compiled step. A noise with ``geometric = True`` sees
the geometry of the update it draws for (:class:`SensingView`: the front points after the
move and the delayed centres the vehicles measure) — the adversary's worst case
(:class:`unicycle_env.train.adversary.WorstCaseNoise`) is one. Writing one::

    from unicycle_env.world import RandomNoise, SensingNoise, World

    class Louder(SensingNoise):
        '''Every disc-noise sample at the rim.'''
        def draws(self, rng, view):
            d = RandomNoise().draws(rng, view)
            return d._replace(u=np.ones_like(d.u))

    world = World("paper-example1", noise=Louder())
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .consts import StepDraws

__all__ = ["SensingNoise", "RandomNoise", "SensingView", "check_draws", "random_draws",
           "random_draws_each"]

_NONE3, _NONE4 = np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 2))  # a noise source that is off


class SensingView:
    """What a noise may read of one sensing update of ``n`` worlds (read-only arrays).

    Attributes:
        shape: ``(n, N, E)``: worlds, vehicles, entities.
        sources: ``(disc, gauss, dropout)``: which error sources are on (some vehicle has a
            positive ``noise_radius``, ``noise_std``, ``dropout_prob``); a draw is an empty
            array for a source that is off.
        noise_radius, noise_std, noise_clip, dropout: ``(N,)`` the vehicles' sensing models.
        front_points: ``(n, N, 2)`` the front points z_i at the update [m].
        delayed_centres: ``(n, N, E, 2)`` the entities' centres z_e^c(t − T_i) the vehicles
            measure (before the noise) [m].
    """

    def __init__(self, world: Any, idx: np.ndarray, p: int) -> None:
        # world: the World (not imported: unicycle_env.world.world imports this module)
        self._world, self._idx, self._p = world, idx, p
        self.shape = (len(idx), world.N, world.E)
        self.sources = world._sources
        self.noise_radius, self.noise_std = world.noise_radius, world.noise_std
        self.noise_clip, self.dropout = world.noise_clip, world.dropout

    @property
    def front_points(self) -> np.ndarray:
        """``(n, N, 2)`` the front points z_i at the update [m] (read-only)."""
        out = self._world.front_points()[self._idx]
        out.flags.writeable = False
        return out

    @property
    def delayed_centres(self) -> np.ndarray:
        """``(n, N, E, 2)`` the entities' centres z_e^c(t − T_i) the vehicles measure, before
        the noise [m] (read-only)."""
        out = self._world.delayed_centres(self._idx, self._p)
        out.flags.writeable = False
        return out


class SensingNoise:
    """Base class of the sensing noise hooks (see the module docstring).

    Subclasses implement :meth:`draws`. ``geometric``: whether the draws depend on the
    geometry (the world then draws after the move, between two compiled calls); a noise that
    does not read ``view.front_points`` or ``view.delayed_centres`` leaves it False.
    """

    geometric: bool = False

    def draws(self, rng: np.random.Generator, view: SensingView) -> StepDraws:
        """The draws of one sensing update of ``view.shape`` from ``rng`` (the env's
        generator, or one world's generator when the world has one per world)."""
        raise NotImplementedError(f"{type(self).__name__} must implement draws(rng, view)")

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class RandomNoise(SensingNoise):
    """The sensing models' random errors, drawn from the generator in a fixed order (the disc
    noise's radius and angle draws in one call, Gaussian pairs, dropout draws; nothing for a
    source that is off), so the generator's stream does not depend on the geometry."""

    def draws(self, rng: np.random.Generator, view: SensingView) -> StepDraws:
        """:func:`random_draws` of ``view.shape`` for the sources that are on."""
        return StepDraws(*random_draws(rng, view.shape, view.sources))


def random_draws(rng: np.random.Generator, shape: tuple, sources: tuple) -> tuple:
    """:class:`RandomNoise`'s draws for ``shape`` ``(n, N, E)`` and the ``sources`` that are
    on, as a plain tuple in :class:`~.consts.StepDraws`' order."""
    disc, gauss, drop = sources
    if disc:  # radius and angle draws in one call (the angles rng.uniform(-pi, pi)'s)
        raw = rng.random((2,) + shape)
        u, turn = raw[0], raw[1]
    else:
        u, turn = _NONE3, _NONE3
    return (u, turn, rng.standard_normal(shape + (2,)) if gauss else _NONE4,
            rng.random(shape) if drop else _NONE3)


def random_draws_each(rngs: Sequence[np.random.Generator], idx: Sequence[int] | np.ndarray,
                      shape: tuple, sources: tuple) -> tuple:
    """:func:`random_draws` of worlds ``idx``, world ``b`` from its own generator ``rngs[b]``
    (``shape`` ``(N, E)``): the same numbers, in the same order per generator, as a call of
    :func:`random_draws` per world with ``(1, N, E)``, written into one array per source."""
    disc, gauss, drop = sources
    n = len(idx)
    raw = np.empty((n, 2) + shape) if disc else _NONE3  # (not read when the source is off)
    g = np.empty((n,) + shape + (2,)) if gauss else _NONE4
    d = np.empty((n,) + shape) if drop else _NONE3
    for j, b in enumerate(idx):
        r = rngs[b]
        if disc:
            r.random(out=raw[j])
        if gauss:
            r.standard_normal(out=g[j])
        if drop:
            r.random(out=d[j])
    if disc:
        return (np.ascontiguousarray(raw[:, 0]), np.ascontiguousarray(raw[:, 1]), g, d)
    return (_NONE3, _NONE3, g, d)


def empty_draws() -> StepDraws:
    """Draws of no source (every source off)."""
    return StepDraws(_NONE3, _NONE3, _NONE4, _NONE3)


def check_draws(draws: object, view: SensingView, who: str) -> StepDraws:
    """``draws`` as a :class:`StepDraws` of float64 arrays, or ``ValueError`` naming ``who``:
    each source's array of shape ``view.shape`` (``(…, 2)`` for the Gaussian pairs) when the
    source is on, empty when off; ``u``, ``turn`` and ``drop`` in [0, 1], everything
    finite."""
    if not (isinstance(draws, tuple) and len(draws) == 4):
        raise ValueError(f"{who} must return a StepDraws (u, turn, gauss, drop), got "
                         f"{type(draws).__name__}")
    shape = view.shape
    out = []
    for name, arr, on, want in zip(StepDraws._fields, draws, view.sources[:1] * 2
                                   + view.sources[1:], (shape, shape, shape + (2,), shape),
                                   strict=True):
        a = np.asarray(arr)
        if a.dtype.kind not in "fiu":
            raise ValueError(f"{who}: {name} must be real numbers, got dtype {a.dtype}")
        a = np.ascontiguousarray(a, dtype=np.float64)
        if not on:
            if a.size:
                raise ValueError(f"{who}: {name} must be empty (its source is off), got shape "
                                 f"{a.shape}")
            out.append(_NONE4 if name == "gauss" else _NONE3)
            continue
        if a.shape != want:
            raise ValueError(f"{who}: {name} must have shape {want}, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{who}: {name} must be finite")
        if name in ("u", "turn", "drop") and (a.min() < 0.0 or a.max() > 1.0):
            raise ValueError(f"{who}: {name} must lie in [0, 1] (the model's bound Δ holds only "
                             f"there), got [{a.min()}, {a.max()}]")
        out.append(a)
    return StepDraws(*out)
