"""Gymnasium and PettingZoo conformance, determinism, agreement with the core, spaces."""

import doctest
import re

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test

import unicycle_env
from unicycle_env import dynamics as dyn
from unicycle_env import multi_v0
from unicycle_env.actions import disc_to_square, square_to_disc
from unicycle_env.envs import single
from unicycle_env.scenarios import SCENARIOS
from unicycle_env.world.observations import BASE_FIELDS, NEIGHBOUR_FIELDS

ACTION_TYPES = ("acceleration", "wheel_torque")


@pytest.mark.parametrize("env_id", unicycle_env.ENV_IDS)
@pytest.mark.parametrize("action_type", ACTION_TYPES)
@pytest.mark.parametrize("shield", [False, True])
def test_gymnasium_check_env(env_id, action_type, shield):
    env = gym.make(env_id, action_type=action_type, shield=shield, render_mode="rgb_array")
    gym_check_env(env.unwrapped)  # warnings are errors (pyproject filterwarnings)


@pytest.mark.parametrize("env_id", unicycle_env.ENV_IDS)
@pytest.mark.parametrize("action_type", ACTION_TYPES)
def test_sb3_check_env(env_id, action_type):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_checker.check_env(gym.make(env_id, action_type=action_type), warn=True)


@pytest.mark.parametrize("scenario", ["crossing", "paper-example2", "paper-experiment1"])
def test_pettingzoo_api(scenario):
    parallel_api_test(multi_v0.parallel_env(scenario=scenario), num_cycles=50)
    api_test(multi_v0.env(scenario=scenario), num_cycles=20)


def test_pettingzoo_seed():
    parallel_seed_test(lambda: multi_v0.parallel_env(scenario="crossing", n_agents=3),
                       num_cycles=30)
    seed_test(lambda: multi_v0.env(scenario="crossing", n_agents=3), num_cycles=30)


def _rollout(env, seed, n=150):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(n):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        out.append(np.append(obs, r))
        if term or trunc:
            break
    return np.concatenate(out)


@pytest.mark.parametrize("shield", [False, True])
def test_single_env_determinism(shield):
    make = lambda: gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=shield)  # noqa: E731
    a, b, c = _rollout(make(), 3), _rollout(make(), 3), _rollout(make(), 4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[: len(c)], c[: len(a)])


@pytest.mark.parametrize("shield", [False, True])
def test_multi_env_determinism(shield):
    def roll(seed):
        par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=shield)
        obs, _ = par.reset(seed=seed)
        rng = np.random.default_rng(seed)
        rows = [np.stack(list(obs.values()))]
        for _ in range(100):
            obs, *_ = par.step({a: rng.uniform(-1, 1, 2) for a in par.agents})
            rows.append(np.stack(list(obs.values())))
        return np.stack(rows)

    assert np.array_equal(roll(1), roll(1))
    assert not np.array_equal(roll(1), roll(2))


@pytest.mark.parametrize("action_type", ACTION_TYPES)
def test_single_multi_and_core_agree_exactly(action_type):
    env = gym.make("unicycle_env/Tracking-v0", scenario="circle", action_type=action_type)
    par = multi_v0.parallel_env(scenario="circle", action_type=action_type, shield=False)
    o1, _ = env.reset(seed=7)
    o2, _ = par.reset(seed=7)
    np.testing.assert_array_equal(o1, o2["robot_0"])
    world = env.unwrapped.world
    x0 = world.state[0, 0].copy()
    p = world.params[0]
    a = np.array([0.3, -0.8])
    o1, r1, *_ = env.step(a)
    o2, r2, *_ = par.step({"robot_0": a})
    np.testing.assert_array_equal(o1, o2["robot_0"])
    assert r1 == r2["robot_0"]
    if action_type == "acceleration":
        u = p.mu_bar * square_to_disc(a)
        f, tau = dyn.linearising_input(x0, u, p.L)
        torques = dyn.wheel_torques(x0, f, tau, p)
    else:
        torques = a * p.M
    x1, _, _ = dyn.step_torque_hold(x0, torques, p, world.dt, world.substeps)
    np.testing.assert_array_equal(world.state[0, 0], x1)


def test_observation_tables_match_spaces():
    env = gym.make("unicycle_env/Tracking-v0", n_neighbours=3)
    layout = env.unwrapped.layout
    assert env.observation_space.shape == (16 + 4 * 3,) == (layout.dim,)
    doc = single.TrackingEnv.__doc__
    section = doc[doc.index("## Observation Space"):doc.index("## Rewards")]
    idx = re.findall(r"^\s*\| (\d+)(?:-(\d+))? \|", section, flags=re.M)
    covered = sorted({i for lo, hi in idx for i in range(int(lo), int(hi or lo) + 1)})
    assert covered == list(range(16))
    import unicycle_env.world.observations as obs_mod

    names = re.findall(r"``([A-Za-z_]+)(?:, ([A-Za-z_]+))?``", obs_mod.__doc__)
    flat = [n for pair in names for n in pair if n]
    assert flat == list(BASE_FIELDS) + list(NEIGHBOUR_FIELDS)
    assert layout.names[:16] == list(BASE_FIELDS)
    table = layout.table()
    assert table[0][1] == "m" and table[10][1] == "m/s" and table[11][1] == "rad/s"
    assert all(np.isfinite(lo) and np.isfinite(hi) and lo <= hi for _, _, lo, hi in table)


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("action_type", ACTION_TYPES)
def test_observations_stay_in_bounds(scenario, action_type):
    for shield in (False, True):
        env = gym.make("unicycle_env/Tracking-v0", scenario=scenario, shield=shield,
                       action_type=action_type)
        obs, _ = env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(300):
            assert env.observation_space.contains(obs), (scenario, obs)
            obs, r, term, trunc, _ = env.step(env.action_space.sample())
            assert np.isfinite(r)
            if term or trunc:
                obs, _ = env.reset()


