"""Dynamics (1)-(6): linearisation, inverses, invariance (Lemmas 2.1, 2.2), Theorem 5.1."""

import numpy as np
import pytest

from unicycle_env import dynamics as dyn
from unicycle_env.params import PRESETS, VehicleParams

P = PRESETS["paper-example1"]


def _admissible_states(rng, n, p=P):
    """States with ‖ż‖ <= eta (hence |v| <= eta <= F/k and |ω| <= eta/L)."""
    speed = p.eta * np.sqrt(rng.uniform(0, 1, n))
    ang = rng.uniform(-np.pi, np.pi, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    # ż in the body frame is [v, Lω].
    v, Lw = speed * np.cos(ang), speed * np.sin(ang)
    return np.stack([rng.normal(0, 1, n), rng.normal(0, 1, n), phi, v, Lw / p.L], axis=-1)


def _random_u(rng, shape, mu_bar):
    r = mu_bar * np.sqrt(rng.uniform(0, 1, shape))
    a = rng.uniform(-np.pi, np.pi, shape)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)


def test_precompensation_gives_equation_3():
    rng = np.random.default_rng(0)
    x = _admissible_states(rng, 50)
    f, tau = rng.normal(size=50), rng.normal(size=50)
    np.testing.assert_allclose(dyn.rhs(x, dyn.wheel_torques(x, f, tau, P), P),
                               dyn.rhs_linearised(x, f, tau, P.k), rtol=1e-12, atol=1e-12)


def test_inverses_round_trip():
    rng = np.random.default_rng(1)
    x = _admissible_states(rng, 100)
    u = rng.normal(size=(100, 2))
    f, tau = dyn.linearising_input(x, u, P.L)
    np.testing.assert_allclose(dyn.linearised_input(x, f, tau, P.L), u, atol=1e-12)
    torques = dyn.wheel_torques(x, f, tau, P)
    f2, tau2 = dyn.force_torque(x, torques, P)
    np.testing.assert_allclose(f2, f, atol=1e-10)
    np.testing.assert_allclose(tau2, tau, atol=1e-10)


def test_integrating_1_under_2_and_5_gives_6():
    """z̈ = u − kż (6): compare with the closed-form solution for a held u."""
    rng = np.random.default_rng(2)
    n, T = 64, 0.5
    x0 = _admissible_states(rng, n)
    u = _random_u(rng, n, P.mu_bar)
    x1, sat = dyn.step_input_hold(x0, u, P, T, substeps=50)
    assert not sat.any()
    z0, zd0 = dyn.front_point(x0, P.L), dyn.front_velocity(x0, P.L)
    k = P.k
    zd_exact = u / k + (zd0 - u / k) * np.exp(-k * T)
    z_exact = z0 + u / k * T + (zd0 - u / k) * (1 - np.exp(-k * T)) / k
    np.testing.assert_allclose(dyn.front_point(x1, P.L), z_exact, atol=1e-6)
    np.testing.assert_allclose(dyn.front_velocity(x1, P.L), zd_exact, atol=1e-6)


@pytest.mark.parametrize("preset", ["paper-example1", "paper-example2"])
def test_invariance_and_torque_bound(preset):
    """Lemma 2.1, Lemma 2.2 and Theorem 5.1 under random admissible inputs ‖u‖ <= mu_bar."""
    p = PRESETS[preset]
    rng = np.random.default_rng(3)
    n, dt = 128, 0.02
    x = _admissible_states(rng, n, p)
    worst_v = worst_w = worst_zd = worst_tau = 0.0
    for step in range(1000):
        if step % 10 == 0:
            u = _random_u(rng, n, p.mu_bar)
        f, tau = dyn.linearising_input(x, u, p.L)
        torques = dyn.wheel_torques(x, f, tau, p)
        worst_tau = max(worst_tau, np.abs(torques).max() / p.M)
        x, sat = dyn.step_input_hold(x, u, p, dt, substeps=2)
        assert not sat.any()
        worst_v = max(worst_v, np.abs(x[:, 3]).max() / p.v_max)
        worst_w = max(worst_w, np.abs(x[:, 4]).max() / p.omega_max)
        worst_zd = max(worst_zd, np.linalg.norm(dyn.front_velocity(x, p.L), axis=-1).max() / p.eta)
    assert worst_v <= 1 + 1e-9
    assert worst_w <= 1 + 1e-9
    assert worst_zd <= 1 + 1e-6
    assert worst_tau <= 1 + 1e-9
    assert worst_zd > 0.9  # the inputs did push to the bound, so the check had teeth


def test_torque_hold_keeps_speed_bound():
    """With wheel torques held over the control period, |v| <= F/k still holds (k dt <= 1)."""
    rng = np.random.default_rng(4)
    x = _admissible_states(rng, 64)
    for _ in range(500):
        u = _random_u(rng, 64, P.mu_bar)
        f, tau = dyn.linearising_input(x, u, P.L)
        x, applied, sat = dyn.step_torque_hold(x, dyn.wheel_torques(x, f, tau, P), P, 0.02, 4)
        assert not sat.any()
        assert np.abs(x[:, 3]).max() <= P.v_max * (1 + 1e-12)
        assert np.abs(x[:, 4]).max() <= P.omega_max * (1 + 1e-12)


def test_saturation_clips_and_reports():
    clipped, flag = dyn.saturate(np.array([[0.1, -0.5], [0.2, 0.2]]), 0.3)
    np.testing.assert_array_equal(clipped, [[0.1, -0.3], [0.2, 0.2]])
    np.testing.assert_array_equal(flag, [True, False])
    x0 = np.zeros(5)
    _, applied, sat = dyn.step_torque_hold(x0, np.array([1.0, 1.0]), P, 0.02)
    assert sat and np.all(applied == P.M)


def test_rk4_is_fourth_order_and_substeps_converge():
    x0 = np.array([0.0, 0.0, 0.3, 0.1, 0.5])
    torques = np.array([0.05, 0.1])
    ref = dyn.rk4(lambda x: dyn.rhs(x, torques, P), x0, 1.0, 1024)
    errs = [np.abs(dyn.rk4(lambda x: dyn.rhs(x, torques, P), x0, 1.0, n) - ref).max()
            for n in (4, 8)]
    assert 12 < errs[0] / errs[1] < 20  # ~2^4
    with pytest.raises(ValueError, match="substeps"):
        dyn.rk4(lambda x: x, x0, 1.0, 0)


def test_batched_parameters_broadcast():
    ps = VehicleParams.stack([PRESETS["paper-example1"], PRESETS["paper-example2"]])
    rng = np.random.default_rng(5)
    x = rng.normal(size=(3, 2, 5))
    torques = rng.normal(size=(3, 2, 2)) * 0.1
    out = dyn.rhs(x, torques, ps)
    for i in range(2):
        np.testing.assert_allclose(out[:, i], dyn.rhs(x[:, i], torques[:, i], ps[i]))
