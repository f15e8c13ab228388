"""``--policy tracking-resolve`` in the CLIs, the rollout's recurrent-state convention, and the
attack on the claim that the resolution cannot break the shield (Theorems 4.1/4.2 hold for any
nominal input within mu_bar)."""

import json

import numpy as np
import pytest

from tests.helpers import run_unicycle
from unicycle_env.agents.base import RandomPolicy, ZeroPolicy
from unicycle_env.agents.resolve import ResolvingPolicy
from unicycle_env.scenarios import make_scenario
from unicycle_env.train import certify as cf
from unicycle_env.train import compare, evaluate
from unicycle_env.train.certify import random_family
from unicycle_env.train.metrics import episode_values
from unicycle_env.train.rollout import run_episodes

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes


class StateSpy(ZeroPolicy):
    """Records the state and episode_start it is given; returns a counter as its state."""

    def __init__(self):
        self.calls = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        self.calls.append((state, None if episode_start is None else episode_start.copy()))
        action, _ = super().predict(observation)
        return action, (0 if state is None else state + 1)


def test_rollout_carries_the_policys_state_and_marks_the_episode_start():
    spy = StateSpy()
    run_episodes(make_scenario("crossing", n_agents=2), spy, shield=True, episodes=3, seed=0,
                 batch=3, max_steps=4)
    states = [s for s, _ in spy.calls]
    assert states == [None, 0, 1, 2]
    starts = [e for _, e in spy.calls]
    assert starts[0].shape == (6,) and starts[0].all()
    assert not any(e.any() for e in starts[1:])


def test_make_policy_knows_tracking_resolve():
    sc = make_scenario("crossing")
    pol = evaluate.make_policy("tracking-resolve", sc, control_dt=0.05)
    assert isinstance(pol, ResolvingPolicy) and pol.control_dt == 0.05
    assert "tracking-resolve" in evaluate.NAMED_POLICIES
    with pytest.raises(ValueError, match="tracking-resolve"):
        evaluate.make_policy("no-such-policy", sc)


def test_eval_and_compare_run_tracking_resolve(tmp_path):
    out = tmp_path / "e"
    argv = ["--policy", "tracking-resolve", "--scenario", "crossing", "--episodes", "4",
            "--batch", "2", "--max-steps", "50", "--shield", "both", "--quiet", "--out",
            str(out), "--trajectories"]
    assert evaluate.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"][0]["policy"] == "tracking-resolve"
    for shield in ("avoidance", "none"):
        png = out / f"trajectories_{shield}.png"
        assert png.read_bytes()[:4] == b"\x89PNG"
        png.unlink()
    # A run resumed past its first batch plays that batch again for the figure; --trajectories
    # is not part of the run's options (the rows do not depend on it).
    ckpt = json.loads((out / "checkpoint.json").read_text())
    assert all(r["batches"] == [0, 1] for r in ckpt["runs"].values())
    assert evaluate.main(argv) == 0
    assert (out / "trajectories_avoidance.png").stat().st_size > 0
    assert evaluate.main(argv[:-1]) == 0
    cmp_out = tmp_path / "c"
    assert compare.main(["--policies", "tracking,tracking-resolve", "--scenarios", "crossing",
                         "--episodes", "2", "--batch", "2", "--max-steps", "50", "--quiet",
                         "--out", str(cmp_out)]) == 0
    doc = json.loads((cmp_out / "compare.json").read_text())
    assert {r["policy"] for r in doc["runs"]} == {"tracking", "tracking-resolve"}
    assert (cmp_out / "arrivals.png").read_bytes()[:4] == b"\x89PNG"


def test_certify_with_the_resolution_as_nominal_layer(tmp_path, capsys):
    out = tmp_path / "c"
    assert cf.main(["--policy", "tracking-resolve", "--episodes", "4", "--vehicles", "2",
                    "--outside-episodes", "0",
                    "--neighbour-episodes", "0", "--duration", "20", "--quiet",
                    "--out", str(out)]) == 0
    doc = json.loads((out / "certify.json").read_text())
    assert doc["policy"] == "tracking-resolve" and doc["inside"]["violations"] == 0
    assert "Nominal layer: tracking-resolve" in (out / "certify.md").read_text()
    code, err = run_unicycle(["certify", "--policy", "bogus", "--quiet", "--out",
                              tmp_path / "x"], capsys)
    assert code == 2 and "tracking-resolve" in err


ATTACKS = [  # the rule's parameters an attacker would pick: the largest, quickest push
    dict(gain=100.0, window=0.02, hold=50.0, progress=10.0, tolerance=0.0, side="right"),
    dict(gain=100.0, window=0.02, hold=50.0, progress=10.0, tolerance=0.0, side="left",
         about="nearest"),
    dict(gain=1e-3, window=5.0, hold=0.0, progress=0.0),
]


@pytest.mark.parametrize("attack", ATTACKS)
def test_no_resolution_parameters_break_the_shield_inside_the_assumptions(attack):
    """Inside the assumptions (certified random vehicle types, static obstacles and movers) the
    shield must hold whatever the resolution does above it, over random base actions too."""
    worst = np.inf
    for t in range(4):
        rng = np.random.default_rng([7, t])
        family, _ = random_family(rng, "static" if t % 2 == 0 else "mover", "inside",
                                  duration=30.0)
        for base in (None, RandomPolicy(seed=t)):
            policy = ResolvingPolicy(base, control_dt=family.control_dt, **attack)
            rows, _ = run_episodes(family, policy, shield="avoidance", episodes=8, seed=t,
                                   batch=8, control_dt=family.control_dt)
            assert not any(episode_values(rows, "violation")), (attack, t, base)
            worst = min(worst, min(episode_values(rows, "min_margin")))
    assert worst > 0


