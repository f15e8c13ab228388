"""``run_episodes`` (the loop behind eval, compare and certify) plays the envs' episode.

One batch of one episode, generator ``default_rng([seed, 0])``, against ``Tracking-v0``
(``agents="ego"``) and ``multi_v0`` (``agents="all"``) given the same generator: the policy
sees the same observations at every step, and the rows' metrics equal what the env's own
rewards and infos give. Who shields follows the one rule (``unicycle_env.world.shielding``):
``paper-experiment1`` shields vehicle 1 only, in both.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401
from unicycle_env import multi_v0
from unicycle_env.agents.base import ArrayPolicy
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.scenarios import make_scenario
from unicycle_env.train.rollout import run_episodes

SEED, STEPS = 4, 600


class Recorder(ArrayPolicy):
    """Law (10) with a random push, recording every observation it is given."""

    def __init__(self):
        self.seen, self.base = [], TrackingAgent()
        self.rng = np.random.default_rng(9)

    def act(self, obs, deterministic):
        self.seen.append(np.array(obs, copy=True))
        push = self.rng.uniform(-0.3, 0.3, obs.shape[:-1] + (2,))
        return np.clip(self.base.act(obs) + push, -1.0, 1.0).astype(np.float32)


@pytest.mark.parametrize("scenario,shield", [("paper-example2", "avoidance"),
                                             ("paper-experiment1", "avoidance"),
                                             ("crossing", "cbf-qp"), ("clutter", "none")])
def test_run_episodes_plays_the_single_envs_episode(scenario, shield):
    sc = make_scenario(scenario)
    rec = Recorder()
    rows, _ = run_episodes(sc, rec, shield=shield, episodes=1, seed=SEED, batch=1,
                           agents="ego", max_steps=STEPS)
    env = gym.make("unicycle_env/Tracking-v0", scenario=scenario, shield=shield).unwrapped
    env.np_random = np.random.default_rng([SEED, 0])  # batch 0's generator
    obs, _ = env.reset()
    replay = Recorder()
    total, steps, active = 0.0, 0, 0
    for k, seen in enumerate(rec.seen):
        np.testing.assert_array_equal(obs, seen[0], err_msg=f"{scenario}: step {k}")
        action, _ = replay.predict(seen)  # the same draws of the push, in the same order
        obs, reward, term, trunc, info = env.step(action[0])
        total += reward
        steps += 1
        active += bool(info["shield_active"])
        if term:
            break
    assert steps == rows[0]["steps"]
    assert total == pytest.approx(rows[0]["return"], rel=1e-12, abs=1e-12)
    assert bool(info["contact"]) == rows[0]["collision"]
    assert rows[0]["intervention_rate"] == pytest.approx(active / steps)


@pytest.mark.parametrize("scenario,options,shield", [
    ("crossing", {"n_agents": 3}, "avoidance"), ("paper-experiment1", {}, "avoidance"),
    ("swap", {"n_agents": 4}, "cbf-qp")])
def test_run_episodes_plays_the_multi_envs_episode(scenario, options, shield):
    sc = make_scenario(scenario, **options)
    rec = Recorder()
    rows, _ = run_episodes(sc, rec, shield=shield, episodes=1, seed=SEED, batch=1,
                           agents="all", max_steps=STEPS)
    par = multi_v0.parallel_env(scenario=scenario, shield=shield, max_steps=STEPS, **options)
    par._rng, par._seeded = np.random.default_rng([SEED, 0]), True  # batch 0's generator
    obs, _ = par.reset()
    replay = Recorder()
    totals = dict.fromkeys(par.possible_agents, 0.0)
    active = dict.fromkeys(par.possible_agents, 0)
    steps = 0
    for k, seen in enumerate(rec.seen):
        np.testing.assert_array_equal(np.stack([obs[a] for a in par.possible_agents]), seen,
                                      err_msg=f"{scenario}: step {k}")
        action, _ = replay.predict(seen)
        obs, rewards, terms, truncs, infos = par.step(
            {a: action[i] for i, a in enumerate(par.possible_agents)})
        steps += 1
        for a in par.possible_agents:
            totals[a] += rewards[a]
            active[a] += bool(infos[a]["shield_active"])
        if not par.agents:
            break
    for i, a in enumerate(par.possible_agents):
        row = rows[i]
        assert row["agent"] == i and row["steps"] == steps
        assert totals[a] == pytest.approx(row["return"], rel=1e-12, abs=1e-12)
        assert row["intervention_rate"] == pytest.approx(active[a] / steps)
    if scenario == "paper-experiment1":  # only vehicle 1 (robot_0) avoids, as the scenario says
        assert par.shielded_agents == {"robot_0"} and active["robot_1"] == 0
