"""The deadlock resolution of unicycle_env.agents.resolve: its bound, its detector, its state, and
that it makes the vehicles arrive where law (10) alone deadlocks — without changing the shield's
claim."""

import numpy as np
import pytest

from unicycle_env.agents.base import RandomPolicy
from unicycle_env.agents.resolve import (
    RESOLVE_DEFAULTS,
    ResolvingPolicy,
    progress_rate,
    resolved_input,
    stall_update,
    tangent,
)
from unicycle_env.agents.tracking import TrackingAgent, action_to_input, input_to_action
from unicycle_env.params import PRESETS
from unicycle_env.scenarios import make_scenario

IROBOT = PRESETS["irobot-create"]


def _row(err=(1.0, 0.0), vel=(0.0, 0.0), nb=(0.5, 0.0), present=True, k=8.23, mu=1.5627):
    obs = np.zeros(20)
    obs[0:2], obs[6:8] = err, vel
    obs[8] = 1.0  # heading 0
    obs[12:16] = k, mu, mu, 3.0
    obs[16:18], obs[18] = nb, float(present)
    return obs


def test_resolved_input_stays_in_the_disc_and_turns_right():
    rng = np.random.default_rng(0)
    mu = rng.uniform(0.1, 3.0, 5000)
    u = rng.normal(size=(5000, 2)) * mu[:, None]  # some outside the disc: projected first
    u = u * np.minimum(1.0, mu / np.linalg.norm(u, axis=1))[:, None]
    rel = rng.normal(size=(5000, 2))
    for gain in (1e-3, 0.5, 2.0, 100.0):
        out = resolved_input(u, rel, mu, gain)
        assert np.all(np.linalg.norm(out, axis=1) <= mu * (1 + 1e-12))
    # Going east toward an entity ahead: the right-hand rule veers south.
    t = tangent(np.array([1.0, 0.0]))
    np.testing.assert_allclose(t, [0.0, -1.0])
    np.testing.assert_allclose(tangent(np.array([1.0, 0.0]), "left"), [0.0, 1.0])
    np.testing.assert_allclose(tangent(np.zeros(2)), [0.0, 0.0])


def test_progress_rate_is_minus_the_rate_of_the_error_norm():
    err = np.array([[2.0, 0.0]])
    # moving toward the reference (−x) at 0.3 m/s while the reference is still: +0.3 m/s
    np.testing.assert_allclose(progress_rate(err, np.array([[-0.3, 0.0]]), np.zeros((1, 2))),
                               [0.3])
    # moving sideways: no progress; finite at z̃ = 0
    np.testing.assert_allclose(progress_rate(err, np.array([[0.0, 0.3]]), np.zeros((1, 2))),
                               [0.0])
    assert np.isfinite(progress_rate(np.zeros((1, 2)), np.ones((1, 2)), np.zeros((1, 2)))).all()


def test_stall_needs_the_whole_window_and_holds():
    dt, window, hold = 0.02, 0.5, 2.0
    state = {k: np.zeros(1) for k in ("progress", "blocked", "hold")}
    flags = []
    for _ in range(int(round(window / dt)) - 1):
        flags.append(stall_update(state, np.zeros(1), np.ones(1, bool), dt=dt, window=window,
                                  hold=hold, progress_speed=0.1)[0])
    assert not any(flags), "resolved before the window elapsed"
    assert stall_update(state, np.zeros(1), np.ones(1, bool), dt=dt, window=window, hold=hold,
                        progress_speed=0.1)[0]
    # Unblocked now: the component stays on for the hold time, then goes off.
    on = [stall_update(state, np.zeros(1), np.zeros(1, bool), dt=dt, window=window, hold=hold,
                       progress_speed=0.1)[0] for _ in range(int(round(hold / dt)) + 1)]
    assert all(on[:-2]) and not on[-1]


def test_a_break_in_the_stall_restarts_the_window():
    state = {k: np.zeros(1) for k in ("progress", "blocked", "hold")}
    kw = dict(dt=0.02, window=0.5, hold=2.0, progress_speed=0.1)
    for _ in range(20):
        stall_update(state, np.zeros(1), np.ones(1, bool), **kw)
    stall_update(state, np.zeros(1), np.zeros(1, bool), **kw)  # nothing sensed for a period
    assert not any(stall_update(state, np.zeros(1), np.ones(1, bool), **kw)[0]
                   for _ in range(20))


