"""The native vector env: make_vec, spaces, NEXT_STEP autoreset, agreement with the single env."""

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401
from unicycle_env.envs.vector import TrackingVectorEnv


def _make(**kw):
    return gym.make_vec("unicycle_env/Tracking-v0", vectorization_mode="vector_entry_point", **kw)


def test_make_vec_gives_the_native_env_with_batched_spaces():
    env = _make(num_envs=8, scenario="clutter", shield=True)
    assert isinstance(env.unwrapped, TrackingVectorEnv)
    assert env.unwrapped.max_episode_steps == 9000  # from the registration
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8,) + env.single_observation_space.shape
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert r.shape == term.shape == trunc.shape == (8,)
    assert info["cost"].shape == (8,) and info["_cost"].all()


@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("action_type", ["acceleration", "wheel_torque"])
def test_one_env_matches_the_single_env_exactly(shield, action_type):
    vec = _make(num_envs=1, scenario="paper-example1", shield=shield, action_type=action_type)
    single = gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", shield=shield,
                      action_type=action_type)
    ov, _ = vec.reset(seed=11)
    os_, _ = single.reset(seed=11)
    np.testing.assert_array_equal(ov[0], os_)
    rng = np.random.default_rng(0)
    for _ in range(300):
        a = rng.uniform(-1, 1, 2)
        ov, rv, tv, uv, _ = vec.step(a[None])
        os_, rs, ts, us, _ = single.step(a)
        np.testing.assert_array_equal(ov[0], os_)
        assert rv[0] == rs and tv[0] == ts
        if ts:
            break


def test_next_step_autoreset():
    env = _make(num_envs=3, scenario="circle", max_episode_steps=5)
    first, first_info = env.reset(seed=1)
    a = np.zeros((3, 2))
    for _ in range(5):
        obs, r, term, trunc, info = env.step(a)
    assert trunc.all() and not term.any()
    assert np.all(info["time"] > 0) and np.all(info["reward_tracking"] != 0)
    obs, r, term, trunc, info = env.step(a)  # the autoreset step
    assert not trunc.any() and not term.any() and np.all(r == 0)
    # As Gymnasium's SyncVectorEnv: the restarted sub-envs report their reset infos (masked in).
    assert info.keys() == first_info.keys()
    assert info["_cost"].all() and np.all(info["time"] == 0)
    assert np.all(info["reward_tracking"] == 0) and not info["shield_active"].any()
    for key in ("wheel_torques", "requested_torques", "shield_u", "shield_u_nominal"):
        np.testing.assert_array_equal(info[key], 0.0, err_msg=key)
    # the measurements are those of the new episode's start (observation 0-1: z - z^d)
    np.testing.assert_allclose(info["tracking_error"], np.linalg.norm(obs[:, :2], axis=1),
                               rtol=1e-6)
    np.testing.assert_allclose(first_info["tracking_error"],
                               np.linalg.norm(first[:, :2], axis=1), rtol=1e-6)
    np.testing.assert_array_equal(env.unwrapped.world.t, 0.0)
    obs2, r2, *_ = env.step(a)
    assert np.all(r2 != 0)


@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("agents", ["ego", "all"])
def test_seeded_batches_are_reproducible(shield, agents):
    def roll(seed):
        scenario = {"ego": "clutter", "all": "crossing"}[agents]
        env = _make(num_envs=4, scenario=scenario, shield=shield, agents=agents)
        n = env.num_envs
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(5)
        out = [obs]
        for _ in range(50):
            out.append(env.step(rng.uniform(-1, 1, (n, 2)))[0])
        return np.stack(out)

    assert np.array_equal(roll(2), roll(2))
    assert not np.array_equal(roll(2), roll(3))


def test_bad_actions_and_options():
    env = _make(num_envs=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="num_envs"):
        TrackingVectorEnv(num_envs=0)
