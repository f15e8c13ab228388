"""The exact two-variable QP of the CBF filter against a well-kept conic solver (Clarabel, the
``cbf`` extra) on random, infeasible and degenerate programs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tests.helpers import compiled_qp_solve
from unicycle_env.safety.qp2 import min_slack, project, solve
from unicycle_env.world import kernels as _accel

clarabel = pytest.importorskip("clarabel")
sparse = pytest.importorskip("scipy.sparse")


def _clarabel(P, q, A, b, cones):
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-10
    sol = clarabel.DefaultSolver(sparse.csc_matrix(P), q, sparse.csc_matrix(A), b, cones,
                                 s).solve()
    return sol


def _reference_slack(a, b, rho):
    """min s over (u, s): a_kᵀu + s >= b_k, ‖u‖ <= rho (unit a_k)."""
    K = len(b)
    A = np.zeros((K + 3, 3))
    A[:K, :2], A[:K, 2] = -a, -1.0
    A[K + 1, 0] = A[K + 2, 1] = -1.0
    h = np.concatenate([-b, [rho, 0.0, 0.0]])
    sol = _clarabel(np.zeros((3, 3)), np.array([0.0, 0.0, 1.0]), A, h,
                    [clarabel.NonnegativeConeT(K), clarabel.SecondOrderConeT(3)])
    return sol.x[2]


def _reference_projection(u0, a, b, rho):
    K = len(b)
    A = np.zeros((K + 3, 2))
    A[:K] = -a
    A[K + 1, 0] = A[K + 2, 1] = -1.0
    h = np.concatenate([-b, [rho, 0.0, 0.0]])
    cones = ([clarabel.NonnegativeConeT(K)] if K else []) + [clarabel.SecondOrderConeT(3)]
    if not K:
        A, h = A[K:], h[K:]
    sol = _clarabel(2 * np.eye(2), -2 * u0, A, h, cones)
    return np.asarray(sol.x), str(sol.status)


def _polish(u_ref, u0, a, b, rho, tol=1e-4):
    """Clarabel's solution polished on its own active set (as OSQP polishes): the constraints
    within ``tol`` of active at ``u_ref`` are made exact — the projection of u0 onto that
    line, the circle, or their intersection nearest ``u_ref``. Interior-point solutions are
    only ~sqrt(tol)-accurate on degenerate active sets; the polished one is exact there."""
    lines = [k for k in range(len(b)) if abs(a[k] @ u_ref - b[k]) < tol]
    on_circle = abs(np.linalg.norm(u_ref) - rho) < tol
    cands = []
    if not lines and not on_circle:
        return u_ref
    for k in lines:
        cands.append(u0 + (b[k] - a[k] @ u0) * a[k])
        if on_circle:
            foot, t = a[k] * b[k], np.array([-a[k][1], a[k][0]])
            h2 = rho * rho - b[k] * b[k]
            if h2 >= -1e-12:
                cands += [foot + np.sqrt(max(h2, 0)) * t, foot - np.sqrt(max(h2, 0)) * t]
    if on_circle:
        n0 = np.linalg.norm(u0)
        cands.append(u0 / n0 * rho if n0 > 0 else np.array([rho, 0.0]))
    for i in lines:
        for j in lines:
            M = np.array([a[i], a[j]])
            if i < j and abs(np.linalg.det(M)) > 1e-12:
                cands.append(np.linalg.solve(M, [b[i], b[j]]))
    return min(cands, key=lambda c: np.linalg.norm(c - u_ref))


programs = st.integers(0, 5).flatmap(lambda K: st.tuples(
    st.lists(st.floats(-3, 3), min_size=2, max_size=2),
    st.lists(st.floats(-1, 1), min_size=2 * K, max_size=2 * K),
    st.lists(st.floats(-1.5, 1.5), min_size=K, max_size=K),
    st.floats(0.1, 2.0)))


def _unit(a, b):
    n = np.linalg.norm(a, axis=-1)
    keep = n > 1e-3
    return a[keep] / n[keep, None], b[keep] / n[keep]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(programs)
def test_the_exact_solution_equals_clarabels(program):
    u0, a, b, rho = program
    u0 = np.array(u0)
    a, b = _unit(np.array(a, float).reshape(-1, 2), np.array(b, float))
    s_ref = _reference_slack(a, b, rho) if len(b) else -np.inf
    # Near the feasibility boundary the set shrinks to a point, where an interior-point
    # reference is only sqrt(tol)-accurate: those are test_degenerate_and_infeasible_cases'.
    assume(not abs(s_ref) < 1e-3)
    s = float(min_slack(a[None], b[None], np.array([rho]))[0]) if len(b) else -np.inf
    if len(b):
        assert abs(s - s_ref) <= 1e-6, (s, s_ref)
    u, slack = solve(u0[None], a[None], b[None], np.array([rho]))
    u, slack = u[0], float(slack[0])
    assert np.linalg.norm(u) <= rho * (1 + 1e-9)
    if len(b):
        assert abs(slack - max(s_ref, 0.0)) <= 1e-6
        assert np.all(a @ u >= b - max(s_ref, 0.0) - 1e-7)  # in the relaxed set
    if len(b) and s_ref > 0:
        # Relaxed by exactly s* the set is (generically) one point, where an interior-point
        # reference is inexact: compare the projection onto a set relaxed a little further.
        b = b - s_ref - 0.05
        u = project(u0[None], a[None], b[None], np.array([rho]))[0][0]
    raw, status = _reference_projection(u0, a, b, rho)
    assert status in ("Solved", "AlmostSolved"), status
    d, d_raw = np.sum((u - u0) ** 2), np.sum((raw - u0) ** 2)
    assert d <= d_raw + 1e-6 * max(1.0, d_raw), (d, d_raw)  # never worse than Clarabel's
    ref = _polish(raw, u0, a, b, rho)
    np.testing.assert_allclose(u, ref, atol=1e-6)
    if _accel.available():  # the compiled solver of the filter stage, against the same reference
        uc = compiled_qp_solve(u0[None], a[None], b[None], np.array([rho]))[0][0]
        np.testing.assert_allclose(uc, ref, atol=1e-6)


def test_degenerate_and_infeasible_cases():
    rho = np.array([1.0])
    # The feasible set is one point: x >= 1 on the unit disc.
    u, s = solve(np.array([[0.0, 0.5]]), np.array([[[1.0, 0.0]]]), np.array([[1.0]]), rho)
    np.testing.assert_allclose(u[0], [1.0, 0.0], atol=1e-6) and None
    assert s[0] == 0.0
    # Infeasible: x >= 0.5 and x <= -0.5 -> slack 0.5, u on the y axis nearest u0.
    a = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    b = np.array([[0.5, 0.5]])
    u, s = solve(np.array([[0.3, 0.2]]), a, b, rho)
    assert abs(s[0] - 0.5) < 1e-9
    np.testing.assert_allclose(u[0], [0.0, 0.2], atol=1e-6)
    # Feasible: the projection is u0 itself (identity inside).
    u, s = solve(np.array([[0.1, 0.1]]), a[:, :1], np.array([[0.0]]), rho)
    np.testing.assert_array_equal(u[0], [0.1, 0.1])
    # No constraint: the disc alone; a zero normal with b <= 0 always holds.
    u, ok = project(np.array([[3.0, 4.0]]), np.zeros((1, 1, 2)), np.array([[-1.0]]), rho)
    np.testing.assert_allclose(u[0], [0.6, 0.8]) and None
    assert ok[0]
    # A batch with masks: masked constraints are ignored.
    u, s = solve(np.array([[0.3, 0.2], [0.3, 0.2]]), np.repeat(a, 2, axis=0),
                 np.repeat(b, 2, axis=0), np.array([1.0, 1.0]),
                 mask=np.array([[True, True], [True, False]]))
    np.testing.assert_allclose(u[1], [0.5, 0.2], atol=1e-9)
    assert s[1] == 0.0 and s[0] > 0
