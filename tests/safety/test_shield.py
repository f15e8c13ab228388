"""The shield wrappers: identity out of range, same code path as the world, info, torques."""

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401
from unicycle_env import multi_v0
from unicycle_env.envs.shield import ShieldParallelWrapper, ShieldWrapper


def _roll(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append(obs)
        if term or trunc:  # stepping on after the end is refused (ResetNeeded)
            break
    return np.stack(out), info


def test_make_puts_the_filter_in_the_env_and_spec_recreates_it():
    env = gym.make("unicycle_env/Tracking-v0", shield=True)
    assert env.unwrapped.shielded and env.unwrapped.safety_filter.name == "avoidance"
    assert not any(isinstance(e, ShieldWrapper) for e in _chain(env))  # no wrapper needed
    again = env.spec.make()
    assert again.unwrapped.shielded
    plain = gym.make("unicycle_env/Tracking-v0")
    assert not plain.unwrapped.shielded and plain.unwrapped.safety_filter.name == "none"
    named = gym.make("unicycle_env/Tracking-v0", shield="avoidance")
    assert named.unwrapped.shielded
    with pytest.raises(ValueError, match="unknown safety filter 'yes'; registered: none, "
                                         "avoidance"):
        gym.make("unicycle_env/Tracking-v0", shield="yes")
    with pytest.raises(TypeError, match="shielded_agents"):
        gym.make("unicycle_env/Tracking-v0", shield=[True])


def _chain(env):
    while True:
        yield env
        if not hasattr(env, "env"):
            return
        env = env.env


@pytest.mark.parametrize("action_type,scale", [("acceleration", 1.0), ("wheel_torque", 0.05)])
def test_identity_bit_for_bit_when_nothing_within_R(action_type, scale):
    """Nothing sensed: the action passes bit for bit (torque actions within the admissible
    ‖u°‖ <= mu_bar; beyond it the shield bounds them, tests/safety/test_sampled_data.py)."""
    actions = scale * np.random.default_rng(0).uniform(-1, 1, (150, 2))
    on, info = _roll(gym.make("unicycle_env/Tracking-v0", scenario="circle", shield=True,
                              action_type=action_type), 5, actions)
    off, _ = _roll(gym.make("unicycle_env/Tracking-v0", scenario="circle", shield=False,
                            action_type=action_type), 5, actions)
    assert np.array_equal(on, off)
    assert np.asarray(info["shield_active"]).dtype == bool and not info["shield_active"]
    assert info["shield_intervention"] == 0.0
    assert info["shield_nearest_estimate"] == np.inf


def test_wrapper_and_world_shield_are_the_same_function():
    """A shielded ego (wrapper) and a world-shielded vehicle step identically."""
    from unicycle_env.actions import check_action
    from unicycle_env.world import World

    env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", shield=True)
    env.reset(seed=0)
    world = World(env.unwrapped.scenario, 1, shielded_agents=[True])
    rng = np.random.default_rng(0)
    world.reset(rng)
    env.unwrapped.world.state[:] = world.state[:] = np.array([[[1.1, -0.2, 0.4, 0.05, 0.0]]])
    for w in (world, env.unwrapped.world):
        w.sense(np.random.default_rng(1))
    a = check_action([0.9, 0.3], (2,))
    _, _, _, _, info = env.step(a)
    out = world.step(a[None, None], np.random.default_rng(1))
    assert info["shield_active"] and out["shield_active"][0, 0]
    np.testing.assert_array_equal(env.unwrapped.world.state, world.state)


def test_shield_bounds_and_info_on_an_approach():
    env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", shield=True,
                   action_type="wheel_torque")
    from unicycle_env.agents.tracking import TrackingAgent

    agent = TrackingAgent("wheel_torque", params=env.unwrapped.world.params[0])
    obs, _ = env.reset(seed=0)
    mu = float(env.unwrapped.world.mu_bar[0])
    seen = 0
    for _ in range(3000):
        obs, _, term, trunc, info = env.step(agent.predict(obs)[0])
        assert {k for k in info if k.startswith("shield_")} == {
            "shield_active", "shield_u_nominal", "shield_u", "shield_intervention", "shield_V",
            "shield_nearest_estimate"}
        if info["shield_active"]:
            seen += 1
            assert np.linalg.norm(info["shield_u"]) <= mu * (1 + 1e-9)
            assert info["shield_nearest_estimate"] < 0.75 + 1e-9
            assert np.all(np.abs(info["wheel_torques"]) <= env.unwrapped.world.params.M[0])
        assert np.asarray(info["contact"]).dtype == bool and not info["contact"]
        if term or trunc:
            break
    assert seen > 0


