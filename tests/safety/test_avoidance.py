"""Avoidance law (16)-(18): the true gradient, bounds, identity, composition rules."""

import numpy as np
import pytest

from unicycle_env.params import PRESETS
from unicycle_env.safety.avoidance import (
    RULES,
    avoidance_gradient,
    avoidance_law,
    avoidance_value,
    clip_to_disc,
    compose_gradients,
    shielded_input,
)
from unicycle_env.safety.design import design

D = design(PRESETS["paper-example1"], R=0.75, r_star=0.443, theta=0.04, eps=0.01, Delta=0.2)
GAINS = D.gains()
MU = D.mu_bar


def _points(rng, n, lo, hi):
    s = rng.uniform(lo, hi, n)
    a = rng.uniform(-np.pi, np.pi, n)
    return np.stack([s * np.cos(a), s * np.sin(a)], axis=-1)


@pytest.mark.parametrize("lo,hi", [(0.05, 0.66), (0.68, 0.745)])
def test_gradient_matches_finite_differences_of_V(lo, hi):
    """Catches the printed sign of (18): ∇V points toward the other agent."""
    rng = np.random.default_rng(0)
    z = _points(rng, 300, lo, hi)
    V = lambda q: avoidance_value(q, D.r, D.R, D.h, MU)  # noqa: E731
    h = 1e-7
    fd = np.stack([(V(z + h * e) - V(z - h * e)) / (2 * h) for e in np.eye(2)], axis=-1)
    g = avoidance_gradient(z, **GAINS)
    np.testing.assert_allclose(g, fd, atol=1e-6)
    assert np.all(np.sum(g * z, axis=-1) < 0)  # toward the estimate


def test_value_and_gradient_shape_of_17():
    s = np.linspace(0, 1.0, 4001)
    z = np.stack([s, np.zeros_like(s)], axis=-1)
    V = avoidance_value(z, D.r, D.R, D.h, MU)
    n = np.linalg.norm(avoidance_gradient(z, **GAINS), axis=-1)
    assert np.all(V >= 0) and V[0] == pytest.approx(D.c)
    assert np.all(V[s >= D.R] == 0) and np.all(n[s >= D.R] == 0)
    assert np.all(n <= MU * (1 + 1e-12))
    outer = (s > D.h) & (s < D.R)
    assert np.all(np.diff(n[outer]) < 0)  # strictly decreasing on (h, R)
    # Continuity of V and ‖∇V‖ at h and of V at R.
    eps = 1e-9
    zh = np.array([[D.h - eps, 0], [D.h + eps, 0]])
    vh = avoidance_value(zh, D.r, D.R, D.h, MU)
    assert vh[0] == pytest.approx(vh[1], abs=1e-6)
    nh = np.linalg.norm(avoidance_gradient(zh, **GAINS), axis=-1)
    assert nh == pytest.approx([MU, MU], rel=1e-6)


def test_inner_region_is_repulsive_at_full_authority():
    z = np.array([[0.3, 0.4]])
    u = avoidance_law(np.array([[1.0, -0.5]]), avoidance_gradient(z, **GAINS), MU)
    np.testing.assert_allclose(u, MU * z / 0.5)


def test_zero_distance_gives_no_nan():
    g = avoidance_gradient(np.zeros((3, 2)), **GAINS)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, [[-MU, 0.0]] * 3)
    u, grad, values = shielded_input(np.zeros(2), np.zeros((2, 2)), np.array([True, True]),
                                     **GAINS)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(values))


def test_identity_when_nothing_within_R():
    rng = np.random.default_rng(1)
    u_o = clip_to_disc(rng.normal(size=(500, 2)), MU)
    z = _points(rng, 500 * 4, D.R, 5.0).reshape(500, 4, 2)
    mask = rng.uniform(size=(500, 4)) < 0.7
    for rule in RULES:
        u, grad, values = shielded_input(u_o, z, mask, **GAINS, rule=rule)
        assert np.array_equal(u, u_o)  # bit for bit
        assert not grad.any() and not values.any()
    # Neighbours inside R but not sensed are ignored too.
    z_in = _points(rng, 500 * 4, 0.0, D.R).reshape(500, 4, 2)
    u, _, _ = shielded_input(u_o, z_in, np.zeros((500, 4), bool), **GAINS)
    assert np.array_equal(u, u_o)


@pytest.mark.parametrize("rule", RULES)
def test_bounded_for_random_inputs(rule):
    rng = np.random.default_rng(2)
    n, K = 4000, 6
    u_o = rng.normal(scale=2.0, size=(n, 2))  # some outside the disc: projected first
    z = _points(rng, n * K, 0.0, 1.0).reshape(n, K, 2)
    mask = rng.uniform(size=(n, K)) < 0.6
    u, grad, _ = shielded_input(u_o, z, mask, **GAINS, rule=rule)
    assert np.all(np.linalg.norm(u, axis=-1) <= MU * (1 + 1e-12))
    assert np.all(np.linalg.norm(grad, axis=-1) <= MU * (1 + 1e-12))


@pytest.mark.parametrize("rule", RULES)
def test_rules_reduce_to_16_with_one_neighbour(rule):
    rng = np.random.default_rng(3)
    z = _points(rng, 300, 0.0, 0.8)
    u_o = clip_to_disc(rng.normal(size=(300, 2)), MU)
    g = avoidance_gradient(z, **GAINS)
    u, grad, _ = shielded_input(u_o, z[:, None, :], np.ones((300, 1), bool), **GAINS, rule=rule)
    np.testing.assert_allclose(grad, g, atol=1e-15)
    np.testing.assert_allclose(u, u_o * (1 - np.linalg.norm(g, axis=-1) / MU)[:, None] - g)


def test_symmetric_neighbours_cancel_only_in_saturated_sum():
    z = np.array([[[0.6, 0.0], [-0.6, 0.0]]])
    grads = avoidance_gradient(z, **GAINS)
    mask = np.ones((1, 2), bool)
    assert np.linalg.norm(compose_gradients(grads, mask, MU, "saturated_sum")) < 1e-15
    for rule in ("most_urgent", "normalised_sum"):
        g = compose_gradients(grads, mask, MU, rule)
        assert np.linalg.norm(g) == pytest.approx(MU)
    with pytest.raises(ValueError, match="rule must be one of"):
        compose_gradients(grads, mask, MU, "bogus")


def test_most_urgent_picks_the_nearest():
    z = np.array([[[0.7, 0.0], [0.0, 0.5]]])
    g = compose_gradients(avoidance_gradient(z, **GAINS), np.ones((1, 2), bool), MU, "most_urgent")
    np.testing.assert_allclose(g, [[0.0, -MU]])
