"""The per-vehicle observation, shared by the single-agent, multi-agent and vector envs.

One row per vehicle, float32, world frame, SI units:

=========================  ==========  =========================================================
index                      unit        content
=========================  ==========  =========================================================
0-1   ``err_x, err_y``     m           tracking error z − z^d of the front point
2-3   ``ref_vx, ref_vy``   m/s         reference velocity ż^d
4-5   ``ref_ax, ref_ay``   m/s^2       reference acceleration z̈^d
6-7   ``vel_x, vel_y``     m/s         front-point velocity ż
8-9   ``cos_phi, sin_phi`` -           heading
10    ``v``                m/s         linear speed
11    ``omega``            rad/s       angular speed
12    ``k``                1/s         damping gain of the vehicle (constant)
13    ``mu_bar``           m/s^2       input bound (constant)
14    ``G``                m/s^2       tracking bound of the scenario's law (10) (constant)
15    ``kappa``            1/s^2       gain of (23) (constant)
16+4j ``nb_dx, nb_dy``     m           j-th nearest sensed estimate minus the front point, ẑ_e − z
18+4j ``nb_present``       -           1 if the j-th slot holds a sensed entity, else 0 (slot 0s)
19+4j ``nb_moving``        -           1 for a vehicle or mover, 0 for a static obstacle
=========================  ==========  =========================================================

Entries 0–15 let the analytic tracking agent act from the observation alone. Neighbours are the
K nearest entities the vehicle *senses* (within R, with its sensing errors), ordered by
estimated distance. Bounds are finite: positions by the arena (an episode ends when a front
point leaves it), speeds by the over-speed termination (twice the bounds of Lemma 2.1, plus one
control period of the largest acceleration).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from .consts import OBS, OBS_FIELDS, OBS_NEIGHBOUR_FIELDS
from .world import MOVING, SPEED_LIMIT_FACTOR, World

__all__ = ["ObservationLayout", "BASE_FIELDS", "NEIGHBOUR_FIELDS", "OBS"]

BASE_FIELDS = OBS_FIELDS
NEIGHBOUR_FIELDS = OBS_NEIGHBOUR_FIELDS
UNITS = {"err": "m", "ref_v": "m/s", "ref_a": "m/s^2", "vel": "m/s", "cos": "-", "sin": "-",
         "v": "m/s", "omega": "rad/s", "k": "1/s", "mu_bar": "m/s^2", "G": "m/s^2",
         "kappa": "1/s^2", "nb_d": "m", "nb_p": "-", "nb_m": "-"}


MAX_NEIGHBOURS = 1024
"""Largest K of the observation (K nearest sensed estimates): more than any world's entities
(:data:`unicycle_env.scenarios.base.MAX_AGENTS` + obstacles + movers stay far below it)."""


@dataclasses.dataclass(frozen=True)
class ObservationLayout:
    """Builds observations ``(B, N, D)`` of a :class:`World` and their per-vehicle bounds.
    Frozen (``dataclasses.FrozenInstanceError`` on assignment): the observation stage writes
    ``16 + 4·n_neighbours`` entries per row from what it was built with; for another K build
    another layout."""

    world: World
    n_neighbours: int = 4
    if TYPE_CHECKING:  # set by __post_init__ (see the properties and table())
        high: np.ndarray = dataclasses.field(init=False)  # (N, D) float32 upper bounds
        low: np.ndarray = dataclasses.field(init=False)   # (N, D) float32 lower bounds
        names: list[str] = dataclasses.field(init=False)  # (D,) entry names
        _stage: tuple = dataclasses.field(init=False)     # stage_consts

    def __post_init__(self) -> None:
        k = self.n_neighbours
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise TypeError(f"n_neighbours must be an int >= 0 and <= {MAX_NEIGHBOURS} "
                            f"(MAX_NEIGHBOURS), got {k!r} ({type(k).__name__})")
        if not 0 <= k <= MAX_NEIGHBOURS:
            raise ValueError(f"n_neighbours must be an int >= 0 and <= {MAX_NEIGHBOURS} "
                             f"(MAX_NEIGHBOURS), got {k!r}")
        set_ = object.__setattr__  # (frozen: the fields are set here only)
        set_(self, "n_neighbours", int(k))
        w = self.world
        p = w.params
        b = w.bounds
        pos = 2.0 * b["arena"] + 1.0 + float(np.max(w.noise_radius + w.noise_clip * w.noise_std
                                                    + w.quant))
        dv = 2.0 * p.M / (p.rho * p.m) * w.dt
        dw = 2.0 * p.l * p.M / (p.rho * p.J) * w.dt
        v_b = SPEED_LIMIT_FACTOR * p.v_max + dv
        w_b = SPEED_LIMIT_FACTOR * p.omega_max + dw
        const_b = 10.0 * np.maximum.reduce([np.asarray(p.k), np.asarray(p.mu_bar), w.G,
                                            w.kappa]) + 1.0
        N = w.N
        ones = np.ones(N)
        high = [pos * ones, pos * ones,
                (1.01 * b["ref_velocity"] + 1e-3) * ones, (1.01 * b["ref_velocity"] + 1e-3) * ones,
                (1.01 * b["ref_acceleration"] + 1e-3) * ones,
                (1.01 * b["ref_acceleration"] + 1e-3) * ones,
                v_b + p.L * w_b, v_b + p.L * w_b, ones, ones, v_b, w_b,
                const_b, const_b, const_b, const_b]
        low = [-h for h in high[:12]] + [0.0 * ones] * 4
        for _ in range(self.n_neighbours):
            high += [pos * ones, pos * ones, ones, ones]
            low += [-pos * ones, -pos * ones, 0.0 * ones, 0.0 * ones]
        set_(self, "high", np.stack(high, axis=-1).astype(np.float32))
        set_(self, "low", np.stack(low, axis=-1).astype(np.float32))
        set_(self, "names", list(BASE_FIELDS) + [f"{f}_{j}" for j in range(self.n_neighbours)
                                          for f in NEIGHBOUR_FIELDS])
        n = np.ones(N)
        consts = np.ascontiguousarray(np.stack(
            [w.k * n, w.mu_bar * n, w.G * n, w.kappa * n, p.L * n], axis=-1), dtype=np.float64)
        moving = np.ascontiguousarray(w.kind == MOVING)
        consts.flags.writeable = moving.flags.writeable = False
        set_(self, "_stage", (consts, moving, self.n_neighbours))

    def __setstate__(self, state: dict) -> None:
        """A pickled or deep-copied layout: its stage constants come back writable, and the
        compiled observation stage's signature holds the arrays' read-only flags (a writable
        copy would compile the kernel a second time), so they are made read-only again."""
        self.__dict__.update(state)
        for a in state["_stage"][:2]:
            a.flags.writeable = False

    @property
    def dim(self) -> int:
        """D, the length of one vehicle's observation (16 + 4K)."""
        return 16 + 4 * self.n_neighbours

    def build(self) -> np.ndarray:
        """``(B, N, D)`` float32 observations of the current state: the observation stage of
        the world's backend (:meth:`World.observe <unicycle_env.world.World.observe>`)."""
        return self.world.observe(self)

    @property
    def stage_consts(self) -> tuple:
        """What the observation stage reads: ``(consts (N, 5) [k, mu_bar, G, kappa, L],
        moving (E,), K)``."""
        return self._stage

    def table(self) -> list[tuple[str, str, float, float]]:
        """``(name, unit, low, high)`` of vehicle 0's entries, for docs and tests."""
        rows = []
        for i, name in enumerate(self.names):
            key = next((k for k in sorted(UNITS, key=len, reverse=True) if name.startswith(k)),
                       name)
            rows.append((name, UNITS.get(key, "-"), float(self.low[0, i]), float(self.high[0, i])))
        return rows
