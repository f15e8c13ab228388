"""The two-variable quadratic program of a CBF-QP filter, solved exactly and batched.

Problem, for each batch element (leading axes ``...``)::

    minimise ‖u − u°‖²   subject to   a_kᵀ u >= b_k  (k = 0 … K−1 where ``mask``),  ‖u‖ <= ρ

with u, u°, a_k in R² [m/s^2 for the filter], ρ > 0. Every constraint set of this form is
convex, so its projection is the unique minimiser.

Exact solution. The minimiser lies on a face of the feasible set C: the interior (then it is
u° itself), an edge (one line or the circle active) or a vertex (two active: two lines, or a line
and the circle). By the KKT conditions it is then the projection of u° onto that face's affine or
circular hull. :func:`project` therefore enumerates every candidate — u°, its projection onto
each line and onto the circle, every line–line and line–circle intersection — keeps the feasible
ones (to a tolerance relative to the data) and returns the nearest: exact up to rounding, with
no iteration and no tuning. K is the number of sensed entities (a handful), so the O(K²)
candidates are cheap.

Infeasible programs. When no u satisfies every constraint inside the disc, every constraint is
relaxed by the same smallest slack ``s* = min_{‖u‖<=ρ} max_k (b_k − a_kᵀu)`` (> 0 exactly when
the program is infeasible), found the same way — the minimiser of a convex piecewise-affine
function over a disc lies where three of its pieces meet, where two meet on the circle, where
one is largest on the circle, or anywhere if a piece is constant — and then the relaxed program
is solved. :func:`solve` returns the slack so that the filter can count infeasible steps.

A constraint with ``a_k = 0`` reads ``0 >= b_k``: satisfied or not whatever u is (then only the
slack can meet it).
"""

from __future__ import annotations

import numpy as np

__all__ = ["project", "min_slack", "solve", "TOL"]

TOL = 1e-9
"""Feasibility tolerance of the candidates, relative to the data's scale (max of ρ, |b|, ‖u°‖)."""

_BIG = np.inf


def _unit(a, b):
    """Rows scaled to unit ‖a‖ (zero rows kept zero): ``(a', b')``."""
    n = np.hypot(a[..., 0], a[..., 1])
    n = np.where(n > 0, n, 1.0)
    return a / n[..., None], b / n


def _feasible(u, a, b, mask, rho, tol):
    """``(..., C)`` whether candidates ``u`` ``(..., C, 2)`` satisfy every constraint."""
    lhs = np.einsum("...ci,...ki->...ck", u, a)                      # (..., C, K)
    ok_lin = np.all(~mask[..., None, :] | (lhs >= b[..., None, :] - tol[..., None, None]),
                    axis=-1)
    ok_disc = np.hypot(u[..., 0], u[..., 1]) <= rho[..., None] * (1 + 1e-12) + tol[..., None]
    return ok_lin & ok_disc & np.isfinite(u).all(axis=-1)


def _line_circle(a, b, rho, tol=0.0):
    """The two intersections of the lines ``aᵀu = b`` (unit a) with the circle ``‖u‖ = ρ``:
    ``(..., K, 2, 2)``, NaN where they do not meet (a line within ``tol`` of tangent touches
    at its foot)."""
    c = a * b[..., None]                                             # the foot of the line
    h2 = rho[..., None] ** 2 - b * b
    tol = np.asarray(tol, float)
    h2 = np.where((h2 < 0) & (h2 >= -2.0 * rho[..., None] * tol[..., None]), 0.0, h2)
    h = np.sqrt(np.where(h2 >= 0, h2, np.nan))
    t = np.stack([-a[..., 1], a[..., 0]], axis=-1)                   # along the line
    return np.stack([c + h[..., None] * t, c - h[..., None] * t], axis=-2)


