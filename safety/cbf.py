"""A control-barrier-function QP filter for the linearised dynamics (6): :class:`CBFQPFilter`.

Registered as ``"cbf-qp"`` and ``"cbf-qp-robust"`` (``robust=True``). The barrier is the safety
barrier certificate of Wang, Ames & Egerstedt (IEEE T-RO 2017) for double integrators with
bounded acceleration, adapted to z̈_i = u_i − k_i ż_i with ‖u_i‖ <= mu_bar_i, and computed from
the vehicle's **estimates** only, like the paper's law.

Derivation. For vehicle i and a sensed entity e let Δp = z_i − ẑ_e, d = ‖Δp‖, n = Δp/d (from
the entity to the front point, as the paper measures), v_n = nᵀż_i and D the safety distance:
the design's r (``safety_distance=None``; the two filters protect the same region), raised to
the body clearance ``L_i + (d_i + d_e)/2`` where r is smaller (:func:`clearance`: the paper's
law keeps a wide margin beyond r, a minimally invasive filter holds the front point at D, and a
vehicle reversing towards an obstacle brings its body L_i closer than its front point — the
adversary found a contact with D = r in Example 1, whose r = 0.443 m is 1 cm short of it),
inflated by the sensing bound Δ when ``robust``.

*Available braking.* Braking means raising v_n (moving away). With u = mu_bar n,
``d(v_n)/dt = nᵀz̈_i + ṅᵀż_i = mu_bar − k v_n + ‖ż_⊥‖²/d`` where ż_⊥ = (I − nnᵀ)ż_i, so while
the vehicle approaches (v_n <= 0) it decelerates by at least ``a = mu_bar``: the damping −kż and
the turning term only help. Against an entity that itself approaches at up to η_e (a mover,
or a vehicle that does not cooperate), the vehicle must also reach the outward speed η_e, over
which ``−k v_n >= −k η_e``: then ``a = mu_bar − k η_e``, positive exactly when the vehicle can
outrun the entity (η_e < mu_bar/k, the speed condition of Theorem 4.1); it is floored at
5 % of mu_bar (no guarantee below, as for the paper's law).

*Sampled data.* The robust filter also adds the hold error of the paper's design,
``Δ_hold = (η_z + η_j^c)·dt`` (``inputs.Delta_hold``, the design's
:attr:`~unicycle_env.safety.design.AvoidanceDesign.Delta_hold`: how far the two can move while the
input is held over one control period), to D.

*Barrier.* Full braking stops the approach within v_n²/(2a), so

    h = sqrt(2 a β (d − D)) + v_n − w_e            (β = 1/2 cooperative, 1 otherwise)

is >= 0 while the vehicle can still stop before D: w_e = η_e is the entity's approach speed in
the robust filter (0 in the nominal one, which takes the estimate as static). A cooperative
entity is another vehicle that runs a filter (``inputs.shielding``): each takes half of the distance
budget (the reciprocal split of Wang et al.); obstacles, movers and unshielded vehicles leave
the vehicle the whole constraint.

*Boundary layer.* The square root has an unbounded slope at d = D: near the boundary the
constraint is dominated by ``aβ ḋ / s`` and, once an estimate jumps inside D (noise, a late
detection), it flips between "no constraint" (moving away) and "infeasible" (approaching)
from one step to the next, while the tracking input drives the vehicle in (measured: the
first ``unicycle certify`` of this filter, 8 of 400 episodes). So the square root is replaced
below ``d = D + 2ε`` by its tangent line, and shifted by ε:

    ψ(d) = sqrt(2aβ(d − D − ε))                  for d >= D + 2ε
    ψ(d) = s_ε + (aβ/s_ε)(d − D − 2ε)            below (s_ε = sqrt(2aβε))
    h = ψ(d) + v_n − w_e

ψ is C¹ with slope ``ψ' = aβ / max(ψ, s_ε)`` bounded by aβ/s_ε, and defined for every d (the
constraint keeps pushing out, boundedly, inside D). The zero level of h at v_n = w_e is d = D,
and crossing d = D inward needs ḋ < 0, hence h < 0 there: {h >= 0} still keeps d >= D
(ε = ``boundary_layer``, 1 cm by default).

*Constraint.* With ḋ = nᵀ(ż_i − ż_e) and ż_e = 0 (nominal),

    ḣ = ψ'(d) ḋ + ‖ż_⊥‖²/d + nᵀu − k v_n >= −γ h

is one half-plane ``nᵀu >= b`` with ``b = −γh − ψ' v_n − ‖ż_⊥‖²/d + k v_n``. The robust
filter adds the worst case of the unknown ż_e (‖ż_e‖ <= η_e) to b: ``η_e (ψ' + ‖ż_⊥‖/d)``.
:func:`barrier_terms` is the one copy of h and b (the numpy filter and the compiled step call
it). The filter solves ``min ‖u − u°‖² s.t. nᵀu >= b (every sensed entity within R),
‖u‖ <= mu_bar`` exactly (:mod:`unicycle_env.safety.qp2`); an infeasible program is relaxed by the
smallest uniform slack and reported (diagnostics ``infeasible`` 0/1 and ``slack`` [m/s^2]). The
filter is *active* (``info["shield_active"]``, the intervention rate) where the program
changed u°: a constraint that applies but does not bind leaves u° as it is.

What is not claimed: the barrier is a continuous-time argument; the sampled-data hold, the
delay (only covered by Δ in the robust variant) and infeasible steps are not covered by a
theorem here — ``unicycle certify --shield cbf-qp`` measures them.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike

from .base import CompiledFilter, FilterInputs, SafetyFilter, inherits, register_filter
from .qp2 import solve

__all__ = ["CBFQPFilter", "barrier_terms", "braking_terms", "clearance", "distance_terms",
           "BOUNDARY_LAYER"]

BRAKING_FLOOR = 0.05
"""Smallest available braking, as a share of mu_bar (see the module docstring)."""

BOUNDARY_LAYER = 0.01
"""ε [m]: the default width of the barrier's linear tail (module docstring)."""

