"""GCBF+'s per-agent rates in the metrics registry (issue 28): ``safe`` (``safety_rate``),
``certified`` (``certified_rate``), ``reached`` (``reach_rate``) and ``goal_success``
(``goal_success_rate``) — on hand-built step outputs, on a run, and in the outputs of
``unicycle eval`` and ``unicycle compare`` on the ``goals`` scenario."""

import csv
import json
import types

import numpy as np
import pytest

from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.scenarios import make_scenario
from unicycle_env.train import compare as cmp
from unicycle_env.train import evaluate as ev
from unicycle_env.train import metrics as mt
from unicycle_env.train import rollout as ro

GOALS = ("safe", "certified", "reached", "goal_success")
KEYS = ("safety_rate", "certified_rate", "reach_rate", "goal_success_rate")
COLUMNS = ",".join(KEYS)


# --- the definitions ---------------------------------------------------------------------------

def test_the_four_rates_are_registered_built_ins():
    at = mt.BUILTIN.index(GOALS[0])  # four consecutive built-ins (constrained RL's follow)
    assert mt.BUILTIN[at:at + 4] == GOALS == mt.GOAL_COLUMNS
    for name, key in zip(GOALS, KEYS, strict=True):
        m = mt.get_metric(name)
        assert (m.key, m.kind, m.vehicles, m.dtype, m.percent, m.table) == (
            key, "mean", "mean", bool, True, False)
        assert m.doc and m.label
    assert mt.get_metric("safe").depends == ("collision",)
    assert mt.get_metric("certified").depends == ("violation",)
    assert mt.get_metric("goal_success").depends == ("safe", "reached")
    assert mt.GOAL_REACH_RADII == 2.0
    assert [m.name for m in mt.select_metrics(COLUMNS)] == list(GOALS)  # the keys select them
    assert not set(GOALS) & {m.name for m in mt.select_metrics(None)}  # not default columns


# --- on hand-built step outputs ----------------------------------------------------------------

class _FakeWorld:
    """What the four metrics and their dependencies read of a world: B, N, the body
    diameters and the state before the first step (front points and references)."""

    def __init__(self, z0, zd):
        self.B, self.N = z0.shape[:2]
        self.params = types.SimpleNamespace(d=np.full(self.N, 0.33))
        self._z0, self._zd = z0, zd

    def front_points(self):
        return self._z0

    def references(self):
        return (self._zd, np.zeros_like(self._zd), np.zeros_like(self._zd))


def _out(B, N, error, contact=(), cost=()):
    """A step output: ``tracking_error`` [m] ``(B, N)`` and the listed ``(b, i)`` flags."""
    out = {"tracking_error": np.asarray(error, float),
           "contact": np.zeros((B, N), bool), "cost": np.zeros((B, N), bool)}
    for b, i in contact:
        out["contact"][b, i] = True
    for b, i in cost:
        out["cost"][b, i] = True
    return out


def test_the_rates_on_hand_built_step_outputs():
    B, N = 2, 4
    zd = np.zeros((B, N, 2))
    z0 = np.zeros((B, N, 2))
    z0[..., 0] = 2.0                      # every vehicle starts 2 m from its goal ...
    z0[1, 3, 0] = 0.1                     # ... but (1, 3), which starts at it (counts: t = 0)
    selected = [mt.get_metric(n) for n in ("collision", "violation", *GOALS)]
    w = _FakeWorld(z0, zd)
    tracked = mt.MetricSet(w, selected)
    live = np.ones((B, 1), bool)
    errors = [
        # step 1: (0, 0) passes its goal (0.2 m < d = 0.33 m); (0, 1) touches; (1, 2) is
        # inside r (a cost flag)
        ([[0.2, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]], [(0, 1)], [(1, 2)]),
        # step 2: (0, 0) pushed off again (reached stays); (0, 2) exactly at d: not below it;
        # (1, 1) reaches
        ([[0.5, 0.1, 0.33, 1.0], [1.0, 0.01, 0.2, 1.0]], [], [(0, 3)]),
    ]
    for err, contact, cost in errors:
        tracked.update(_out(B, N, err, contact, cost), w, live)
    # step 3: world 1's episode has ended: (1, 0) at its goal and a contact do not count
    live = np.array([[True], [False]])
    tracked.update(_out(B, N, [[1.0] * 4, [0.0, 1.0, 1.0, 1.0]], [(1, 0)], [(1, 0)]), w, live)
    vals = tracked.values()
    assert vals["safe"].tolist() == [[True, False, True, True], [True, True, True, True]]
    assert vals["certified"].tolist() == [[True, True, True, False], [True, True, False, True]]
    assert vals["reached"].tolist() == [[True, True, False, False], [False, True, True, True]]
    # (0, 1) reached its goal after touching: not a success (GCBF+: safe and reached)
    assert vals["goal_success"].tolist() == [[True, False, False, False],
                                             [False, True, True, True]]
    rows = tracked.rows()
    assert len(rows) == B * N and all(type(r["reached"]) is bool for r in rows)
    # per agent: the share of an episode's vehicles, then the mean over the episodes
    assert mt.episode_values(rows, "safe") == [0.75, 1.0]
    assert mt.episode_values(rows, "reached") == [0.5, 0.75]
    assert mt.episode_values(rows, "goal_success") == [0.25, 0.75]
    summary = mt.summarise_rows(rows, [mt.get_metric(n) for n in GOALS])
    assert summary["safety_rate"]["value"] == pytest.approx(7 / 8)
    assert summary["certified_rate"]["value"] == pytest.approx(6 / 8)
    assert summary["reach_rate"]["value"] == pytest.approx(5 / 8)
    assert summary["goal_success_rate"]["value"] == pytest.approx(4 / 8)
    lo, hi = summary["reach_rate"]["ci95"]
    assert 0.5 <= lo <= 5 / 8 <= hi <= 0.75 and summary["reach_rate"]["n"] == 2
    # the episode-level rate of the same rows: any vehicle (the collision rate: 1 of 2)
    assert mt.summarise_rows(rows, [mt.get_metric("collision")])["collision_rate"][
        "value"] == 0.5
    # in a table: percent, as the other rates
    md = ev.markdown([{"policy": "p", "scenario": "goals", "shield": "avoidance",
                       "episodes": 2, **summary}], COLUMNS)
    assert md.splitlines()[0] == ("| policy | scenario | shield | episodes | safe | certified "
                                  "| reached | safe and reached |")
    assert "| 87.5 % [" in md and "| 50.0 % [" in md