def test_resolve_prefix_wraps_any_policy():
    sc = make_scenario("crossing")
    pol = evaluate.make_policy("resolve:zero", sc)
    assert isinstance(pol, ResolvingPolicy) and isinstance(pol.base, ZeroPolicy)
    assert evaluate.make_policy("resolve:tracking", sc).base is None  # law (10) on u^o itself
    for twice in ("resolve:resolve:zero", "resolve:tracking-resolve"):
        with pytest.raises(ValueError, match="twice"):
            evaluate.make_policy(twice, sc)
    with pytest.raises(ValueError, match="resolve:"):
        evaluate.make_policy("resolve:nowhere/model.zip", sc)
    assert compare._label("resolve:zero") == "resolve:zero"
    assert evaluate.policy_path("resolve:runs/x") == "runs/x"


def test_reproduce_runs_the_resolution_as_nominal_layer(tmp_path, capsys):
    out = tmp_path / "r"
    code, err = run_unicycle(["reproduce", "--scenarios", "paper-experiment3", "--policy",
                              "tracking-resolve", "--duration", "20", "--quiet", "--out", out],
                             capsys)
    assert code == 0, err
    assert "deadlock resolution" in (out / "report.md").read_text()
    doc = json.loads((out / "summary.json").read_text())
    assert doc["args"]["policy"] == "tracking-resolve"
    assert doc["scenarios"]["paper-experiment3"]["safety_claim_holds"]
    code, err = run_unicycle(["reproduce", "--policy", "zero", "--out", tmp_path / "z"], capsys)
    assert code == 2 and "tracking-resolve" in err


def test_a_metric_no_episode_has_reads_as_a_dash():
    nan = float("nan")
    assert evaluate._fmt({"value": nan, "ci95": [nan, nan], "n": 0, "worst": nan}) == "– (n = 0)"
    assert evaluate._fmt({"value": 2.0, "ci95": [1.0, 3.0], "n": 4}) == "2 [1, 3]"


def test_compare_checks_every_policy_and_option_before_any_work(tmp_path, capsys):
    for argv, what in ((["--policies", "tracking-resolve,bogus", "--scenarios", "swap"], "bogus"),
                       (["--policies", "tracking", "--scenarios", "swap,clutter", "--option",
                         "n_agents=4"], "n_agents")):
        out = tmp_path / what
        code, err = run_unicycle(["compare", *argv, "--episodes", "2", "--quiet", "--out", out],
                                 capsys)
        assert code == 2 and what in err
        assert not list(out.rglob("episodes.csv")), "a run started before the check"
    code, err = run_unicycle(["eval", "--policy", "resolve:", "--out", tmp_path / "e"], capsys)
    assert code == 2 and "empty" in err


def test_an_episode_that_ends_early_still_gets_its_last_snapshot():
    sc = make_scenario("swap", n_agents=8)
    rows, rec = run_episodes(sc, ResolvingPolicy(), shield="none", episodes=1, seed=0, batch=1,
                             record=True, snapshot_times=[10.0, 20.0, 35.0, 99.0])
    assert rows[0]["collision"] and rows[0]["steps"] * 0.02 < 10.0  # ends before the first
    assert len(rec.snapshots) == 1
    assert abs(float(rec.snapshots[0][0].t[0]) - rows[0]["steps"] * 0.02) < 1e-9


def test_a_swarm_recording_keeps_no_pair_table_and_thin_trails(monkeypatch):
    """A recording keeps its series (every vehicle–entity distance among them) only for small
    worlds — a swarm's keeps the trails' positions (N·E numbers per step would fill the
    memory) — and a snapshot's trails are thinned evenly, the last point kept."""
    from unicycle_env.train import rollout

    sc = make_scenario("swap", n_agents=4)
    kwargs = dict(shield="avoidance", episodes=1, seed=0, batch=1, max_steps=40, record=True,
                  snapshot_times=[0.7])
    _, full = run_episodes(sc, ResolvingPolicy(), **kwargs)
    assert np.asarray(full.distance).shape == (41, 4, 4)
    monkeypatch.setattr(rollout, "RECORDED_PAIRS", 15)  # 4 × 4 pairs: one too many
    monkeypatch.setattr(rollout, "TRAIL_POINTS", 10)
    _, thin = run_episodes(sc, ResolvingPolicy(), **kwargs)
    assert thin.distance == thin.torques == thin.phi == thin.sensed == []
    assert np.array_equal(np.asarray(thin.z), np.asarray(full.z))
    assert np.array_equal(np.asarray(thin.centroid), np.asarray(full.centroid))
    trails, whole = thin.snapshots[0][1], full.snapshots[0][1]
    assert whole[0].shape == (36, 4) and all(t.shape == (10, 4) for t in trails)  # 0…35
    assert np.array_equal(trails[2][[0, -1]], whole[2][[0, -1]])
    monkeypatch.setattr(rollout, "TRAIL_BUDGET", 12)  # 3 points for each of 4 vehicles
    _, budget = run_episodes(sc, ResolvingPolicy(), **kwargs)
    assert all(t.shape == (3, 4) for t in budget.snapshots[0][1])
