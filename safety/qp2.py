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
from numpy.typing import ArrayLike

from .avoidance import disc_scale

__all__ = ["project", "min_slack", "solve", "TOL", "line_circle_terms", "line_line_terms",
           "three_pieces_terms"]

TOL = 1e-9
"""Feasibility tolerance of the candidates, relative to the data's scale (max of ρ, |b|, ‖u°‖)."""

_BIG = np.inf


def _unit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows scaled to unit ‖a‖ (zero rows kept zero): ``(a', b')``."""
    n = np.sqrt(a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1])
    n = np.where(n > 0, n, 1.0)
    return a / n[..., None], b / n


def _feasible(u, a, b, mask, rho, tol):
    """``(..., C)`` whether candidates ``u`` ``(..., C, 2)`` satisfy every constraint."""
    lhs = np.einsum("...ci,...ki->...ck", u, a)                      # (..., C, K)
    ok_lin = np.all(~mask[..., None, :] | (lhs >= b[..., None, :] - tol[..., None, None]),
                    axis=-1)
    lim = rho[..., None] * (1 + 1e-12) + tol[..., None]
    ok_disc = u[..., 0] * u[..., 0] + u[..., 1] * u[..., 1] <= lim * lim
    return ok_lin & ok_disc & np.isfinite(u).all(axis=-1)


def line_circle_terms(ax: float | np.ndarray, ay: float | np.ndarray, b: float | np.ndarray,
                      rho: float | np.ndarray, tol: float | np.ndarray,
                      ) -> tuple[float | np.ndarray, float | np.ndarray, float | np.ndarray,
                                 float | np.ndarray, float | np.ndarray]:
    """The intersections of the line ``aᵀu = b`` (unit a) with the circle ``‖u‖ = ρ``,
    elementwise: ``(x1, y1, x2, y2, ok)``, ``ok`` 1.0 where they meet (a line within ``tol``
    of tangent touches at its foot), else 0.0 (the points are then meaningless). The one copy
    of this candidate: the batched :func:`project` and the compiled solver call it."""
    h2 = rho * rho - b * b
    ok = 1.0 * (h2 >= -2.0 * rho * tol)
    h = np.sqrt(np.maximum(h2, 0.0))
    cx, cy = ax * b, ay * b                                          # the foot of the line
    return cx - h * ay, cy + h * ax, cx + h * ay, cy - h * ax, ok


def line_line_terms(a1x: float | np.ndarray, a1y: float | np.ndarray, b1: float | np.ndarray,
                    a2x: float | np.ndarray, a2y: float | np.ndarray, b2: float | np.ndarray,
                    ) -> tuple[float | np.ndarray, float | np.ndarray, float | np.ndarray]:
    """The intersection of the lines ``a1ᵀu = b1`` and ``a2ᵀu = b2``, elementwise:
    ``(x, y, ok)``, ``ok`` 0.0 where they are parallel (``|det| <= 1e-12``)."""
    det = a1x * a2y - a1y * a2x
    ok = 1.0 * (np.abs(det) > 1e-12)
    d = ok * det + (1.0 - ok)
    return (b1 * a2y - b2 * a1y) / d, (a1x * b2 - a2x * b1) / d, ok


def three_pieces_terms(a1x: float | np.ndarray, a1y: float | np.ndarray, b1: float | np.ndarray,
                       a2x: float | np.ndarray, a2y: float | np.ndarray, b2: float | np.ndarray,
                       a3x: float | np.ndarray, a3y: float | np.ndarray, b3: float | np.ndarray,
                       ) -> tuple[float | np.ndarray, float | np.ndarray, float | np.ndarray]:
    """The point where three affine pieces ``b_k − a_kᵀu`` are equal, elementwise (Cramer's
    rule on ``a_kᵀu + t = b_k``): ``(x, y, ok)``, ``ok`` 0.0 where the system is singular
    (``|det| <= 1e-12``)."""
    det = (a1x * (a2y - a3y) - a1y * (a2x - a3x) + (a2x * a3y - a3x * a2y))
    ok = 1.0 * (np.abs(det) > 1e-12)
    d = ok * det + (1.0 - ok)
    x = (b1 * (a2y - a3y) - a1y * (b2 - b3) + (b2 * a3y - b3 * a2y)) / d
    y = (a1x * (b2 - b3) - b1 * (a2x - a3x) + (a2x * b3 - a3x * b2)) / d
    return x, y, ok


def _line_circle(a, b, rho, tol=0.0):
    """:func:`line_circle_terms` of lines ``(..., K)``: ``(..., K, 2, 2)``, NaN where they do
    not meet."""
    r = np.asarray(rho, float)[..., None]
    x1, y1, x2, y2, ok = line_circle_terms(a[..., 0], a[..., 1], b, r,
                                           np.asarray(tol, float)[..., None])
    pts = np.stack([np.stack([x1, y1], axis=-1), np.stack([x2, y2], axis=-1)], axis=-2)
    return np.where((np.asarray(ok) > 0)[..., None, None], pts, np.nan)


def _line_line(a, b):
    """Intersections of every pair of lines ``q < p``, ``(..., K(K−1)/2, 2)`` (NaN where
    parallel; the pair ``(p, q)`` is the same point, bit for bit, so it is not repeated)."""
    q, p = np.triu_indices(b.shape[-1], 1)
    x, y, ok = line_line_terms(a[..., q, 0], a[..., q, 1], b[..., q], a[..., p, 0],
                               a[..., p, 1], b[..., p])
    return np.where((np.asarray(ok) > 0)[..., None], np.stack([x, y], axis=-1), np.nan)


def _scale(u0, b, rho, mask):
    return np.maximum.reduce([rho, np.abs(np.where(mask, b, 0.0)).max(axis=-1, initial=0.0),
                              np.hypot(u0[..., 0], u0[..., 1])])


def project(u0: ArrayLike, a: ArrayLike, b: ArrayLike, rho: ArrayLike,
            mask: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The exact solution of the program (module docstring), ``(..., 2)``, and a flag ``(...)``
    that is False where the program is infeasible (the solution is then NaN).

    Args:
        u0: ``(..., 2)`` the nominal input u°.
        a: ``(..., K, 2)`` constraint normals; b: ``(..., K)`` bounds.
        rho: ``(...)`` or scalar, the disc radius (> 0).
        mask: ``(..., K)`` True where the constraint applies (default all).
    """
    a, b = _unit(np.asarray(a, float), np.asarray(b, float))
    mask = np.ones(b.shape, bool) if mask is None else np.asarray(mask, bool)
    return _project(np.asarray(u0, float), a, b, rho, mask)