def test_the_base_action_is_kept_bit_for_bit_where_the_rule_does_not_act():
    rng = np.random.default_rng(1)
    obs = np.stack([_row(err=rng.normal(size=2), vel=rng.normal(size=2) * 0.1,
                         present=False) for _ in range(64)]).astype(np.float32)
    base = RandomPolicy(seed=3)
    expected, _ = RandomPolicy(seed=3).predict(obs)
    got, _ = ResolvingPolicy(base).predict(obs)
    np.testing.assert_array_equal(got, expected)
    tracking, _ = TrackingAgent().predict(obs)
    np.testing.assert_array_equal(ResolvingPolicy().predict(obs)[0], tracking)


def test_a_blocked_vehicle_gets_the_tangential_component_after_the_window():
    policy = ResolvingPolicy()
    obs = _row(err=(1.0, 0.0), vel=(0.0, 0.0), nb=(-0.6, 0.0))[None].astype(np.float32)
    n = int(round(RESOLVE_DEFAULTS["window"] / RESOLVE_DEFAULTS["control_dt"]))
    state = None
    for _ in range(n - 1):
        action, state = policy.predict(obs, state)
        np.testing.assert_array_equal(action, TrackingAgent().predict(obs)[0])
    action, state = policy.predict(obs, state)
    u = action_to_input(action, obs)
    # The reference lies at −x (z̃ = +x): the right-hand rule adds +y (turned −90° from −x).
    assert u[0, 1] > 0.5 * obs[0, 13]
    assert np.linalg.norm(u) <= obs[0, 13] * (1 + 1e-6)
    # episode_start clears the state: the next call is not resolved
    again, _ = policy.predict(obs, state, episode_start=np.array([True]))
    np.testing.assert_array_equal(again, TrackingAgent().predict(obs)[0])


def test_memory_without_state_dicts_and_reset():
    policy = ResolvingPolicy()
    obs = _row(nb=(-0.6, 0.0))[None].astype(np.float32)
    for _ in range(30):
        action, _ = policy.predict(obs)  # a plain loop: the memory carries the stall
    assert not np.array_equal(action, TrackingAgent().predict(obs)[0])
    policy.reset()
    np.testing.assert_array_equal(policy.predict(obs)[0], TrackingAgent().predict(obs)[0])
    # PettingZoo dicts: the state is kept per agent name, a new agent starts fresh
    d = {"robot_0": obs[0], "robot_1": obs[0]}
    state = None
    for _ in range(30):
        acts, state = policy.predict(d, state)
    assert set(acts) == {"robot_0", "robot_1"} and set(state) == {"robot_0", "robot_1"}
    acts2, _ = policy.predict({"robot_0": obs[0], "robot_2": obs[0]}, state)
    np.testing.assert_array_equal(acts2["robot_2"], TrackingAgent().predict(obs)[0][0])
    assert not np.array_equal(acts2["robot_0"], acts2["robot_2"])


def test_wheel_torque_actions_round_trip():
    rng = np.random.default_rng(2)
    obs = np.stack([_row(err=rng.normal(size=2), vel=rng.normal(size=2) * 0.1)
                    for _ in range(32)])
    obs[:, 8], obs[:, 9] = np.cos(rng.uniform(-3, 3, 32)), 0.0
    obs[:, 9] = np.sqrt(1 - obs[:, 8] ** 2)
    obs[:, 10], obs[:, 11] = rng.uniform(-0.1, 0.1, 32), rng.uniform(-0.5, 0.5, 32)
    u = TrackingAgent().nominal_input(obs) * 0.05  # small: the torques stay within ±M
    a = input_to_action(u, obs, "wheel_torque", IROBOT)
    np.testing.assert_allclose(action_to_input(a, obs, "wheel_torque", IROBOT), u, atol=1e-5)
    pol = ResolvingPolicy(action_type="wheel_torque", params=IROBOT)
    assert pol.predict(obs.astype(np.float32))[0].shape == (32, 2)


@pytest.mark.parametrize("kwargs, name", [
    ({"window": 0.0}, "window"), ({"hold": -1.0}, "hold"), ({"gain": float("nan")}, "gain"),
    ({"progress": -0.1}, "progress"), ({"side": "up"}, "side"), ({"about": "centre"}, "about"),
    ({"conflict_radius": 0.0}, "conflict_radius"), ({"control_dt": True}, "control_dt"),
    ({"action_type": "wheel_torque"}, "params"), ({"base": object()}, "base"),
])
def test_bad_parameters_are_named(kwargs, name):
    base = kwargs.pop("base", None)
    with pytest.raises(ValueError, match=name):
        ResolvingPolicy(base, **kwargs)


def test_observations_without_neighbours_are_refused():
    with pytest.raises(ValueError, match="n_neighbours >= 1"):
        ResolvingPolicy().predict(np.zeros((2, 16), np.float32))
    with pytest.raises(ValueError, match="state must be"):
        ResolvingPolicy().predict(np.zeros((2, 20), np.float32), state={"x": 1})


