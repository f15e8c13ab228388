"""The sensing noise hook: where a world's random sensing errors come from.

At every sensing update (each step, and each reset) a world needs, for every vehicle i and
entity e it measures, the random part of the error model of vehicle i's
:class:`~unicycle_env.sensing.SensingModel`: a point in the unit disc (``u`` in [0, 1] and an
angle) for the disc noise, a standard normal pair for the Gaussian noise (truncated by the
world at ``noise_clip`` standard deviations), and a uniform draw in [0, 1) that loses the
sample when below ``dropout_prob``. The delay and the quantisation are not random. A
:class:`SensingNoise` supplies those draws (:class:`~unicycle_env.world.consts.StepDraws`), one
per *slot* of the sets the search stage just found (:class:`SensingView`: which entity each
slot holds, where it is); the world turns them into estimates, so whatever a noise returns,
every estimate stays within the model's bound Δ (:meth:`~unicycle_env.sensing.SensingModel.
error_bound`): the world refuses draws outside their ranges (``ValueError``).

:class:`RandomNoise` (the default) is counter-based: each draw is a pure function of the
world's key (drawn from the env's generator at the reset), the step, the vehicle, the entity
and the channel (:func:`unicycle_env.sensing.counter_uniform_terms`), so a pair's noise does not
depend on the geometry, on which other pairs are sensed, on the search or on the backend; it
runs inside the world's compiled step. Any other noise runs its Python ``draws`` between two
compiled calls, after the search — the adversary's worst case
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

from typing import Any

import numpy as np

from ..sensing import counter_uniform_terms, normal_pair_terms
from .consts import StepDraws

__all__ = ["SensingNoise", "RandomNoise", "SensingView", "check_draws", "counter_draws",
           "empty_draws"]

_NONE3, _NONE4 = np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 2))  # a noise source that is off


class SensingView:
    """What a noise may read of one sensing update of ``n`` worlds (read-only arrays), per
    slot of the sets the search found (slots ``0 … k−1`` of a vehicle hold its k sensed
    entities in increasing index, the others −1; a draw for an empty slot is not used).

    Attributes:
        shape: ``(n, N, C)``: worlds, vehicles, slots.
        sources: ``(disc, gauss, dropout)``: which error sources are on (some vehicle has a
            positive ``noise_radius``, ``noise_std``, ``dropout_prob``); a draw is an empty
            array for a source that is off.
        noise_radius, noise_std, noise_clip, dropout: ``(N,)`` the vehicles' sensing models.
        worlds: ``(n,)`` int64 the indices of the n worlds in the World (what a noise with
            per-world settings indexes them by); world_shape: ``(B, N, E)`` the World's worlds,
            vehicles and entities.
        entities: ``(n, N, C)`` the entity of each slot (−1: empty).
        keys: ``(n,)`` uint64 the worlds' noise keys; ticks: ``(n,)`` their step counters
            (what :class:`RandomNoise` draws from).
        front_points: ``(n, N, 2)`` the front points z_i at the update [m].
        delayed_centres: ``(n, N, C, 2)`` the slots' entity centres z_e^c(t − T_i) the
            vehicles measure (before the noise; 0 in empty slots) [m].
    """

    def __init__(self, world: Any, idx: np.ndarray, p: int) -> None:
        # world: the World (not imported: unicycle_env.world.world imports this module)
        self._world, self._idx, self._p = world, idx, p
        self.worlds = np.array(idx, dtype=np.int64)
        self.worlds.flags.writeable = False
        self.world_shape = (int(world.B), int(world.N), int(world.E))
        self.entities = world._next[idx]
        self.entities.flags.writeable = False
        self.shape = self.entities.shape
        self.sources = world._sources
        self.noise_radius, self.noise_std = world.noise_radius, world.noise_std
        self.noise_clip, self.dropout = world.noise_clip, world.dropout
        self.keys, self.ticks = world.key[idx], world.tick[idx]
        self.keys.flags.writeable = self.ticks.flags.writeable = False

    @property
    def front_points(self) -> np.ndarray:
        """``(n, N, 2)`` the front points z_i at the update [m] (read-only)."""
        out = self._world.front_points()[self._idx]
        out.flags.writeable = False
        return out

    @property
    def delayed_centres(self) -> np.ndarray:
        """``(n, N, C, 2)`` the slots' entity centres z_e^c(t − T_i) the vehicles measure,
        before the noise [m] (read-only; 0 in empty slots)."""
        w, e = self._world, self.entities
        from .stages import delayed_at  # (the stages import nothing of the noise)

        rows = np.arange(len(self._idx))[:, None, None]
        out = delayed_at(w.hist[self._idx], self._p, w._lag_lo, w._lag_frac, rows,
                         np.arange(e.shape[1])[None, :, None], np.maximum(e, 0))
        out = np.where((e >= 0)[..., None], out, 0.0)
        out.flags.writeable = False
        return out


class SensingNoise:
    """Base class of the sensing noise hooks (see the module docstring). Subclasses implement
    :meth:`draws`; the world calls it after the search stage of every sensing update."""

    def draws(self, rng: np.random.Generator, view: SensingView) -> StepDraws:
        """The draws of one sensing update of ``view.shape`` from ``rng`` (the env's
        generator, or one world's generator when the world has one per world)."""
        raise NotImplementedError(f"{type(self).__name__} must implement draws(rng, view)")

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class RandomNoise(SensingNoise):
    """The sensing models' random errors, counter-based (module docstring): the built-in
    noise, drawn inside the world's sense stage. :meth:`draws` gives the same numbers as
    arrays (for a noise that modifies them)."""

    def draws(self, rng: np.random.Generator, view: SensingView) -> StepDraws:
        """The counter-based draws of ``view``'s slots for the sources that are on (``rng``
        is not read: the worlds' keys were drawn from it at the reset)."""
        disc, gauss, drop = view.sources
        e = np.maximum(view.entities, 0)
        key = view.keys[:, None, None]
        tick = np.broadcast_to(view.ticks[:, None, None], e.shape)
        i = np.arange(e.shape[1])[None, :, None]

        def draw(ch: int) -> np.ndarray:
            return np.asarray(counter_uniform_terms(key, tick, i, e, ch))

        return StepDraws(draw(0) if disc else _NONE3, draw(1) if disc else _NONE3,
                         np.stack(normal_pair_terms(draw(2), draw(3)), axis=-1) if gauss
                         else _NONE4, draw(4) if drop else _NONE3)


def counter_draws() -> StepDraws:
    """The built-in noise's draws as the stages take them: no arrays, ``counter`` set."""
    return StepDraws(_NONE3, _NONE3, _NONE4, _NONE3, True)


def empty_draws() -> StepDraws:
    """Draws of no source (every source off)."""
    return StepDraws(_NONE3, _NONE3, _NONE4, _NONE3)


def check_draws(draws: object, view: SensingView, who: str) -> StepDraws:
    """``draws`` as a :class:`StepDraws` of float64 arrays, or ``ValueError`` naming ``who``:
    each source's array of shape ``view.shape`` (``(…, 2)`` for the Gaussian pairs) when the
    source is on, empty when off; ``u``, ``turn`` and ``drop`` in [0, 1], everything
    finite."""
    if not (isinstance(draws, tuple) and (len(draws) == 4 or (
            isinstance(draws, StepDraws) and not draws.counter))):
        raise ValueError(f"{who} must return a StepDraws (u, turn, gauss, drop) of arrays, got "
                         f"{type(draws).__name__}")
    shape = view.shape
    out = []
    for name, arr, on, want in zip(StepDraws._fields[:4], draws[:4], view.sources[:1] * 2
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
    return StepDraws(out[0], out[1], out[2], out[3])