def test_reached_uses_each_vehicles_body_diameter():
    z0 = np.array([[[0.3, 0.0], [0.3, 0.0]]])  # 0.3 m from the goals at t = 0
    w = _FakeWorld(z0, np.zeros((1, 2, 2)))
    w.params.d = np.array([0.33, 0.25])  # reached: 0.3 < 0.33, not 0.3 < 0.25
    tracked = mt.MetricSet(w, [mt.get_metric("reached")])
    tracked.update(_out(1, 2, [[1.0, 1.0]]), w, np.ones((1, 1), bool))
    assert tracked.values()["reached"].tolist() == [[True, False]]


# --- on a run ----------------------------------------------------------------------------------

def test_the_rates_agree_with_the_episode_metrics_of_a_run():
    rows, _ = ro.run_episodes(make_scenario("goals", n_agents=8), TrackingAgent(),
                              shield=False, episodes=2, seed=0, batch=2, max_steps=1500)
    assert len(rows) == 16
    for r in rows:
        assert r["safe"] is (not r["collision"])
        assert r["certified"] is (not r["violation"])
        assert r["goal_success"] is (r["safe"] and r["reached"])
        if r["arrival"]:  # arrived (0.05 m, held) implies reached (d = 0.33 m)
            assert r["reached"]
    # without the shield law (10) drives straight: some vehicle reaches, some touches
    assert any(r["reached"] for r in rows) and not all(r["safe"] for r in rows)


# --- through the commands ----------------------------------------------------------------------

EVAL = ["--policy", "tracking", "--scenario", "goals", "--option", "n_agents=8",
        "--episodes", "2", "--batch", "2", "--max-steps", "400", "--seed", "0", "--quiet"]


def test_unicycle_eval_on_goals_reports_the_rates(tmp_path, capsys):
    out = tmp_path / "ev"
    assert ev.main([*EVAL, "--shield", "both", "--columns", COLUMNS, "--out", str(out)]) == 0
    with (out / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 8 and set(GOALS) <= set(rows[0])
    doc = json.loads((out / "summary.json").read_text())
    defs = {d["name"]: d for d in doc["metric_definitions"]}
    assert [defs[n]["key"] for n in GOALS] == list(KEYS)
    for run in doc["runs"]:
        mine = [r for r in rows if r["shield"] == run["shield"]]
        for name, key in zip(GOALS, KEYS, strict=True):
            per_agent = np.mean([r[name] == "True" for r in mine])
            assert run[key]["value"] == pytest.approx(per_agent)  # 2 episodes of 8 vehicles
            assert 0.0 <= run[key]["ci95"][0] <= run[key]["value"] <= run[key]["ci95"][1]
    md = (out / "summary.md").read_text()
    assert md.splitlines()[0] == ("| policy | scenario | shield | episodes | safe | certified "
                                  "| reached | safe and reached |")
    assert md.count(" % [") == 2 * 4


def test_unicycle_compare_on_goals_reports_the_rates(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cmp.main(["--policies", "tracking", "--scenarios", "goals", "--option",
                     "n_agents=8", "--shield", "avoidance", "--episodes", "2", "--batch", "2",
                     "--max-steps", "200", "--seed", "0", "--quiet", "--columns",
                     f"unsafe,{COLUMNS}", "--out", str(out)]) == 0
    with (out / "compare.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1
    for key in KEYS:
        assert {key, f"{key}_lo", f"{key}_hi"} <= set(rows[0])
        assert 0.0 <= float(rows[0][f"{key}_lo"]) <= float(rows[0][key]) <= 1.0
    head = (out / "compare.md").read_text().splitlines()[0]
    assert head.endswith("| safe | certified | reached | safe and reached | step [µs] |")
