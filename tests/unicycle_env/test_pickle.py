"""Envs survive a pickle and a deep copy mid-episode (SuperSuit's and Gymnasium's process-based
vector envs send them to workers): the copy steps exactly as the original, and what was
read-only stays read-only."""

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

from unicycle_env import multi_v0


@pytest.mark.parametrize("clone", [lambda e: pickle.loads(pickle.dumps(e)), copy.deepcopy],
                         ids=["pickle", "deepcopy"])
def test_a_copied_parallel_env_steps_as_the_original(clone):
    env = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
    twin = clone(env)
    assert twin.world is not env.world and twin._switches.world is twin.world
    assert twin._switches.filter is twin.world.filter
    assert not twin._switches.on.flags.writeable
    with pytest.raises(AttributeError, match="immutable"):
        twin._switches.on = None
    for _ in range(20):
        acts = {a: rng.uniform(-1, 1, 2) for a in env.agents}
        got, want = twin.step(acts), env.step(acts)
        for part_got, part_want in zip(got, want, strict=True):
            assert part_got.keys() == part_want.keys()
        for a in want[0]:
            np.testing.assert_array_equal(got[0][a], want[0][a])
            assert got[1][a] == want[1][a]


def test_a_pickled_single_env_steps_as_the_original():
    env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", shield=True)
    env.reset(seed=3)
    twin = pickle.loads(pickle.dumps(env))
    for k in range(30):
        a = np.array([np.sin(k), np.cos(k)], np.float32)
        np.testing.assert_array_equal(twin.step(a)[0], env.step(a)[0])


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_copied_observation_layout_keeps_its_stage_constants_read_only(how):
    """The compiled observation stage's signature holds the read-only flags of the layout's
    constants: a copy with writable ones compiled the kernel a second time."""
    env = gym.make("unicycle_env/Tracking-v0").unwrapped
    layout = env.layout
    dup = pickle.loads(pickle.dumps(layout)) if how == "pickle" else copy.deepcopy(layout)
    for a, b in zip(layout.stage_consts[:2], dup.stage_consts[:2], strict=True):
        assert not b.flags.writeable and np.array_equal(a, b)
    assert dup.stage_consts[2] == layout.stage_consts[2]
