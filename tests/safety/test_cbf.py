"""The CBF-QP filter: registered everywhere a shield is taken, its constraints as derived in
``safety/cbf.py``, and the robust variant keeping the avoidance region clear where its
assumptions hold."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401
from unicycle_env import multi_v0
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.safety import CBFQPFilter, make_filter
from unicycle_env.scenarios import make_scenario
from unicycle_env.train.rollout import run_episodes
from unicycle_env.world import World


def test_names_options_and_errors():
    assert isinstance(make_filter("cbf-qp"), CBFQPFilter) and not make_filter("cbf-qp").robust
    robust = make_filter("cbf-qp-robust")
    assert robust.robust and robust.name == "cbf-qp-robust"
    assert CBFQPFilter(robust=True).name == "cbf-qp-robust"
    for bad in (dict(gamma=0), dict(gamma=float("nan")), dict(gamma=True),
                dict(safety_distance=-1.0), dict(robust="yes"), dict(boundary_layer=0.0),
                dict(boundary_layer=float("inf"))):
        with pytest.raises(ValueError, match="must be"):
            CBFQPFilter(**bad)


def test_options_cannot_be_changed_on_the_instance():
    """The options are fixed at construction (a world reads them when the filter is set):
    assigning one raises, before and after the filter is set; a new filter is the way."""
    f = CBFQPFilter()
    for name, value in (("gamma", -1.0), ("robust", True), ("boundary_layer", 0.1),
                        ("safety_distance", 0.5)):
        with pytest.raises(AttributeError, match=f"CBFQPFilter.{name} is fixed"):
            setattr(f, name, value)
    World("crossing", 1, shield=f)
    with pytest.raises(AttributeError, match="fixed"):
        f.gamma = 2.0


def test_the_constraint_is_the_derived_half_plane():
    """One static obstacle straight ahead: n points from it to the front point, and
    b = −γh − a v_n/s − ‖ż_⊥‖²/d + k v_n with h = s + v_n, s = sqrt(2 a (d − r − ε)) outside
    the boundary layer (nominal filter)."""
    w = World("clutter", 1, shield="cbf-qp")
    rng = np.random.default_rng(0)
    w.reset(rng)
    for _ in range(3000):  # until an estimate is within R (the constraint applies)
        w.step(np.zeros((1, w.N, 2)), rng, background=np.ones(w.N, bool))
        inputs = w.filter_inputs(np.zeros((1, w.N, 2)), np.ones((1, w.N), bool))
        a, b, mask = w.filter.constraints(inputs)
        if mask[0, 0].any():
            break
    e = int(np.flatnonzero(mask[0, 0])[0])
    rel = inputs.offsets[0, 0, e]
    d = np.linalg.norm(rel)
    n = rel / d
    np.testing.assert_allclose(a[0, 0, e], n, rtol=1e-12)
    zd = inputs.z_dot[0, 0]
    vn = n @ zd
    mu, k, r = float(inputs.mu_bar[0]), float(inputs.k[0]), float(inputs.r[0, 0, e])
    eps = w.filter.boundary_layer
    assert d > r + 2 * eps
    s = np.sqrt(2 * mu * (d - r - eps))
    h = s + vn
    perp2 = zd @ zd - vn * vn
    want = -1.0 * h - mu * vn / s - perp2 / d + k * vn
    np.testing.assert_allclose(b[0, 0, e], want, rtol=1e-10)


def test_the_barrier_is_c1_with_its_zero_level_at_D():
    """ψ and its slope are continuous at d = D + 2ε (the tangent tail), h = 0 at d = D with
    v_n = w, and the constraint stays finite and pushes out (b > 0 when approaching) inside D,
    where the square root alone was singular."""
    from unicycle_env.safety.cbf import barrier_terms

    D, eps, a, beta, k, gamma = 0.5, 0.01, 1.2, 0.5, 2.0, 1.0
    j = D + 2 * eps
    d = np.array([j - 1e-9, j + 1e-9, D, 0.3 * D])
    zero = np.zeros_like(d)
    _, _, _, h = barrier_terms(d, zero, zero, zero, D, eps, a, beta, 0.0, k, gamma)
    assert abs(h[0] - h[1]) < 1e-6                       # continuous at the junction
    assert abs(h[2]) < 1e-12                             # the zero level at d = D
    # The slope: the constraint's coefficient of v_n, from b at two speeds.
    vn = 1e-3
    b0 = barrier_terms(d, zero, zero, zero, D, eps, a, beta, 0.0, k, gamma)[2]
    b1 = barrier_terms(d, zero, zero + vn, zero, D, eps, a, beta, 0.0, k, gamma)[2]
    slope = -(b1 - b0) / vn - gamma + k                  # b = −γh − ψ' v_n + k v_n
    np.testing.assert_allclose(slope[0], slope[1], rtol=1e-6)   # C¹
    assert np.all(np.isfinite(b1)) and slope.max() <= a * beta / np.sqrt(2 * a * beta * eps) + 1e-9
    approach = barrier_terms(d, zero, zero - 0.1, zero, D, eps, a, beta, 0.0, k, gamma)[2]
    assert np.all(approach[2:] > 0)


@pytest.mark.parametrize("scenario, episodes", [("clutter", 6), ("paper-example1", 1),
                                                ("paper-experiment2", 1)])
def test_the_robust_filter_keeps_the_avoidance_region_clear(scenario, episodes):
    rows, _ = run_episodes(make_scenario(scenario), TrackingAgent(), shield="cbf-qp-robust",
                           episodes=episodes, seed=0, batch=episodes, max_steps=3000)
    assert not any(r["violation"] or r["collision"] for r in rows)
    assert max(r["intervention_rate"] for r in rows) > 0
    unshielded, _ = run_episodes(make_scenario(scenario), TrackingAgent(), shield="none",
                                 episodes=episodes, seed=0, batch=episodes, max_steps=3000)
    assert any(r["violation"] for r in unshielded)  # the test would notice a no-op filter


def test_an_infeasible_program_is_relaxed_and_counted():
    """A vehicle started inside D of an obstacle: no admissible u satisfies the barrier
    condition at once; the program is solved with a slack, reported and counted."""
    w = World("clutter", 1, shield="cbf-qp")
    rng = np.random.default_rng(0)
    w.reset(rng)
    c = w.obstacles[0, 0]
    w.state[0, 0] = [c[0] - 0.35, c[1], 0.0, 0.2, 0.0]  # heading into it at speed
    w.sense(rng)
    out = w.step(np.zeros((1, w.N, 2)), rng)
    diag = out["shield_diagnostics"]
    assert out["shield_active"][0, 0] and diag["infeasible"][0, 0] == 1.0
    assert diag["slack"][0, 0] > 0
    assert np.linalg.norm(out["u"][0, 0]) <= float(w.mu_bar[0]) * (1 + 1e-9)
    rows, _ = run_episodes(make_scenario("clutter"), TrackingAgent(), shield="cbf-qp",
                           episodes=2, seed=0, batch=2, max_steps=200)
    assert all("infeasible_rate" in r for r in rows)


def test_cbf_in_every_env():
    env = gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield="cbf-qp")
    obs, _ = env.reset(seed=0)
    agent = TrackingAgent()
    seen = False
    for _ in range(1500):
        obs, _, term, trunc, info = env.step(agent.predict(obs)[0])
        assert {"shield_infeasible", "shield_slack"} <= set(info)
        seen |= info["shield_active"]
        if term or trunc:
            break
    assert seen
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield="cbf-qp-robust")
    obs, _ = par.reset(seed=0)
    for _ in range(50):
        obs, _, _, _, infos = par.step(agent.predict(obs)[0])
    assert all("shield_slack" in infos[a] for a in infos)
    vec = gym.make_vec("unicycle_env/Tracking-v0", num_envs=2, scenario="clutter",
                       shield="cbf-qp", vectorization_mode="vector_entry_point")
    obs, _ = vec.reset(seed=0)
    obs, *_ = vec.step(agent.predict(obs)[0])
    assert obs.shape[0] == 2