def _line_line(a, b):
    """Intersections of every pair of lines ``(..., K, K, 2)`` (NaN where parallel)."""
    a1, a2 = a[..., :, None, :], a[..., None, :, :]
    det = a1[..., 0] * a2[..., 1] - a1[..., 1] * a2[..., 0]
    b1, b2 = b[..., :, None], b[..., None, :]
    ok = np.abs(det) > 1e-12
    d = np.where(ok, det, 1.0)
    x = (b1 * a2[..., 1] - b2 * a1[..., 1]) / d
    y = (a1[..., 0] * b2 - a2[..., 0] * b1) / d
    return np.where(ok[..., None], np.stack([x, y], axis=-1), np.nan)


def _scale(u0, b, rho, mask):
    return np.maximum.reduce([rho, np.abs(np.where(mask, b, 0.0)).max(axis=-1, initial=0.0),
                              np.hypot(u0[..., 0], u0[..., 1])])


def project(u0, a, b, rho, mask=None):
    """The exact solution of the program (module docstring), ``(..., 2)``, and a flag ``(...)``
    that is False where the program is infeasible (the solution is then NaN).

    Args:
        u0: ``(..., 2)`` the nominal input u°.
        a: ``(..., K, 2)`` constraint normals; b: ``(..., K)`` bounds.
        rho: ``(...)`` or scalar, the disc radius (> 0).
        mask: ``(..., K)`` True where the constraint applies (default all).
    """
    u0 = np.asarray(u0, float)
    a, b = _unit(np.asarray(a, float), np.asarray(b, float))
    mask = np.ones(b.shape, bool) if mask is None else np.asarray(mask, bool)
    rho = np.broadcast_to(np.asarray(rho, float), u0.shape[:-1])
    tol = TOL * _scale(u0, b, rho, mask)
    K = b.shape[-1]
    # Constraints that do not apply become 0ᵀu >= -inf: never active.
    b = np.where(mask, b, -_BIG)
    a = np.where(mask[..., None], a, 0.0)
    lead = u0.shape[:-1]
    cands = [u0[..., None, :]]
    n0 = np.hypot(u0[..., 0], u0[..., 1])
    radial = np.where(n0[..., None] > 0, (u0 / np.where(n0 > 0, n0, 1.0)[..., None])
                      * rho[..., None], np.stack([rho, np.zeros_like(rho)], axis=-1))
    cands.append(radial[..., None, :])
    if K:
        viol = b - np.einsum("...ki,...i->...k", a, u0)
        onto = u0[..., None, :] + np.where(np.isfinite(viol), viol, 0.0)[..., None] * a
        cands.append(np.where(mask[..., None], onto, np.nan))
        bb = np.where(mask, b, 0.0)
        lc = _line_circle(a, bb, rho, tol).reshape(lead + (2 * K, 2))
        cands.append(np.where(np.repeat(mask, 2, axis=-1)[..., None], lc, np.nan))
        ll = _line_line(a, bb)
        both = mask[..., :, None] & mask[..., None, :]
        cands.append(np.where(both[..., None], ll, np.nan).reshape(lead + (K * K, 2)))
    c = np.concatenate(cands, axis=-2)                                # (..., C, 2)
    ok = _feasible(c, a, np.where(mask, b, -_BIG), mask, rho, tol)
    d = np.where(ok, ((c - u0[..., None, :]) ** 2).sum(axis=-1), np.inf)
    j = np.argmin(d, axis=-1)
    best = np.take_along_axis(c, j[..., None, None], axis=-2)[..., 0, :]
    feasible = np.isfinite(np.take_along_axis(d, j[..., None], axis=-1)[..., 0])
    # A candidate accepted within the tolerance outside the disc is put on its rim.
    nb = np.hypot(best[..., 0], best[..., 1])
    best = np.where((nb > rho)[..., None], best / np.where(nb > rho, nb, 1.0)[..., None]
                    * rho[..., None], best)
    return np.where(feasible[..., None], best, np.nan), feasible