_TINY = 1e-6


def clearance(L: ArrayLike, own_radii: ArrayLike, radii: ArrayLike) -> np.ndarray:
    """The front-point distance ``L_i + (d_i + d_e)/2`` [m] that keeps the bodies of vehicle i
    and entity e apart whatever the heading: ‖c_i − c_e‖ >= ‖z_i − c_e‖ − L_i, so a front
    point that stays beyond it keeps the centroids ``(d_i + d_e)/2`` apart even when the
    vehicle reverses into the entity. ``L``, ``own_radii`` ``(N,)`` [m] (the vehicles' offsets
    and body radii), ``radii`` the entities' body radii [m]: ``(E,)`` (gives ``(N, E)``) or per
    vehicle ``(..., N, C)`` (slots)."""
    L = np.asarray(L, float)
    own = np.asarray(own_radii, float)
    radii = np.asarray(radii, float)
    return (L[:, None] + own[:, None]) + radii


def distance_terms(r: float | np.ndarray, Delta: float | np.ndarray,
                   Delta_hold: float | np.ndarray, clear: float | np.ndarray,
                   safety_distance: float, robust: float) -> float | np.ndarray:
    """The safety distance D [m] of :meth:`CBFQPFilter.distances`, elementwise: the design's r
    raised to the clearance ``clear`` where r is smaller (``safety_distance`` when it is > 0,
    given as −1 when None), plus Δ and the hold error when ``robust`` (1.0, else 0.0)."""
    given = 1.0 * (safety_distance > 0)
    D = given * safety_distance + (1.0 - given) * np.maximum(r, clear)
    return D + robust * Delta + robust * Delta_hold


def braking_terms(mu_bar: float | np.ndarray, k: float | np.ndarray, eta: float | np.ndarray,
                  moving: float | np.ndarray | bool, cooperative: float | np.ndarray | bool,
                  robust: float | np.ndarray | bool,
                  ) -> tuple[float | np.ndarray, float | np.ndarray, float | np.ndarray]:
    """``(a, β, w)`` of the barrier for one vehicle and entity, elementwise (module docstring):
    the available braking a [m/s^2] (floored at :data:`BRAKING_FLOOR`·mu_bar), the share β of
    the distance budget (1/2 against a cooperative vehicle) and the entity's approach speed w
    [m/s] (its bound η_e in the robust filter, else 0). ``moving``, ``cooperative`` and
    ``robust`` are 0/1 (floats or bools). Branch-free, so numpy and numba run the same code."""
    fast = 1.0 * moving * (1.0 - cooperative) * robust
    a = np.maximum(fast * (mu_bar - k * eta) + (1.0 - fast) * mu_bar, BRAKING_FLOOR * mu_bar)
    beta = 1.0 - 0.5 * cooperative
    w = 1.0 * robust * moving * eta
    return a, beta, w


