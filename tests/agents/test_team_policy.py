"""The shipped team (``examples/policies/team``): a residual policy that loads from its run
folder and, through the paper's law, arrives without a violation in both tasks it was trained
for."""

from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from unicycle_env.agents.learned import load_policy  # noqa: E402
from unicycle_env.agents.residual import ResidualPolicy  # noqa: E402
from unicycle_env.scenarios import make_scenario  # noqa: E402
from unicycle_env.train import metrics as mt  # noqa: E402
from unicycle_env.train.rollout import run_episodes  # noqa: E402

TEAM = Path(__file__).resolve().parents[2] / "examples" / "policies" / "team"


def test_the_team_loads_as_a_residual_over_the_resolution():
    policy = load_policy(TEAM)
    assert isinstance(policy, ResidualPolicy)
    assert policy.run["residual"]["base"] == "tracking-resolve"
    assert policy.run["trained_through_shield"] and policy.agents == "all"
    assert sum(f.stat().st_size for f in TEAM.iterdir()) < 5_000_000  # a few MB at most


@pytest.mark.parametrize("task", ["crossing", "swap"])
def test_the_team_arrives_without_violations(task):
    policy = load_policy(TEAM)
    rows, _ = run_episodes(make_scenario(task, n_agents=4), policy, shield="avoidance",
                           episodes=2, seed=7, batch=2, max_steps=2000,
                           n_neighbours=policy.n_neighbours)
    assert mt.episode_values(rows, "violation") == [False, False]
    assert mt.episode_values(rows, "collision") == [False, False]
    assert mt.episode_values(rows, "arrival") == [True, True]  # every vehicle, within 40 s
