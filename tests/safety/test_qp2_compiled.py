"""The compiled solver of the CBF-QP step (``unicycle_env._accel.qp_solve``) equals the numpy
specification :func:`safety.qp2.solve` on random programs — masked, zero and parallel rows,
tangent lines, infeasible ones — and the compiled CBF-QP step equals the numpy step over
whole rollouts (both filters, both action types)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.tracking import TrackingAgent
from safety import CBFQPFilter
from safety.cbf import clearance
from safety.qp2 import solve
from unicycle_env import _accel
from unicycle_env.observations import ObservationLayout
from unicycle_env.scenarios import make_scenario
from unicycle_env.world import World

pytestmark = pytest.mark.skipif(
    not _accel.enabled(), reason="compiled backend off (no numba, or UNICYCLE_BACKEND=numpy)")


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
    u, s = _accel.qp_solve(u0[None], a[None], b[None], np.array([rho]), mask[None])
    np.testing.assert_allclose(u, u_ref, rtol=1e-12, atol=1e-12 * max(1.0, rho))
    np.testing.assert_allclose(s, s_ref, rtol=1e-12, atol=1e-15)
    assert (s > 0) == (s_ref > 0)


def _rollout(backend, scenario, shield, torque, steps=500, B=3):
    old = _accel.BACKEND
    _accel.BACKEND = backend
    try:
        w = World(scenario, B, shield=shield)
        layout = ObservationLayout(w, 4)
        rng = np.random.default_rng(7)
        w.reset(rng)
        policy = TrackingAgent()
        trace = []
        for _ in range(steps):
            a, _ = policy.predict(layout.build().reshape(B * w.N, -1), deterministic=True)
            out = w.step(np.clip(a.reshape(B, w.N, 2), -1, 1), rng, shielded=w.shielded,
                         torque=np.full(w.N, torque))
            trace.append((out["u"].copy(), out["shield_active"].copy(),
                          out["shield_diagnostics"]["slack"].copy(),
                          out["shield_diagnostics"]["infeasible"].copy()))
        return w, trace
    finally:
        _accel.BACKEND = old


@pytest.mark.parametrize("scenario", ["crossing", "intruder", "paper-example2"])
@pytest.mark.parametrize("shield", ["cbf-qp", "cbf-qp-robust"])
@pytest.mark.parametrize("torque", [False, True])
def test_the_compiled_cbf_step_equals_the_numpy_step(scenario, shield, torque):
    steps = 500
    if scenario == "intruder":  # a faster mover, which meets both filters within 20 s
        scenario, steps = make_scenario("intruder", intruder_speed=0.2), 1000
    w_np, t_np = _rollout("numpy", scenario, shield, torque, steps)
    w_c, t_c = _rollout("auto", scenario, shield, torque, steps)
    assert w_c.fused() and type(w_c.filter) is CBFQPFilter
    np.testing.assert_allclose(w_c.state, w_np.state, rtol=0, atol=1e-10)
    for (u1, a1, s1, i1), (u2, a2, s2, i2) in zip(t_np, t_c, strict=True):
        np.testing.assert_allclose(u2, u1, rtol=0, atol=1e-10)
        assert (a1 == a2).all() and (i1 == i2).all()
        np.testing.assert_allclose(s2, s1, rtol=1e-9, atol=1e-12)
    assert sum(a.sum() for _, a, _, _ in t_c) > 0  # the filter acted


def test_a_subclass_or_changed_options_are_seen():
    """A subclass runs numpy; options changed on the instance reach the compiled step."""
    class Same(CBFQPFilter):
        pass

    assert not World("crossing", 1, shield=Same()).fused()
    f = CBFQPFilter()
    w = World("crossing", 2, shield=f)
    rng = np.random.default_rng(0)
    w.reset(rng)
    w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
    f.gamma, f.robust = 3.0, True
    assert _accel.step_filter(w)[1:4] == (3.0, f.boundary_layer, 1.0)
    np.testing.assert_array_equal(_accel.step_filter(w)[4], f.distances(
        w.gain_r, w.Delta, w.Delta_hold, clearance(w.L * np.ones(w.N), 0.5 * w.diam)))


def test_a_nominal_input_on_the_rim_within_the_tolerance():
    """u° a hair outside the disc with every constraint slack: both put it on the rim."""
    u0 = np.array([[1.0 + 1e-11, 0.0], [0.0, -(1.0 + 5e-10)]])
    a = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    b = np.array([[-5.0], [-5.0]])
    u_ref, _ = solve(u0, a, b, 1.0)
    u, _ = _accel.qp_solve(u0, a, b, 1.0)
    np.testing.assert_array_equal(u, u_ref)
    assert np.all(np.hypot(u[:, 0], u[:, 1]) <= 1.0)