def test_parallel_wrapper_shields_only_the_named_agents():
    par = multi_v0.parallel_env(scenario="paper-experiment1", shield=True,
                                shielded_agents={"robot_0"})
    assert par.shielded_agents == frozenset({"robot_0"})
    par.reset(seed=0)
    active = {a: 0 for a in par.possible_agents}
    from unicycle_env.agents.tracking import TrackingAgent

    agent = TrackingAgent()
    obs, _ = par.reset(seed=0)
    for _ in range(2500):
        acts, _ = agent.predict(obs)
        obs, _, terms, truncs, infos = par.step(acts)
        for a in infos:
            active[a] += infos[a]["shield_active"]
        if not par.agents:
            break
    assert active["robot_0"] > 0 and active["robot_1"] == 0
    with pytest.raises(ValueError, match="not agents"):
        multi_v0.parallel_env(scenario="crossing", shield=True, shielded_agents={"robot_9"})
    with pytest.raises(TypeError, match="names agents.*shielded_agents"):
        multi_v0.parallel_env(scenario="crossing", shield={"robot_0"})
    bare = multi_v0.parallel_env(scenario="crossing", shield=False)
    assert bare.shielded_agents == frozenset() and bare.safety_filter.name == "none"
    wrapped = ShieldParallelWrapper(bare, "avoidance", {"robot_1"})
    assert wrapped.shielded_agents == bare.shielded_agents == frozenset({"robot_1"})


def test_policies_satisfy_the_protocol():
    from unicycle_env.agents.base import Policy, RandomPolicy, ZeroPolicy
    from unicycle_env.agents.tracking import TrackingAgent

    par = multi_v0.parallel_env(scenario="paper-example2")
    obs, _ = par.reset(seed=0)
    for p in (TrackingAgent(), ZeroPolicy(), RandomPolicy(0)):
        assert isinstance(p, Policy)
        acts, state = p.predict(obs)
        assert set(acts) == set(obs) and state is None
        arr, _ = p.predict(np.stack([obs["robot_0"]] * 3))
        assert arr.shape == (3, 2) and np.all(np.abs(arr) <= 1)
    with pytest.raises(ValueError, match="params"):
        TrackingAgent("wheel_torque")


def test_the_shield_is_part_of_the_envs_own_step():
    """gym.make(..., shield=True).unwrapped.step is shielded (it ran unshielded, colliding on
    clutter, when the shield lived in the wrapper only); the same for the PettingZoo env."""
    from unicycle_env import multi_v0
    from unicycle_env.agents.tracking import TrackingAgent

    def roll(env):
        obs, _ = env.reset(seed=0)
        agent, margins, active = TrackingAgent(), [], 0
        for _ in range(3000):
            a, _ = agent.predict(obs)
            obs, _, term, trunc, info = env.step(a)
            margins.append(info["min_distance"])
            active += info["shield_active"]
            if term or trunc:
                break
        return np.array(margins), active

    wrapped, act = roll(gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=True))
    inner_env = gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=True).unwrapped
    inner, _ = roll(inner_env)
    bare, _ = roll(gym.make("unicycle_env/Tracking-v0", scenario="clutter").unwrapped)
    assert act > 0 and inner_env.shielded and np.array_equal(wrapped, inner)
    assert not np.array_equal(bare, inner)  # the test can tell a shielded step from a bare one

    def roll_multi(env):
        env.reset(seed=0)
        w, seen = env.unwrapped.world, []
        for _ in range(1500):
            a = w.tracking_actions()[0]
            obs, _, _, _, infos = env.step({ag: a[i] for i, ag in enumerate(env.agents)})
            seen.append([infos[k]["shield_active"] for k in sorted(infos)])
            if not env.agents:
                break
        return np.array(seen)

    par = roll_multi(multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True))
    base = roll_multi(multi_v0.parallel_env(scenario="crossing", n_agents=3,
                                            shield=True).unwrapped)
    bare = roll_multi(multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=False))
    assert par.any() and np.array_equal(par, base) and not bare.any()