def _project(u0, a, b, rho, mask):
    """:func:`project` of rows already scaled to unit normals (:func:`_unit`)."""
    rho = np.broadcast_to(np.asarray(rho, float), u0.shape[:-1])
    # A row with b <= −ρ holds on the whole disc: it never binds, and it must not loosen the
    # tolerance of the others (a far entity's row of b = −1e9 would make it 1).
    mask = mask & (b > -rho[..., None])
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
        q, p = np.triu_indices(K, 1)
        both = mask[..., q] & mask[..., p]
        cands.append(np.where(both[..., None], _line_line(a, bb), np.nan))
    c = np.concatenate(cands, axis=-2)                                # (..., C, 2)
    ok = _feasible(c, a, np.where(mask, b, -_BIG), mask, rho, tol)
    d = np.where(ok, ((c - u0[..., None, :]) ** 2).sum(axis=-1), np.inf)
    j = np.argmin(d, axis=-1)
    best = np.take_along_axis(c, j[..., None, None], axis=-2)[..., 0, :]
    feasible = np.isfinite(np.take_along_axis(d, j[..., None], axis=-1)[..., 0])
    # A candidate accepted within the tolerance outside the disc is put on its rim (left as
    # it is within 1e-14 of it, as clip_to_disc leaves u°: no phantom change of u°).
    nb = np.hypot(best[..., 0], best[..., 1])
    best = best * np.asarray(disc_scale(nb, rho))[..., None]
    return np.where(feasible[..., None], best, np.nan), feasible


def min_slack(a: ArrayLike, b: ArrayLike, rho: ArrayLike,
              mask: ArrayLike | None = None) -> np.ndarray:
    """``s* = min_{‖u‖<=ρ} max_k (b_k − a_kᵀu)`` over the applying constraints (``-inf`` when
    none applies), exactly, ``(...)``; with the normals scaled to unit length, so the slack is
    a distance [m/s^2 for the filter]."""
    a, b = _unit(np.asarray(a, float), np.asarray(b, float))
    mask = np.ones(b.shape, bool) if mask is None else np.asarray(mask, bool)
    return _min_slack(a, b, rho, mask)


