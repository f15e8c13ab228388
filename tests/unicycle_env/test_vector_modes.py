"""The native vector env's autoreset modes (Gymnasium 1.x: NEXT_STEP, SAME_STEP, DISABLED with
reset_mask) step the same episodes, and it renders its first world (issue 15)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import unicycle_env  # noqa: F401 - registers the env
from unicycle_env.envs.vector import TrackingVectorEnv


def _env(mode, **kw):
    return TrackingVectorEnv(2, "crossing", agents="all", n_agents=2, max_episode_steps=5,
                             autoreset_mode=mode, **kw)


def _actions(k):
    return np.full((4, 2), 0.1 * ((k % 3) - 1))


def test_same_step_and_disabled_play_the_next_step_episodes():
    nxt, same, off = _env(AutoresetMode.NEXT_STEP), _env("SameStep"), _env("DISABLED")
    assert nxt.autoreset_mode is AutoresetMode.NEXT_STEP
    assert same.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    assert off.autoreset_mode is AutoresetMode.DISABLED
    o_n, _ = nxt.reset(seed=3)
    o_s, _ = same.reset(seed=3)
    o_d, _ = off.reset(seed=3)
    np.testing.assert_array_equal(o_n, o_s)
    for k in range(5):
        o_n, r_n, te_n, tr_n, _ = nxt.step(_actions(k))
        o_s, r_s, te_s, tr_s, i_s = same.step(_actions(k))
        o_d, r_d, te_d, tr_d, _ = off.step(_actions(k))
        np.testing.assert_array_equal(r_n, r_s)
        np.testing.assert_array_equal(r_n, r_d)
    assert tr_n.all() and tr_s.all() and tr_d.all()
    # SAME_STEP: the final observation in the infos, the new episode's first one returned
    np.testing.assert_array_equal(np.stack(i_s["final_obs"]), o_n)
    assert i_s["_final_obs"].all() and "tracking_error" in i_s["final_info"]
    np.testing.assert_array_equal(o_d, o_n)
    with pytest.raises(ValueError, match="DISABLED"):
        off.step(_actions(5))
    o_n, r_n, _, _, _ = nxt.step(_actions(5))  # NEXT_STEP resets now: its action is ignored
    np.testing.assert_array_equal(o_n, o_s)
    assert not r_n.any()
    o_d, _ = off.reset(options={"reset_mask": np.ones(4, dtype=bool)})
    np.testing.assert_array_equal(o_d, o_n)
    for k in range(3):  # the second episodes agree step for step
        o_n = nxt.step(_actions(k))[0]
        o_s = same.step(_actions(k))[0]
        o_d = off.step(_actions(k))[0]
        np.testing.assert_array_equal(o_n, o_s)
        np.testing.assert_array_equal(o_n, o_d)


def test_reset_mask_resets_whole_worlds_only():
    env = _env("DISABLED")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="every sub-env of a world"):
        env.reset(options={"reset_mask": np.array([True, False, False, False])})
    with pytest.raises(TypeError, match="reset_mask"):
        env.reset(options={"reset_mask": [True, True, False, False]})
    with pytest.raises(ValueError, match="at least one"):
        env.reset(options={"reset_mask": np.zeros(4, dtype=bool)})
    before = env.observe().copy()
    obs, _ = env.reset(options={"reset_mask": np.array([False, False, True, True])})
    np.testing.assert_array_equal(obs[:2], before[:2])
    with pytest.raises(ValueError, match="autoreset_mode"):
        _env("sometimes")
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(options={"mask": 1})


def test_render_draws_the_first_world_and_make_vec_passes_the_mode():
    env = gym.make_vec("unicycle_env/Tracking-v0", num_envs=2,
                       vectorization_mode="vector_entry_point", render_mode="rgb_array",
                       autoreset_mode=AutoresetMode.SAME_STEP)
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert env.unwrapped.autoreset_mode is AutoresetMode.SAME_STEP
    env.close()
    with pytest.raises(ValueError, match="render_mode"):
        TrackingVectorEnv(1, render_mode="human")
