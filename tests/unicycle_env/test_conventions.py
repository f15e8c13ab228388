"""The conventions the RL clients rely on (issue 15): unknown options are a TypeError as Python
raises for an unexpected keyword (and a ValueError, like every invalid argument here), with
Python's own words that TorchRL's GymEnv looks for; PettingZoo's max_cycles."""

import gymnasium as gym
import pytest

import unicycle_env
from unicycle_env import OptionError, multi_v0
from unicycle_env.scenarios import make_scenario


@pytest.mark.parametrize("scenario", ["clutter", "paper-example1"])
def test_an_unknown_option_is_a_type_error_and_a_value_error(scenario):
    with pytest.raises(OptionError) as info:
        make_scenario(scenario, frameskip=4)
    err = info.value
    assert isinstance(err, TypeError) and isinstance(err, ValueError)
    assert "unexpected keyword argument 'frameskip'" in str(err)
    assert "frameskip" in str(err) and ("allowed" in str(err) or "no options" in str(err))
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        gym.make("unicycle_env/Tracking-v0", scenario=scenario, frameskip=4)
    with pytest.raises(ValueError, match="frameskip"):
        multi_v0.parallel_env(scenario="crossing", frameskip=4)


def test_a_client_that_drops_frameskip_on_type_error_builds_the_env():
    """TorchRL's GymEnv passes frameskip and drops it when the TypeError says 'unexpected
    keyword argument 'frameskip'' (torchrl.envs.libs.gym.ACCEPTED_TYPE_ERRORS)."""
    kwargs = {"scenario": "clutter", "frameskip": 1}
    try:
        env = gym.make("unicycle_env/Tracking-v0", **kwargs)
    except TypeError as err:
        assert "unexpected keyword argument 'frameskip'" in str(err)
        kwargs.pop("frameskip")
        env = gym.make("unicycle_env/Tracking-v0", **kwargs)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    assert unicycle_env.OptionError is OptionError


def test_max_cycles_is_pettingzoos_max_steps():
    from pettingzoo.test import max_cycles_test

    max_cycles_test(multi_v0)
    env = multi_v0.parallel_env(scenario="crossing", max_cycles=7)
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, terms, truncs, _ = env.step({a: [0.0, 0.0] for a in env.agents})
        steps += 1
    assert steps == 7 and all(truncs.values()) and not any(terms.values())
    assert env.max_cycles == env.max_steps == 7
    with pytest.raises(ValueError, match="disagree"):
        multi_v0.parallel_env(scenario="crossing", max_cycles=7, max_steps=8)
    with pytest.raises(TypeError, match="max_cycles"):
        multi_v0.parallel_env(scenario="crossing", max_cycles=2.5)