def _min_slack(a, b, rho, mask, point=False):
    """:func:`min_slack` of rows already scaled to unit normals (:func:`_unit`); with
    ``point`` also a minimiser ``(..., 2)`` in the disc."""
    rho = np.broadcast_to(np.asarray(rho, float), b.shape[:-1])
    K = b.shape[-1]
    lead = b.shape[:-1]
    if K == 0:
        return (np.full(lead, -np.inf), np.zeros(lead + (2,))) if point else np.full(lead,
                                                                                      -np.inf)
    bm = np.where(mask, b, -_BIG)

    def f(u):  # (..., C, 2) -> (..., C)
        return np.max(bm[..., None, :] - np.einsum("...ci,...ki->...ck", u, a), axis=-1)

    # Only the applying pieces' candidates (the compiled solver sees those alone).
    cands = [np.zeros(lead + (1, 2)),
             np.where(mask[..., None], rho[..., None, None] * a, np.nan)]  # 0; each piece's
    # Two pieces equal on the circle: (a_k − a_l)ᵀu = b_k − b_l with ‖u‖ = ρ, k < l (the pair
    # (l, k) is the same line, whose two points come out swapped, bit for bit).
    k, j = np.triu_indices(K, 1)
    da = a[..., k, :] - a[..., j, :]
    db = b[..., k] - b[..., j]
    dn = np.hypot(da[..., 0], da[..., 1])
    okd = dn > 1e-12
    ua, ub = da / np.where(okd, dn, 1.0)[..., None], db / np.where(okd, dn, 1.0)
    P = k.size
    lc = _line_circle(ua, ub, rho)
    okd = okd & mask[..., k] & mask[..., j]
    lc = np.where(np.repeat(okd, 2, axis=-1)[..., None], lc.reshape(lead + (2 * P, 2)),
                  np.nan)
    cands.append(lc)
    # Three pieces equal inside: b_k − a_kᵀu = t for three k (a 3×3 system in u and t).
    if K >= 3:
        tri = np.array([(p, q, r) for p in range(K) for q in range(p + 1, K)
                        for r in range(q + 1, K)]).T
        p, q, r = tri
        x, y, okm = three_pieces_terms(a[..., p, 0], a[..., p, 1], b[..., p], a[..., q, 0],
                                       a[..., q, 1], b[..., q], a[..., r, 0], a[..., r, 1],
                                       b[..., r])
        use = (okm > 0) & mask[..., p] & mask[..., q] & mask[..., r]
        cands.append(np.where(use[..., None], np.stack([x, y], axis=-1), np.nan))
    c = np.concatenate(cands, axis=-2)
    inside = np.hypot(c[..., 0], c[..., 1]) <= rho[..., None] * (1 + 1e-12)
    val = np.where(inside & np.isfinite(c).all(axis=-1), f(np.nan_to_num(c)), np.inf)
    j = np.argmin(val, axis=-1)
    out = np.where(mask.any(axis=-1), np.take_along_axis(val, j[..., None], axis=-1)[..., 0],
                   -np.inf)
    if point:
        return out, np.take_along_axis(c, j[..., None, None], axis=-2)[..., 0, :]
    return out


def solve(u0: ArrayLike, a: ArrayLike, b: ArrayLike, rho: ArrayLike,
          mask: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The program with the smallest uniform relaxation that makes it feasible (module
    docstring): ``(u, slack)``, ``u`` ``(..., 2)`` within the disc and ``slack`` ``(...)`` >= 0
    (0 where the program was feasible; with unit-normalised constraints)."""
    u0, a, b, rho = _finite(u0, a, b, rho)
    a_u, b_u = _unit(a, b)
    mask = np.ones(b_u.shape, bool) if mask is None else np.asarray(mask, bool)
    u, ok = _project(u0, a_u, b_u, rho, mask)
    if ok.all():
        return u, np.zeros(u0.shape[:-1])
    s, at = _min_slack(a_u, b_u, rho, mask, point=True)
    s = np.maximum(s, 0.0)
    relaxed, found = _project(u0, a_u, b_u - s[..., None], rho, mask)  # within TOL of the set
    # At a slack much larger than ρ the relaxed set (a point) can be missed by more than the
    # tolerance: the minimiser of the slack itself is then the answer (it meets every relaxed
    # row and lies in the disc).
    relaxed = np.where(found[..., None], relaxed, at)
    u = np.where(ok[..., None], u, relaxed)
    return u, np.where(ok, 0.0, s)


def _finite(u0: ArrayLike, a: ArrayLike, b: ArrayLike, rho: ArrayLike) -> list[np.ndarray]:
    """The arrays as floats; ``ValueError`` naming the first non-finite one (a NaN row would
    otherwise read as satisfied or violated depending on the comparison)."""
    out = []
    for name, x in (("u0", u0), ("a", a), ("b", b), ("rho", rho)):
        x = np.asarray(x, float)
        if not np.isfinite(x).all():
            raise ValueError(f"qp2: {name} must be finite, got non-finite entries")
        out.append(x)
    return out