def test_tracking_agent_acts_from_observation_alone():
    """Observation entries 0-15 suffice for law (10) in the acceleration action type."""
    from unicycle_env.agents.tracking import tracking_law

    env = gym.make("unicycle_env/Tracking-v0", scenario="circle")
    obs, _ = env.reset(seed=1)
    err = []
    for _ in range(2500):
        e, zd, zdd = obs[0:2], obs[2:4], obs[4:6]
        k, mu, G, kappa = obs[12:16]
        u = tracking_law(e, np.zeros(2), zd, zdd, k, G, kappa=kappa)
        obs, _, term, trunc, info = env.step(np.clip(disc_to_square(u / mu), -1, 1))
        err.append(info["tracking_error"])
        assert not term
    assert err[0] > 0.1 and max(err[-200:]) < 5e-3


def test_substeps_do_not_change_results():
    """Stated tolerance: 1e-6 m and rad between 1 and 8 RK4 substeps over 10 s."""
    def run(substeps):
        env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example2", shield=True,
                       substeps=substeps)
        env.reset(seed=0)
        for _ in range(500):
            env.step(np.array([0.2, -0.1]))
        return env.unwrapped.world.state.copy()

    assert np.abs(run(1) - run(8)).max() < 1e-6


def test_invalid_options_raise():
    with pytest.raises(ValueError, match="n_agnts.*allowed: n_agents"):
        multi_v0.parallel_env(scenario="crossing", n_agnts=4)
    with pytest.raises(ValueError, match="unknown scenario 'nowhere'"):
        gym.make("unicycle_env/Tracking-v0", scenario="nowhere")
    with pytest.raises(ValueError, match="takes no options"):
        gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", n_agents=3)
    with pytest.raises(ValueError, match="n_agents must be an integer >= 2"):
        multi_v0.parallel_env(scenario="crossing", n_agents=1)
    with pytest.raises(ValueError, match="not agents"):
        multi_v0.parallel_env(scenario="crossing", shield=True, shielded_agents={"robot_9"})
    with pytest.raises(ValueError, match="action_type"):
        gym.make("unicycle_env/Tracking-v0", action_type="velocity")
    with pytest.raises(ValueError, match="too small"):
        multi_v0.parallel_env(scenario="crossing", n_agents=8, radius=1.0)
    with pytest.raises(ValueError, match="do not fit"):
        gym.make("unicycle_env/Tracking-v0", scenario="clutter", n_obstacles=40)


def test_malformed_actions_raise():
    env = gym.make("unicycle_env/Tracking-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3)
    par.reset(seed=0)
    with pytest.raises(ValueError, match="missing \\['robot_2'\\]"):
        par.step({"robot_0": np.zeros(2), "robot_1": np.zeros(2)})
    with pytest.raises(ValueError, match="unknown or dead \\['robot_7'\\]"):
        par.step({**{a: np.zeros(2) for a in par.agents}, "robot_7": np.zeros(2)})
    with pytest.raises(ValueError, match="robot_1"):
        par.step({"robot_0": np.zeros(2), "robot_1": np.array([np.inf, 0]),
                  "robot_2": np.zeros(2)})


def test_out_of_box_actions_are_clipped():
    e1, e2 = (gym.make("unicycle_env/Tracking-v0", scenario="circle") for _ in range(2))
    e1.reset(seed=0)
    e2.reset(seed=0)
    o1, *_ = e1.step(np.array([5.0, -3.0]))
    o2, *_ = e2.step(np.array([1.0, -1.0]))
    np.testing.assert_array_equal(o1, o2)


def test_rgb_frame_like_the_paper():
    env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.zeros(2))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50  # drawn, not blank


def test_record_video(tmp_path):
    pytest.importorskip("moviepy")
    env = gym.make("unicycle_env/Tracking-v0", scenario="circle", render_mode="rgb_array",
                   max_episode_steps=30)
    env = gym.wrappers.RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda e: True,
                                   disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(np.zeros(2))
        done = term or trunc
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def test_docstring_examples():
    for mod in (single, multi_v0):
        res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
        assert res.attempted > 0 and res.failed == 0


def test_every_env_steps_the_backend_this_run_asks_for():
    """The envs' worlds run the backend the process chose (``UNICYCLE_BACKEND=numpy``: the
    numpy stages, the second pass of ``make test``; else the compiled ones when numba is
    installed), so a pass under either one tests what it names."""
    import os

    from unicycle_env.world import kernels

    want = ("numpy" if os.environ.get("UNICYCLE_BACKEND", "").lower() == "numpy"
            or not kernels.available() else "compiled")
    env = gym.make("unicycle_env/Tracking-v0", scenario="crossing")
    par = multi_v0.parallel_env(scenario="crossing")
    venv = gym.make_vec("unicycle_env/Tracking-v0", num_envs=2,
                        vectorization_mode="vector_entry_point", scenario="crossing")
    for world in (env.unwrapped.world, par.world, venv.unwrapped.world):
        assert world.plan.backend == want