def min_slack(a, b, rho, mask=None):
    """``s* = min_{‖u‖<=ρ} max_k (b_k − a_kᵀu)`` over the applying constraints (``-inf`` when
    none applies), exactly, ``(...)``; with the normals scaled to unit length, so the slack is
    a distance [m/s^2 for the filter]."""
    a, b = _unit(np.asarray(a, float), np.asarray(b, float))
    mask = np.ones(b.shape, bool) if mask is None else np.asarray(mask, bool)
    rho = np.broadcast_to(np.asarray(rho, float), b.shape[:-1])
    K = b.shape[-1]
    lead = b.shape[:-1]
    if K == 0:
        return np.full(lead, -np.inf)
    bm = np.where(mask, b, -_BIG)

    def f(u):  # (..., C, 2) -> (..., C)
        return np.max(bm[..., None, :] - np.einsum("...ci,...ki->...ck", u, a), axis=-1)

    cands = [np.zeros(lead + (1, 2)), rho[..., None, None] * a]       # 0; each piece's best
    # Two pieces equal on the circle: (a_k − a_l)ᵀu = b_k − b_l with ‖u‖ = ρ.
    da = a[..., :, None, :] - a[..., None, :, :]
    db = b[..., :, None] - b[..., None, :]
    dn = np.hypot(da[..., 0], da[..., 1])
    okd = dn > 1e-12
    ua, ub = da / np.where(okd, dn, 1.0)[..., None], db / np.where(okd, dn, 1.0)
    lc = _line_circle(ua.reshape(lead + (K * K, 2)), ub.reshape(lead + (K * K,)), rho)
    lc = np.where(np.repeat(okd.reshape(lead + (K * K,)), 2, axis=-1)[..., None],
                  lc.reshape(lead + (2 * K * K, 2)), np.nan)
    cands.append(lc)
    # Three pieces equal inside: b_k − a_kᵀu = t for three k (a 3×3 system in u and t).
    if K >= 3:
        tri = np.array([(p, q, r) for p in range(K) for q in range(p + 1, K)
                        for r in range(q + 1, K)]).T
        ones = np.ones(lead + (tri.shape[1], 1))
        M = np.stack([np.concatenate([a[..., idx, :], ones], axis=-1) for idx in tri],
                     axis=-2)                                          # (..., T, 3, 3)
        rhs = np.stack([b[..., idx] for idx in tri], axis=-1)         # aᵀu + t = b
        okm = np.abs(np.linalg.det(M)) > 1e-12
        sol = np.linalg.solve(np.where(okm[..., None, None], M, np.eye(3)), rhs[..., None])
        use = okm & mask[..., tri[0]] & mask[..., tri[1]] & mask[..., tri[2]]
        cands.append(np.where(use[..., None], sol[..., :2, 0], np.nan))
    c = np.concatenate(cands, axis=-2)
    inside = np.hypot(c[..., 0], c[..., 1]) <= rho[..., None] * (1 + 1e-12)
    val = np.where(inside & np.isfinite(c).all(axis=-1), f(np.nan_to_num(c)), np.inf)
    out = val.min(axis=-1)
    return np.where(mask.any(axis=-1), out, -np.inf)


def solve(u0, a, b, rho, mask=None):
    """The program with the smallest uniform relaxation that makes it feasible (module
    docstring): ``(u, slack)``, ``u`` ``(..., 2)`` within the disc and ``slack`` ``(...)`` >= 0
    (0 where the program was feasible; with unit-normalised constraints)."""
    u0 = np.asarray(u0, float)
    a_u, b_u = _unit(np.asarray(a, float), np.asarray(b, float))
    mask = np.ones(b_u.shape, bool) if mask is None else np.asarray(mask, bool)
    u, ok = project(u0, a_u, b_u, rho, mask)
    if ok.all():
        return u, np.zeros(u0.shape[:-1])
    s = np.maximum(min_slack(a_u, b_u, rho, mask), 0.0)
    relaxed, _ = project(u0, a_u, b_u - s[..., None], rho, mask)  # within TOL of the set
    u = np.where(ok[..., None], u, relaxed)
    return u, np.where(ok, 0.0, s)