def barrier_terms(dx: float | np.ndarray, dy: float | np.ndarray, vx: float | np.ndarray,
                  vy: float | np.ndarray, D: float | np.ndarray, eps: float | np.ndarray,
                  a: float | np.ndarray, beta: float | np.ndarray, w: float | np.ndarray,
                  k: float | np.ndarray, gamma: float | np.ndarray,
                  ) -> tuple[float | np.ndarray, float | np.ndarray,
                             float | np.ndarray, float | np.ndarray]:
    """The barrier h and its half-plane ``nᵀu >= b`` for one vehicle and entity, elementwise:
    ``(n_x, n_y, b, h)``.

    Args:
        dx, dy: ``z_i − ẑ_e`` [m]; vx, vy: ż_i [m/s]; D: safety distance [m]; eps: the
            boundary layer ε [m]; a, beta, w: :func:`braking_terms`; k: damping [1/s];
            gamma: class-K gain [1/s].

    The one copy of h and of the constraint (module docstring: ψ with its linear tail, the
    worst case of the entity's velocity when ``w > 0``). ``n = [1, 0]`` at ``d = 0``.
    """
    d = np.hypot(dx, dy)
    pos = 1.0 * (d > 0.0)
    safe = np.maximum(d, _TINY)
    nx = pos * (dx / safe) + (1.0 - pos)
    ny = pos * (dy / safe)
    vn = nx * vx + ny * vy
    perp2 = np.maximum(vx * vx + vy * vy - vn * vn, 0.0)
    ab = a * beta
    s_eps = np.sqrt(2.0 * ab * eps)
    far = 1.0 * (d >= D + 2.0 * eps)
    root = np.sqrt(np.maximum(2.0 * ab * (d - D - eps), 0.0))
    psi = far * root + (1.0 - far) * (s_eps + (ab / s_eps) * (d - D - 2.0 * eps))
    slope = ab / np.maximum(psi, s_eps)
    h = psi + vn - w
    b = (-gamma * h - slope * vn - perp2 / safe + k * vn
         + w * (slope + np.sqrt(perp2) / safe))
    return nx, ny, b, h


