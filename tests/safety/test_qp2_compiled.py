"""The compiled two-variable QP of the CBF-QP's filter stage (``unicycle_env.world.kernels.
_qp_solve``, called from Python by :func:`tests.helpers.compiled_qp_solve`) equals the numpy
specification :func:`unicycle_env.safety.qp2.solve` on random programs — masked, zero and parallel
rows, tangent lines, infeasible ones. The compiled filter stage itself is checked against the
filter's ``filter`` in ``tests/unicycle_env/test_stages.py``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.helpers import compiled_qp_solve
from unicycle_env.safety import CBFQPFilter
from unicycle_env.safety.cbf import clearance
from unicycle_env.safety.qp2 import solve
from unicycle_env.world import World
from unicycle_env.world import kernels as _accel

pytestmark = pytest.mark.skipif(not _accel.available(), reason="numba is not installed")


@st.composite
def programs(draw):
    K = draw(st.integers(0, 6))
    scale = draw(st.sampled_from([1e-3, 1.0, 1e3]))
    # Components 0 or of magnitude >= 1e-6 (a normal of 1e-198 scales b to overflow; the
    # filter's normals are unit vectors).
    f = st.one_of(st.just(0.0), st.floats(1e-6, 3.0), st.floats(-3.0, -1e-6))
    u0 = np.array([draw(f), draw(f)]) * scale
    a = np.array([[draw(f), draw(f)] for _ in range(K)]).reshape(K, 2)
    b = np.array([draw(f) for _ in range(K)]) * scale
    for q in range(K):  # degenerate rows: zero, repeated, opposite, tangent to the disc
        kind = draw(st.sampled_from(["plain"] * 4 + ["zero", "repeat", "opposite", "tangent"]))
        if kind == "zero":
            a[q] = 0.0
        elif kind == "repeat" and q:
            a[q], b[q] = a[q - 1], b[q - 1]
        elif kind == "opposite" and q:
            a[q], b[q] = -a[q - 1], -b[q - 1] + draw(st.floats(-0.1, 0.1)) * scale
    mask = np.array([draw(st.booleans()) or q == 0 for q in range(K)], bool)
    rho = draw(st.floats(0.05, 3.0)) * scale
    for q in range(K):
        n = np.hypot(*a[q])
        if n > 0 and draw(st.integers(0, 7)) == 0:
            b[q] = rho * n  # a line tangent to the disc
    return u0, a, b, mask, rho


@settings(max_examples=400, deadline=None, derandomize=True)
@given(programs())
def test_the_compiled_solver_equals_the_specification(program):
    u0, a, b, mask, rho = program
    u_ref, s_ref = solve(u0[None], a[None], b[None], np.array([rho]), mask[None])
    u, s = compiled_qp_solve(u0[None], a[None], b[None], np.array([rho]), mask[None])
    np.testing.assert_allclose(u, u_ref, rtol=1e-12, atol=1e-12 * max(1.0, rho))
    np.testing.assert_allclose(s, s_ref, rtol=1e-12, atol=1e-15)
    assert (s > 0) == (s_ref > 0)


def test_a_subclass_keeps_the_compiled_stage_and_options_are_fixed():
    """An empty subclass runs the compiled stage; options are fixed at construction (a world
    reads them when the filter is set), and a world packs the filter's own distances."""
    class Same(CBFQPFilter):
        pass

    assert World("crossing", 1, shield=Same(), backend="compiled").plan.filter == "compiled"
    f = CBFQPFilter(gamma=3.0, robust=True)
    with pytest.raises(AttributeError, match="fixed at construction"):
        f.gamma = 1.0
    w = World("crossing", 2, shield=f, backend="compiled")
    assert w._plan.fc[1:5] == (3.0, f.boundary_layer, 1.0, -1.0)  # (no safety_distance)
    np.testing.assert_array_equal(w._plan.fc[5][..., 0], w.Delta)
    np.testing.assert_array_equal(w._plan.fc[5][..., 1], w.Delta_hold)
    # the stage's distance per slot is the filter's own distances of the slot's tables
    fixed = CBFQPFilter(safety_distance=0.7)
    assert World("crossing", 1, shield=fixed, backend="compiled")._plan.fc[4] == 0.7
    clear = clearance(w.L, 0.5 * w.diam[:w.N], 0.5 * w.diam)
    r = w.pair_table(w.gain_r)
    D = f.distances(r, w.pair_table(w.Delta), w.pair_table(w.Delta_hold), clear)
    np.testing.assert_array_equal(D, np.maximum(r, clear) + w.pair_table(w.Delta)
                                  + w.pair_table(w.Delta_hold))


def test_a_nominal_input_on_the_rim_within_the_tolerance():
    """u° a hair outside the disc with every constraint slack: both put it on the rim."""
    u0 = np.array([[1.0 + 1e-11, 0.0], [0.0, -(1.0 + 5e-10)]])
    a = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    b = np.array([[-5.0], [-5.0]])
    u_ref, _ = solve(u0, a, b, 1.0)
    u, _ = compiled_qp_solve(u0, a, b, 1.0)
    np.testing.assert_array_equal(u, u_ref)
    assert np.all(np.hypot(u[:, 0], u[:, 1]) <= 1.0)
