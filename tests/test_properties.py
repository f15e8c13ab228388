"""Property-based tests (hypothesis): core functions, the shield and the envs never raise
undocumented exceptions, never produce NaN, and keep their bounds (‖u‖ <= mu_bar, |τ| <= M)."""

import functools

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import unicycle_env  # noqa: F401
from unicycle_env import dynamics as dyn
from unicycle_env.actions import check_action, disc_to_square, square_to_disc
from unicycle_env.params import PRESETS, VehicleParams
from unicycle_env.safety.avoidance import RULES, avoidance_gradient, avoidance_law, shielded_input
from unicycle_env.safety.design import auto_design

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
unit = st.floats(-1.0, 1.0, allow_nan=False)
coord = st.floats(-10.0, 10.0, allow_nan=False)
big = st.floats(-1e6, 1e6, allow_nan=False)


@st.composite
def vehicles(draw):
    v = {k: draw(st.floats(lo, hi)) for k, (lo, hi) in
         {"m": (1.0, 6.0), "l": (0.1, 0.4), "rho": (0.02, 0.06), "J": (0.02, 0.2),
          "M": (0.1, 1.0)}.items()}
    tau = v["l"] * v["M"] / (2 * v["J"] * v["rho"])
    v["k"] = draw(st.floats(1.05, 3.0)) * np.sqrt(tau)
    return VehicleParams(**v)


@st.composite
def bounded_states(draw, p):
    """States inside the bounds of Lemma 2.1 (|v| <= F/k, |ω| <= tau_max/k)."""
    return np.array([draw(coord), draw(coord), draw(st.floats(-10, 10)),
                     draw(unit) * float(p.v_max), draw(unit) * float(p.omega_max)])


@functools.cache
def _design(name: str, delta: float):
    return auto_design(PRESETS[name], R=0.75, r_star=0.443, Delta=delta)


# --- action maps -------------------------------------------------------------------------
@SETTINGS
@given(st.lists(st.tuples(unit, unit), min_size=1, max_size=8))
def test_square_and_disc_maps_are_inverse_and_bounded(rows):
    a = np.array(rows)
    u = square_to_disc(a)
    assert np.all(np.linalg.norm(u, axis=-1) <= 1.0 + 1e-12)
    np.testing.assert_allclose(disc_to_square(u), a, atol=1e-12)


@SETTINGS
@given(st.one_of(st.tuples(big, big), st.tuples(st.floats(), st.floats())))
def test_check_action_clips_or_raises(a):
    if not np.all(np.isfinite(a)):
        with pytest.raises(ValueError, match="finite"):
            check_action(a, (2,))
        return
    out = check_action(a, (2,))
    assert np.all(np.abs(out) <= 1.0) and out.dtype == float


@pytest.mark.parametrize("bad", [[0.1], [[0.1, 0.2]], "ab", [True, False], [1j, 0.0],
                                 None, [object(), 1.0]])
def test_check_action_rejects_malformed(bad):
    with pytest.raises(ValueError, match="action"):
        check_action(bad, (2,))


# --- dynamics ----------------------------------------------------------------------------
@SETTINGS
@given(st.data())
def test_bounded_input_gives_torques_within_M(data):
    """Theorem 5.1: ‖u‖ <= mu_bar and the state within Lemma 2.1's bounds give |τ| <= M."""
    p = data.draw(vehicles())
    x = data.draw(bounded_states(p))
    a = np.array([data.draw(unit), data.draw(unit)])
    u = float(p.mu_bar) * square_to_disc(a)
    f, tau = dyn.linearising_input(x, u, p.L)
    torques = dyn.wheel_torques(x, f, tau, p)
    assert np.all(np.isfinite(torques))
    assert np.all(np.abs(torques) <= float(p.M) * (1 + 1e-9))
    np.testing.assert_allclose(dyn.linearised_input(x, *dyn.force_torque(x, torques, p), p.L),
                               u, atol=1e-9)