class CBFQPFilter(SafetyFilter):
    """The CBF-QP filter (module docstring).

    Args:
        gamma: class-K gain γ [1/s] of ``ḣ >= −γ h`` (> 0).
        safety_distance: D [m]; ``None`` takes the design's r per vehicle and entity, raised to
            the body clearance where r is smaller.
        robust: inflate D by the sensing bound Δ and the hold error, and take the entities'
            speed bounds into the constraint (``"cbf-qp-robust"``).
        boundary_layer: ε [m] of the barrier's linear tail (> 0; module docstring).

    Diagnostics: ``infeasible`` (1 where the program needed a slack) and ``slack`` [m/s^2].
    The options are fixed at construction (assigning one raises ``AttributeError``: a world
    reads them when the filter is set).
    """

    diagnostics = ("infeasible", "slack")
    _OPTIONS = ("gamma", "safety_distance", "robust", "boundary_layer")
    gamma: float
    safety_distance: float | None
    robust: bool
    boundary_layer: float

    def __init__(self, gamma: float = 1.0, safety_distance: float | None = None,
                 robust: bool = False, boundary_layer: float = BOUNDARY_LAYER) -> None:
        set_ = object.__setattr__
        set_(self, "gamma", gamma)
        set_(self, "safety_distance", safety_distance)
        set_(self, "robust", robust)
        set_(self, "boundary_layer", boundary_layer)
        self.check_options()
        set_(self, "gamma", float(gamma))
        set_(self, "robust", bool(robust))
        set_(self, "boundary_layer", float(boundary_layer))
        if type(self) is CBFQPFilter and self.robust:
            self.name = "cbf-qp-robust"  # as its registration names it

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self._OPTIONS:
            raise AttributeError(f"CBFQPFilter.{name} is fixed at construction (a world reads "
                                 f"the options when the filter is set): make a new "
                                 f"CBFQPFilter({name}=...)")
        super().__setattr__(name, value)

    def compiled(self) -> CompiledFilter | None:
        """The compiled CBF-QP with these options, unless ``filter``, ``constraints``,
        ``distances`` or ``diagnostics`` were changed."""
        if inherits(self, _ORIGINALS) and self.diagnostics == ("infeasible", "slack"):
            return CompiledFilter("cbf-qp", self.gamma, self.boundary_layer, self.robust)
        return None

    def check_options(self) -> None:
        """``ValueError`` naming the option when one is out of its range (at construction)."""
        def number(x: object) -> bool:
            return (isinstance(x, (int, float, np.integer, np.floating))
                    and not isinstance(x, (bool, np.bool_)) and bool(np.isfinite(x)))

        if not (number(self.gamma) and self.gamma > 0):
            raise ValueError(f"gamma must be a finite number > 0 [1/s], got {self.gamma!r}")
        if self.safety_distance is not None and not (number(self.safety_distance)
                                                     and self.safety_distance > 0):
            raise ValueError(f"safety_distance must be None or a finite number > 0 [m], got "
                             f"{self.safety_distance!r}")
        if not isinstance(self.robust, (bool, np.bool_)):
            raise ValueError(f"robust must be True or False, got {self.robust!r}")
        if not (number(self.boundary_layer) and self.boundary_layer > 0):
            raise ValueError(f"boundary_layer must be a finite number > 0 [m], got "
                             f"{self.boundary_layer!r}")

    def __repr__(self) -> str:
        return (f"CBFQPFilter(gamma={self.gamma}, safety_distance={self.safety_distance}, "
                f"robust={self.robust}, boundary_layer={self.boundary_layer})")

    def distances(self, r: ArrayLike, Delta: ArrayLike, Delta_hold: ArrayLike,
                  clearance: ArrayLike) -> np.ndarray:
        """D [m] per vehicle and entity (or slot) from the design tables r, Δ and the hold
        error (:class:`~unicycle_env.safety.base.FilterInputs`) and the body clearance
        ``L_i + (d_i + d_e)/2`` (:func:`clearance`): r, raised to the clearance where it is
        smaller (or ``safety_distance``), plus Δ and the hold error when robust
        (:func:`distance_terms`)."""
        sd = -1.0 if self.safety_distance is None else float(self.safety_distance)
        return np.asarray(distance_terms(np.asarray(r, float), np.asarray(Delta, float),
                                         np.asarray(Delta_hold, float),
                                         np.asarray(clearance, float), sd,
                                         1.0 if self.robust else 0.0), dtype=float)

    def constraints(self, inputs: FilterInputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, b, mask)``: the half-planes ``aᵀu >= b`` ``(B, N, C, 2)``, ``(B, N, C)`` per
        neighbour slot and where they apply (the slot sensed, within R, the vehicle's filter
        on)."""
        rel = inputs.offsets                                           # (B, N, C, 2)
        d = np.hypot(rel[..., 0], rel[..., 1])
        mask = inputs.sensed & inputs.on[..., None] & (d < inputs.R)
        zd = np.asarray(inputs.z_dot)[:, :, None, :]                   # (B, N, 1, 2)
        mu = np.asarray(inputs.mu_bar)[None, :, None]
        k = np.asarray(inputs.k)[None, :, None]
        eta = np.asarray(inputs.speed_bounds)
        ent = np.asarray(inputs.entities)
        N = inputs.on.shape[1]
        vehicle = (ent >= 0) & (ent < N)
        shielding = np.asarray(inputs.shielding)
        other_on = shielding[np.arange(shielding.shape[0])[:, None, None],
                             np.where(vehicle, ent, 0)]                # (B, N, C)
        coop = vehicle & other_on & np.asarray(inputs.cooperative)
        moving = np.asarray(inputs.kinds) == 1
        a, beta, w = braking_terms(mu, k, eta, moving, coop, self.robust)
        nx, ny, b, _ = barrier_terms(rel[..., 0], rel[..., 1], zd[..., 0], zd[..., 1],
                                     self.distances(inputs.r, inputs.Delta, inputs.Delta_hold,
                                                    clearance(inputs.L, inputs.body_radius,
                                                              inputs.radii)),
                                     self.boundary_layer, a, beta, w,
                                     k, self.gamma)
        return np.stack([nx, ny], axis=-1), cast(np.ndarray, b), mask  # (b: an array here)

    def filter(self, inputs: FilterInputs) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The QP's solution where a constraint applies and changed u°, u° elsewhere."""
        a, b, mask = self.constraints(inputs)
        u0 = np.asarray(inputs.u_nominal)
        u, slack = solve(u0, a, b, np.asarray(inputs.mu_bar)[None, :], mask)
        applies = mask.any(axis=-1)
        slack = np.where(applies, slack, 0.0)
        # Active where the program changed u° (a constraint binding, or a slack): with every
        # constraint slack the QP returns u° itself and the filter has not intervened.
        act = applies & ((slack > 0) | (u != u0).any(axis=-1))
        u = np.where(act[..., None], u, u0)
        return u, {"active": act, "infeasible": (slack > 0).astype(float), "slack": slack}


_ORIGINALS = {n: CBFQPFilter.__dict__[n] for n in ("filter", "constraints", "distances")}
"""What the compiled stage stands for (a subclass's or a patch's own runs its Python)."""

register_filter("cbf-qp", CBFQPFilter)
register_filter("cbf-qp-robust", lambda: CBFQPFilter(robust=True))
