"""A control-barrier-function QP filter for the linearised dynamics (6): :class:`CBFQPFilter`.

Registered as ``"cbf-qp"`` and ``"cbf-qp-robust"`` (``robust=True``). The barrier is the safety
barrier certificate of Wang, Ames & Egerstedt (IEEE T-RO 2017) for double integrators with
bounded acceleration, adapted to z̈_i = u_i − k_i ż_i with ‖u_i‖ <= mu_bar_i, and computed from
the vehicle's **estimates** only, like the paper's law.

Derivation. For vehicle i and a sensed entity e let Δp = z_i − ẑ_e, d = ‖Δp‖, n = Δp/d (from
the entity to the front point, as the paper measures), v_n = nᵀż_i and D the safety distance:
the design's r (``safety_distance=None``; the two filters protect the same region), inflated by
the sensing bound Δ when ``robust``.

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
:attr:`~safety.design.AvoidanceDesign.Delta_hold`: how far the two can move while the input is
held over one control period), to D.

*Barrier.* Full braking stops the approach within v_n²/(2a), so

    h = sqrt(2 a β (d − D)) + v_n − w_e            (β = 1/2 cooperative, 1 otherwise)

is >= 0 while the vehicle can still stop before D: w_e = η_e is the entity's approach speed in
the robust filter (0 in the nominal one, which takes the estimate as static). A cooperative
entity is another vehicle whose filter is on (``inputs.on``): each takes half of the distance
budget (the reciprocal split of Wang et al.); obstacles, movers and unshielded vehicles leave
the vehicle the whole constraint.

*Constraint.* With s = sqrt(2aβ(d − D)), ḋ = nᵀ(ż_i − ż_e) and ż_e = 0 (nominal),

    ḣ = aβ ḋ / s + ‖ż_⊥‖²/d + nᵀu − k v_n >= −γ h

is one half-plane ``nᵀu >= b`` with ``b = −γh − aβ v_n/s − ‖ż_⊥‖²/d + k v_n``. The robust
filter adds the worst case of the unknown ż_e (‖ż_e‖ <= η_e) to b: ``η_e (aβ/s + ‖ż_⊥‖/d)``.
Inside D (s = 0) s is floored at 1e-6 m/s, which makes the constraint push out as hard as the
disc allows. The filter solves ``min ‖u − u°‖² s.t. nᵀu >= b (every sensed entity within R),
‖u‖ <= mu_bar`` exactly (:mod:`safety.qp2`); an infeasible program is relaxed by the smallest
uniform slack and reported (diagnostics ``infeasible`` 0/1 and ``slack`` [m/s^2]).

What is not claimed: the barrier is a continuous-time argument; the sampled-data hold, the
delay (only covered by Δ in the robust variant) and infeasible steps are not covered by a
theorem here — ``unicycle certify --shield cbf-qp`` measures them.
"""

from __future__ import annotations

import numpy as np

from .base import FilterInputs, SafetyFilter, register_filter
from .qp2 import solve

__all__ = ["CBFQPFilter"]

BRAKING_FLOOR = 0.05
"""Smallest available braking, as a share of mu_bar (see the module docstring)."""


class CBFQPFilter(SafetyFilter):
    """The CBF-QP filter (module docstring).

    Args:
        gamma: class-K gain γ [1/s] of ``ḣ >= −γ h`` (> 0).
        safety_distance: D [m]; ``None`` takes the design's r per vehicle and entity.
        robust: inflate D by the sensing bound Δ and the hold error, and take the entities'
            speed bounds into the constraint (``"cbf-qp-robust"``).

    Diagnostics: ``infeasible`` (1 where the program needed a slack) and ``slack`` [m/s^2].
    """

    diagnostics = ("infeasible", "slack")

    def __init__(self, gamma: float = 1.0, safety_distance: float | None = None,
                 robust: bool = False):
        if not (isinstance(gamma, (int, float)) and np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a finite number > 0 [1/s], got {gamma!r}")
        if safety_distance is not None and not (
                isinstance(safety_distance, (int, float)) and np.isfinite(safety_distance)
                and safety_distance > 0):
            raise ValueError(f"safety_distance must be None or a finite number > 0 [m], got "
                             f"{safety_distance!r}")
        self.gamma, self.safety_distance, self.robust = float(gamma), safety_distance, bool(robust)

    def __repr__(self) -> str:
        return (f"CBFQPFilter(gamma={self.gamma}, safety_distance={self.safety_distance}, "
                f"robust={self.robust})")

    def constraints(self, inputs: FilterInputs):
        """``(a, b, mask)``: the half-planes ``aᵀu >= b`` ``(B, N, E, 2)``, ``(B, N, E)`` and
        where they apply (the entity sensed, within R, the vehicle's filter on)."""
        rel = inputs.offsets                                           # (B, N, E, 2)
        d = np.hypot(rel[..., 0], rel[..., 1])
        mask = inputs.sensed & inputs.on[..., None] & (d < inputs.R)
        safe = np.where(d > 0, d, 1.0)
        n = np.where((d > 0)[..., None], rel / safe[..., None], np.array([1.0, 0.0]))
        zd = np.asarray(inputs.z_dot)[:, :, None, :]                   # (B, N, 1, 2)
        vn = (n * zd).sum(axis=-1)
        perp2 = np.maximum((zd * zd).sum(axis=-1) - vn * vn, 0.0)
        mu = np.asarray(inputs.mu_bar)[None, :, None]
        k = np.asarray(inputs.k)[None, :, None]
        D = inputs.r if self.safety_distance is None else np.full(inputs.r.shape,
                                                                  self.safety_distance)
        eta = np.asarray(inputs.speed_bounds)[None, None, :]
        N = inputs.on.shape[1]
        E = d.shape[-1]
        vehicle = np.arange(E) < N
        coop = np.zeros(d.shape, bool)
        coop[..., vehicle] = inputs.on[:, None, :N] & np.asarray(inputs.cooperative)[vehicle]
        moving = np.asarray(inputs.kinds)[None, None, :] == 1
        w = np.where(self.robust & moving, eta, 0.0)                   # approach speed
        if self.robust:  # the sensing bound and the hold error (module docstring)
            D = D + inputs.Delta + inputs.Delta_hold
        a_brake = np.where(moving & ~coop & self.robust, mu - k * eta, mu)
        a_brake = np.maximum(a_brake, BRAKING_FLOOR * mu)
        beta = np.where(coop, 0.5, 1.0)
        budget = 2.0 * a_brake * beta * (d - D)
        s = np.sqrt(np.maximum(budget, 0.0))
        h = np.where(budget > 0, s, -np.sqrt(np.maximum(-budget, 0.0))) + vn - w
        s = np.maximum(s, 1e-6)
        b = (-self.gamma * h - a_brake * beta * vn / s - perp2 / safe + k * vn)
        if self.robust:
            b = b + w * (a_brake * beta / s + np.sqrt(perp2) / safe)
        return n, b, mask

    def filter(self, inputs: FilterInputs):
        a, b, mask = self.constraints(inputs)
        u0 = np.asarray(inputs.u_nominal)
        u, slack = solve(u0, a, b, np.asarray(inputs.mu_bar)[None, :], mask)
        act = mask.any(axis=-1)
        u = np.where(act[..., None], u, u0)
        slack = np.where(act, slack, 0.0)
        return u, {"active": act, "infeasible": (slack > 0).astype(float), "slack": slack}


register_filter("cbf-qp", CBFQPFilter)
register_filter("cbf-qp-robust", lambda: CBFQPFilter(robust=True))
