"""eval honours how a policy was trained: a run of ``--agents ego`` drives vehicle 0 only."""

from unicycle_env.agents.base import ZeroPolicy
from unicycle_env.scenarios import make_scenario
from unicycle_env.train.rollout import run_episodes


class EgoZero(ZeroPolicy):
    agents = "ego"


def test_an_ego_policy_drives_vehicle_0_and_the_others_run_law_10():
    sc = make_scenario("crossing", n_agents=3)
    ego, _ = run_episodes(sc, EgoZero(), shield=True, episodes=2, seed=0, batch=2,
                          max_steps=200, agents="ego")
    allz, _ = run_episodes(sc, ZeroPolicy(), shield=True, episodes=2, seed=0, batch=2,
                           max_steps=200, agents="all")
    assert {r["agent"] for r in ego} == {0} and {r["agent"] for r in allz} == {0, 1, 2}
    assert len(ego) == 2 and len(allz) == 6
    # vehicle 0 does nothing in both; in the ego run the others drive (law (10)) and come near
    assert ego[0]["min_margin"] < allz[0]["min_margin"]


def test_eval_reads_the_policys_agents(monkeypatch, tmp_path):
    from unicycle_env.train import evaluate

    seen = {}
    real = evaluate.run_episodes

    def spy(*a, **kw):
        seen["agents"] = kw.get("agents")
        return real(*a, **kw)

    monkeypatch.setattr(evaluate, "run_episodes", spy)
    monkeypatch.setattr(evaluate, "make_policy", lambda *a, **k: EgoZero())
    assert evaluate.main(["--scenario", "crossing", "--episodes", "1", "--max-steps", "5",
                          "--shield", "on", "--quiet", "--out", str(tmp_path / "e")]) == 0
    assert seen["agents"] == "ego"