def test_resolution_makes_crossing_arrive_where_law_10_deadlocks():
    """crossing N = 4 with the shield: law (10) alone deadlocks (the progress-based deadlock
    metric sees the vehicles bouncing in place), the resolution arrives, both stay safe. (The
    resolution's episodes may stall for a while before they resolve: the deadlock metric
    flags about half of them, old noise stream and new alike; what is claimed is arrival.)"""
    from unicycle_env.train.metrics import episode_values
    from unicycle_env.train.rollout import run_episodes

    sc = make_scenario("crossing", n_agents=4)
    got = {}
    for name, policy in (("tracking", TrackingAgent()), ("resolve", ResolvingPolicy())):
        rows, _ = run_episodes(sc, policy, shield="avoidance", episodes=8, seed=0, batch=8)
        got[name] = {m: episode_values(rows, m) for m in
                     ("deadlock", "arrival", "violation", "min_margin", "makespan")}
    assert all(got["tracking"]["deadlock"]) and not any(got["tracking"]["arrival"]), \
        "law (10) alone no longer deadlocks here: the test tests nothing"
    assert all(got["resolve"]["arrival"])
    assert max(got["resolve"]["makespan"]) < sc.duration
    for g in got.values():
        assert not any(g["violation"]) and min(g["min_margin"]) > 0


def test_resolution_breaks_the_mirror_symmetric_start_of_experiment_3():
    """Experiment 3 with the headings on the diagonal too (the former start): a mirror symmetry
    law (10) cannot leave (it deadlocks); the right-hand rule is point-symmetric, not mirror-
    symmetric, so it converges (measured: 28.3 s)."""
    import dataclasses

    from unicycle_env.scenarios import paper
    from unicycle_env.train.metrics import episode_values
    from unicycle_env.train.rollout import run_episodes

    sc = paper.experiment3()
    a1, a2 = sc.agents
    mirror = dataclasses.replace(sc, agents=(
        dataclasses.replace(a1, initial_state=(-1.5, -1.5, np.pi / 4, 0.0, 0.0)),
        dataclasses.replace(a2, initial_state=(1.5, 1.5, -3 * np.pi / 4, 0.0, 0.0))))
    got = {}
    for name, policy in (("tracking", TrackingAgent()), ("resolve", ResolvingPolicy())):
        rows, _ = run_episodes(mirror, policy, shield="avoidance", episodes=1, seed=0, batch=1)
        got[name] = {m: episode_values(rows, m)[0] for m in ("arrival", "makespan", "violation")}
    assert not got["tracking"]["arrival"] and got["resolve"]["arrival"]
    assert got["resolve"]["makespan"] < 40.0 and not got["resolve"]["violation"]


def test_a_resolving_policy_is_not_resolved_twice():
    with pytest.raises(ValueError, match="once"):
        ResolvingPolicy(ResolvingPolicy())


def test_state_none_after_carried_state_starts_afresh_and_dict_starts_are_per_agent():
    policy = ResolvingPolicy(window=0.04)
    obs = _row(nb=(-0.6, 0.0))[None].astype(np.float32)
    first, state = policy.predict(obs, None)
    for _ in range(5):
        _, state = policy.predict(obs, state)  # the caller carries it
    again, _ = policy.predict(obs, None)  # a new episode
    np.testing.assert_array_equal(again, first)
    d = {"x": obs[0], "y": obs[0]}
    _, s = policy.predict(d, None)
    _, s = policy.predict(d, s)
    kept = {n: float(s[n]["blocked"]) for n in d}
    _, s2 = policy.predict(d, s, episode_start={"x": False, "y": True})
    assert float(s2["x"]["blocked"]) > kept["x"] and float(s2["y"]["blocked"]) <= 0.02 + 1e-12
    with pytest.raises(ValueError, match="episode_start"):
        policy.predict(obs, None, episode_start={"x": True})


def test_a_huge_input_bound_stays_finite():
    from unicycle_env.safety.avoidance import avoidance_law, clip_to_disc

    assert np.all(clip_to_disc(np.zeros(2), 2e8) == 0) and np.all(
        np.isfinite(avoidance_law(np.zeros(2), np.zeros(2), 2e8)))
    obs = _row(nb=(-0.6, 0.0), mu=5e11)[None]
    policy, state = ResolvingPolicy(base=RandomPolicy(0)), None
    for _ in range(40):
        action, state = policy.predict(obs.astype(np.float32), state)
        assert np.isfinite(action).all()
