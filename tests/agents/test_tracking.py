"""Tracking law (10): properties P1-P4 of g, Theorem 3.1 and Theorem 3.2 in closed loop."""

import numpy as np
import pytest

from unicycle_env import dynamics as dyn
from unicycle_env.agents.tracking import g_arctan, g_rational, g_saturated, tracking_law
from unicycle_env.params import PRESETS
from unicycle_env.trajectories import Circle, SetPoint

G = 0.7
GS = {
    "saturated": lambda x: g_saturated(x, 3.0, G),
    "rational1": lambda x: g_rational(x, G, 1),
    "rational2": lambda x: g_rational(x, G, 2, scale=2.0),
    "arctan": lambda x: g_arctan(x, G, scale=1.5),
}


@pytest.mark.parametrize("name", GS)
def test_g_properties(name):
    g = GS[name]
    rng = np.random.default_rng(0)
    x = rng.normal(scale=2.0, size=(2000, 2)) * rng.exponential(size=(2000, 1))
    gx = g(x)
    assert np.all(np.linalg.norm(gx, axis=-1) <= G * (1 + 1e-12))  # P2
    np.testing.assert_array_equal(g(np.zeros(2)), 0.0)  # P1
    assert np.all(np.linalg.norm(gx, axis=-1) > 0)
    y = rng.normal(scale=2.0, size=(2000, 2))
    assert np.all(np.sum((gx - g(y)) * (x - y), axis=-1) >= -1e-12)  # P3 monotone
    h = 1e-6  # P4: symmetric Jacobian
    pts = x[:200]
    jac = np.stack([(g(pts + h * e) - g(pts - h * e)) / (2 * h) for e in np.eye(2)], axis=-1)
    np.testing.assert_allclose(jac[:, 0, 1], jac[:, 1, 0], atol=1e-5)


def test_g_saturated_is_linear_near_zero_and_saturates():
    x = np.array([[0.01, -0.02], [10.0, 0.0]])
    np.testing.assert_allclose(g_saturated(x, 3.0, G), [[0.03, -0.06], [G, 0.0]])


def test_unknown_g():
    with pytest.raises(ValueError, match="g must be one of"):
        tracking_law(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), 8.0, 0.5, g="nope")


def _closed_loop(p, traj, x0, G, kappa, T, dt=0.02, substeps=4):
    x = np.asarray(x0, dtype=float)
    n = int(round(T / dt))
    err, phi, peak_u = np.empty(n), np.empty(n), 0.0
    for i in range(n):
        zd = traj(np.array(i * dt))
        u = tracking_law(dyn.front_point(x, p.L), *zd, p.k, G, kappa=kappa)
        peak_u = max(peak_u, float(np.linalg.norm(u)))
        f, tau = dyn.linearising_input(x, u, p.L)
        x, _, sat = dyn.step_torque_hold(x, dyn.wheel_torques(x, f, tau, p), p, dt, substeps)
        assert not sat
        err[i] = np.linalg.norm(dyn.front_point(x, p.L) - traj(np.array((i + 1) * dt))[0])
        phi[i] = x[2]
    return err, phi, peak_u


def test_theorem_3_1_circle_converges_below_1mm():
    p = PRESETS["paper-example1"]
    err, _, peak_u = _closed_loop(p, Circle(1.5, np.pi / 45), (0.0, 0.0, np.pi / 2, 0, 0),
                                  G=0.7, kappa=3.0, T=90.0)
    assert err[0] > 1.0  # starts 1.5 m off
    assert err[-250:].max() < 1e-3
    assert peak_u <= p.mu_bar


def test_theorem_3_2_set_point_heading_settles():
    p = PRESETS["irobot-create"]
    err, phi, _ = _closed_loop(p, SetPoint((1.25, 1.25)), (-1.5, -1.5, 0.3, 0, 0),
                               G=float(p.mu_bar), kappa=6.0, T=40.0)
    assert err[-1] < 1e-4
    late = phi[-500:]  # last 10 s
    assert np.ptp(late) < 1e-4
    assert abs(phi[-1] - phi[len(phi) // 2]) < 0.05  # settled well before the end