@SETTINGS
@given(st.data())
def test_bounded_law_keeps_the_speeds_of_lemma_2_1(data):
    """Lemma 2.1 under the bounded law, sampled at 50 Hz (or at 1/k when k > 50 /s: the hold
    keeps the lemma only for k·dt <= 1, safety/design.py) with torques held: any inputs
    ‖u‖ <= mu_bar keep |v| <= F/k and |ω| <= tau_max/k (to 1 % for the zero-order hold), and
    raw torques within ±M are applied as they are and integrate to finite states."""
    p = data.draw(vehicles())
    x = data.draw(bounded_states(p))
    dt = min(0.02, 1.0 / float(p.k))  # vehicles() draws k up to 58 /s
    for _ in range(30):
        u = float(p.mu_bar) * square_to_disc(np.array([data.draw(unit), data.draw(unit)]))
        torques = dyn.wheel_torques(x, *dyn.linearising_input(x, u, p.L), p)
        x, applied, saturated = dyn.step_torque_hold(x, torques, p, dt, 4)
        assert np.all(np.isfinite(x)) and not saturated.any()
        assert abs(x[3]) <= float(p.v_max) * 1.01
        assert abs(x[4]) <= float(p.omega_max) * 1.01
    raw = float(p.M) * np.array([data.draw(big), data.draw(big)])
    nxt, applied, _ = dyn.step_torque_hold(x, raw, p, 0.02, 4)
    assert np.all(np.isfinite(nxt)) and np.all(np.abs(applied) <= float(p.M))


# --- the avoidance law -------------------------------------------------------------------
@SETTINGS
@given(st.tuples(big, big), st.tuples(coord, coord),
       st.sampled_from([("irobot-create", 0.0), ("irobot-create", 0.2),
                        ("paper-example2", 0.1)]))
def test_avoidance_law_is_bounded_and_finite(u0, rel, which):
    d = _design(*which)
    g = avoidance_gradient(np.array(rel), d.r, d.R, d.h, d.mu_bar, d.K_a)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) <= d.mu_bar * (1 + 1e-12)
    u = avoidance_law(np.array(u0), g, d.mu_bar)
    assert np.all(np.isfinite(u)) and np.linalg.norm(u) <= d.mu_bar * (1 + 1e-12)


@SETTINGS
@given(st.tuples(big, big), st.lists(st.tuples(coord, coord, st.booleans()), min_size=1,
                                     max_size=6), st.sampled_from(RULES))
def test_shielded_input_with_several_neighbours(u0, nbrs, rule):
    d = _design("irobot-create", 0.1)
    rel = np.array([[x, y] for x, y, _ in nbrs])
    mask = np.array([m for *_, m in nbrs])
    u, _, values = shielded_input(np.array(u0), rel, mask, d.r, d.R, d.h, d.mu_bar, d.K_a,
                                  rule)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(values))
    assert np.linalg.norm(u) <= d.mu_bar * (1 + 1e-12)


# --- envs and the shield -----------------------------------------------------------------
@functools.cache
def _env(action_type: str, shield: bool):
    return gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=shield,
                    action_type=action_type)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1),
       st.lists(st.tuples(big, big), min_size=1, max_size=40),
       st.sampled_from(["acceleration", "wheel_torque"]), st.booleans())
def test_env_observations_stay_in_bounds_and_the_shield_bounded(seed, actions, action_type,
                                                                 shield):
    env = _env(action_type, shield)
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    mu = float(np.asarray(base.world.mu_bar)[0])
    M = float(np.asarray(base.world.params.M)[0])
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(np.array(a))
        assert env.observation_space.contains(obs), obs
        assert np.isfinite(reward)
        assert np.all(np.abs(info["wheel_torques"]) <= M)
        assert np.all(np.isfinite(base.world.state))
        if shield and info["shield_active"]:
            assert np.linalg.norm(info["shield_u"]) <= mu * (1 + 1e-12)
        if terminated or truncated:
            break


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1), st.lists(st.tuples(big, big, big, big, big, big),
                                           min_size=1, max_size=20))
def test_multi_env_with_shield_never_produces_nan(seed, steps):
    par = _multi()
    obs, _ = par.reset(seed=seed)
    for row in steps:
        acts = {a: np.array(row[2 * i:2 * i + 2]) for i, a in enumerate(par.agents)}
        obs, rew, term, trunc, infos = par.step(acts)
        for a in obs:
            assert par.observation_space(a).contains(obs[a]) and np.isfinite(rew[a])
            assert np.linalg.norm(infos[a]["shield_u"]) <= float(
                np.asarray(par.unwrapped.world.mu_bar)[0]) * (1 + 1e-12)
        if not par.agents:
            break


@functools.cache
def _multi():
    from unicycle_env import multi_v0

    return multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True)


def test_pettingzoo_action_dicts_are_checked():
    par = _multi()
    par.reset(seed=0)
    ok = {a: np.zeros(2) for a in par.agents}
    with pytest.raises(ValueError, match="missing"):
        par.step({a: v for a, v in list(ok.items())[1:]})
    with pytest.raises(ValueError, match="unknown or dead"):
        par.step({**ok, "robot_9": np.zeros(2)})
    with pytest.raises(ValueError, match="finite"):
        par.step({**ok, "robot_0": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="dict"):
        par.step([np.zeros(2)] * 3)
