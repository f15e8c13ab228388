"""The metrics registry (unicycle_env.train.metrics): the built-ins give exactly the numbers of the
code they replaced, and a metric registered from outside reaches run_episodes, eval, compare and
certify with no other edit."""

import csv
import json
import math

import numpy as np
import pytest

from unicycle_env.agents.base import RandomPolicy, ZeroPolicy
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.params import PRESETS
from unicycle_env.scenarios import AgentSpec, Obstacle, Scenario, make_scenario
from unicycle_env.train import certify as cf
from unicycle_env.train import compare as cmp
from unicycle_env.train import evaluate as ev
from unicycle_env.train import metrics as mt
from unicycle_env.train import rollout as ro
from unicycle_env.train._args import INTERRUPTED
from unicycle_env.train.stats import summarise
from unicycle_env.trajectories import SetPoint
from unicycle_env.world import World

FORMER = ("collision", "violation", "min_margin", "tracking_rmse", "intervention_rate",
          "peak_torque_ratio", "deadlock", "unsafe", "success", "return", "steps")
"""The built-ins of the registry's first version, in their column order (checked against a
copy of the code they replaced)."""
ARRIVAL = ("time_to_arrival", "arrival", "makespan", "path_length_ratio")  # issue 14
GOALS = ("safe", "certified", "reached", "goal_success")  # issue 28: GCBF+'s per-agent rates
BUILTIN = (FORMER + ("infeasible_rate", "uncertified_time", "unflagged_violation")  # issue 29
           + ARRIVAL + GOALS  # infeasible_rate: CBF-QP filter (issue 13)
           + ("episode_cost", "cost_rate"))  # constrained RL (issue 30)

CASES = {  # scenario, policy, run_episodes options: contacts, deadlocks, NaN, ego, torques
    "crossing_off": ("crossing", lambda: TrackingAgent(),
                     dict(shield=False, episodes=2, seed=0, batch=2, max_steps=900)),
    "clutter_random_torque": ("clutter", lambda: RandomPolicy(1),
                              dict(shield=True, episodes=2, seed=0, batch=2, max_steps=300,
                                   action_type="wheel_torque")),
    "circle_zero": ("circle", lambda: ZeroPolicy(),
                    dict(shield=True, episodes=2, seed=0, batch=2, max_steps=520)),
    "intruder_ego": ("intruder", lambda: TrackingAgent(),
                     dict(shield=True, episodes=3, seed=0, batch=2, max_steps=200,
                          agents="ego")),
}


def _run(case):
    name, policy, kw = CASES[case]
    return ro.run_episodes(make_scenario(name), policy(), **kw)[0]


def _same(a, b) -> bool:
    """Equal and of the same type (NaN equals NaN)."""
    if type(a) is not type(b):
        return False
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


# --- 1. the built-ins reproduce the metrics of the former _play ------------------------------
def _reference_rows(w, trace, first_episode):
    """The per-episode metrics exactly as ``unicycle_env.train.rollout._play`` computed them before
    the registry (commit 1df58cb), fed from the recorded step outputs of one batch: the same
    accumulators, statement by statement (only ``out``/``w`` read from the trace); the deadlock
    accumulator is the rule of issue 14, written out per vehicle."""
    B, N = w.B, w.N
    alive = np.ones(B, dtype=bool)
    collision = np.zeros((B, N), bool)
    violation = np.zeros((B, N), bool)
    min_margin = np.full((B, N), np.inf)
    sq, cnt = np.zeros((B, N)), np.zeros((B, N))
    active_n = np.zeros((B, N))
    peak = np.zeros((B, N))
    stall, deadlock = np.zeros((B, N)), np.zeros((B, N), bool)
    ref, at = np.full((B, N), math.inf), np.zeros((B, N, 2))
    ret = np.zeros((B, N))
    n_steps = np.zeros(B, dtype=int)
    M = np.asarray(w.params.M, dtype=float)
    for out, sensed, front, terms in trace:
        live = alive[:, None]
        collision |= out["contact"] & live
        violation |= out["cost"] & live
        min_margin = np.where(live, np.minimum(min_margin, out["margin"]), min_margin)
        free = live & ~sensed.any(axis=-1)
        sq += np.where(free, out["tracking_error"] ** 2, 0.0)
        cnt += free
        active_n += out["shield_active"] & live
        peak = np.where(live, np.maximum(peak, np.abs(out["requested_torques"]).max(-1) / M),
                        peak)
        # deadlock as redefined in issue 14: far (> 0.3 m), without 5 cm of progress and within
        # 0.3 m of where the stretch began, for 10 s
        e = out["tracking_error"]
        for b in range(B):
            for i in range(N):
                if not (live[b, 0] and e[b, i] > 0.3):
                    stall[b, i], ref[b, i] = 0.0, math.inf
                elif (e[b, i] < ref[b, i] - 0.05
                      or math.dist(front[b, i], at[b, i]) > 0.3):
                    stall[b, i], ref[b, i], at[b, i] = 0.0, e[b, i], front[b, i]
                else:
                    stall[b, i] += w.dt
        deadlock |= stall >= 10.0 - 1e-9
        ret += np.where(live, sum(terms.values()), 0.0)
        n_steps += alive
        done = (out["contact"] | out["out_of_arena"] | out["overspeed"]).any(axis=-1)
        alive &= ~done
    rows = []
    for b in range(B):
        for i in range(N):
            rmse = math.sqrt(sq[b, i] / cnt[b, i]) if cnt[b, i] else float("nan")
            rows.append({
                "episode": first_episode + b, "agent": i,
                "collision": bool(collision[b, i]), "violation": bool(violation[b, i]),
                "min_margin": float(min_margin[b, i]), "tracking_rmse": rmse,
                "intervention_rate": float(active_n[b, i] / max(n_steps[b], 1)),
                "peak_torque_ratio": float(peak[b, i]), "deadlock": bool(deadlock[b, i]),
                "unsafe": bool(collision[b, i] or violation[b, i]),
                "success": bool(not collision[b, i] and not violation[b, i]
                                and not deadlock[b, i]),
                "return": float(ret[b, i]), "steps": int(n_steps[b])})
    return rows


def _copy(out):
    return {k: (_copy(v) if isinstance(v, dict) else np.array(v, copy=True))
            for k, v in out.items()}


@pytest.mark.parametrize("case", list(CASES))
def test_builtin_metrics_equal_the_former_play_exactly(case, monkeypatch):
    """Every step of the run is recorded (the world's output and what the former code read of
    the world after it); the former accumulators recompute the rows from that record, and the
    registry's rows must be equal in value and type."""
    batches = []
    real = World.step

    def recording_step(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        if not batches or batches[-1][0] is not self:
            batches.append((self, []))
        batches[-1][1].append((_copy(out), self.sensed.copy(), self.front_points().copy(),
                               _copy(self.rewards(out))))
        return out

    monkeypatch.setattr(World, "step", recording_step)
    rows = _run(case)
    batch = CASES[case][2]["batch"]
    ref = [r for c, (w, trace) in enumerate(batches)
           for r in _reference_rows(w, trace, c * batch)]
    if CASES[case][2].get("agents") == "ego":
        ref = [r for r in ref if r["agent"] == 0]
    assert len(rows) == len(ref) > 0
    for got, want in zip(rows, ref, strict=True):
        assert list(got)[:len(want)] == list(want)  # the former columns, in their order
        bad = {k: (got[k], want[k]) for k in want if not _same(got[k], want[k])}
        assert not bad, (got["episode"], got["agent"], bad)


# Rows of the same four runs computed with the code before the registry (commit 1df58cb:
# `git archive 1df58cb`, then run_episodes on CASES and `repr` of each row's values in the
# order of BUILTIN). A difference here while the test above passes means the world's numbers
# changed, not the metrics.
FROZEN = {
    "crossing_off": [
        # tracking_rmse re-recorded (issue 14) when the sensing gate became the delayed centre
        # within R: the steps with nothing sensed changed (0.2 s delay); the shield is off, so
        # every other column is the former code's.
        (0, 0, True, True, -0.19305075621042606, 2.439982225478508, 0.0, 0.18752266873022508,
         False, True, False, -813.2638403730457, 338),
        (0, 1, True, True, -0.19305075620583428, 2.439982225478509, 0.0, 0.1875226689038298,
         False, True, False, -813.2638403730462, 338),
        (0, 2, False, True, -0.19160703410308788, 2.4382194224394325, 0.0, 0.18752266921389088,
         False, True, False, -803.263840373046, 338),
        (0, 3, False, True, -0.18948830574182418, 2.4346958615932652, 0.0, 0.18752266880649582,
         False, True, False, -802.2638403730457, 338),
        (1, 0, False, True, -0.19346271040309582, 2.434695861593265, 0.0, 0.1875226687405834,
         False, True, False, -804.8845689754603, 339),
        (1, 1, True, True, -0.19738100602567188, 2.4382194224394294, 0.0, 0.18752266910132226,
         False, True, False, -815.8845689754594, 339),
        (1, 2, True, True, -0.1973810060288364, 2.4382194224394325, 0.0, 0.18752266874270793,
         False, True, False, -815.8845689754608, 339),
        (1, 3, False, True, -0.19346271034775003, 2.4346958615932652, 0.0, 0.18752266882325025,
         False, True, False, -804.8845689754605, 339),
    ],
    "clutter_random_torque": [
        (0, 0, False, False, 0.4962633965799978, 0.21318026097086934, 0.9566666666666667,
         0.38150638864930264, False, False, True, -55.048259697835675, 300),
        (1, 0, False, False, 0.3706119517076107, 0.2100016184438653, 0.9333333333333333,
         0.43239519000053406, False, False, True, -56.970248418129295, 300),
    ],
    "circle_zero": [
        # Episode 0's deadlock re-recorded (issue 14, progress-based rule): standing still, its
        # error shrinks by more than 5 cm as the circle's reference comes toward it within the
        # 10.4 s, so it is no longer a deadlock (the former rule: speed < 0.01 m/s for 10 s).
        (0, 0, False, False, math.inf, 1.3636970275471962, 0.0, 0.0, False, False, True,
         -705.9723309859049, 520),
        (1, 0, False, False, math.inf, 0.8038530621740765, 0.0, 0.0, True, False, False,
         -417.8649940271406, 520),
    ],
    "intruder_ego": [
        (0, 0, False, False, 2.602144609153863, 0.06615149861025098, 0.0, 0.03921061673107694,
         False, False, True, -12.34396963161234, 200),
        (1, 0, False, False, 1.109096678158877, 0.06615149861025098, 0.0, 0.03921061673107694,
         False, False, True, -12.34396963161234, 200),
        # Episode 2 re-recorded when intruder stopped starting its mover within R of the
        # vehicle (its former start was 0.08 m away); episodes 0 and 1 are the former code's.
        (2, 0, False, False, 2.8058464918071797, 0.06615149861025098, 0.0, 0.03921061673107694,
         False, False, True, -12.34396963161234, 200),
    ],
}


@pytest.mark.parametrize("case", list(FROZEN))
def test_builtin_metrics_equal_the_numbers_computed_before_the_registry(case):
    rows = _run(case)
    got = [tuple(r[k] for k in ("episode", "agent", *FORMER)) for r in rows]
    assert len(got) == len(FROZEN[case])
    for g, want in zip(got, FROZEN[case], strict=True):
        assert all(_same(a, b) for a, b in zip(g, want, strict=True)), (g, want)


def test_the_builtins_are_registered_in_the_former_column_order():
    assert mt.BUILTIN == BUILTIN
    assert tuple(mt.METRICS)[:len(BUILTIN)] == BUILTIN and ro.METRICS is mt.METRICS
    assert {m.name: m.key for m in mt.metrics()}["violation"] == "avoidance_violation_rate"
    assert mt.get_metric("unsafe").depends == ("collision", "violation")


# --- 2. a metric from outside -----------------------------------------------------------------
class ShieldSteps(mt.Metric):
    """Control periods on which the shield acted: intervention_rate × steps."""

    name, kind, label, unit, table = "shield_steps", "mean", "shield steps", "-", True
    doc = "control periods on which the shield acted"

    def start(self, w):
        return {"n": np.zeros((w.B, w.N))}

    def update(self, s, out, w, live):
        s["n"] += out["shield_active"] & live

    def value(self, s, deps):
        return s["n"]


@pytest.fixture
def shield_steps():
    mt.register_metric(ShieldSteps)
    # A derived one too: it reads the values of two other metrics, one of them registered after
    # the built-ins, and is computed after them.
    mt.register_metric(mt.Metric(name="free_share", kind="max", depends=("shield_steps", "steps"),
                                 value=lambda s, d: 1.0 - d["shield_steps"] / d["steps"]))
    yield mt.get_metric("shield_steps")
    for name in ("free_share", "shield_steps"):
        if name in mt.METRICS:
            mt.unregister_metric(name)
    assert tuple(mt.METRICS) == BUILTIN


def _check_rows(rows):
    assert rows and all("shield_steps" in r and "free_share" in r for r in rows)
    for r in rows:
        assert r["shield_steps"] == pytest.approx(r["intervention_rate"] * r["steps"], abs=1e-9)
        assert r["free_share"] == pytest.approx(1 - r["intervention_rate"], abs=1e-12)
    assert any(r["shield_steps"] > 0 for r in rows)  # the shield did act: a real test


def test_a_registered_metric_is_in_the_rows(shield_steps):
    rows, _ = ro.run_episodes(make_scenario("clutter"), TrackingAgent(), shield=True,
                              episodes=2, seed=1, batch=2, max_steps=300)
    _check_rows(rows)
    assert list(rows[0])[-2:] == ["shield_steps", "free_share"]


EVAL = ["--scenario", "clutter", "--episodes", "2", "--batch", "2", "--max-steps", "300",
        "--seed", "1", "--quiet"]


def test_a_registered_metric_is_in_the_eval_outputs(shield_steps, tmp_path, capsys):
    out = tmp_path / "ev"
    assert ev.main([*EVAL, "--out", str(out)]) == 0
    with (out / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and "shield_steps" in rows[0]
    for r in rows:
        assert float(r["shield_steps"]) == pytest.approx(
            float(r["intervention_rate"]) * int(r["steps"]), abs=1e-9)
    doc = json.loads((out / "summary.json").read_text())
    assert doc["schema_version"] == 3
    defs = {d["name"]: d for d in doc["metric_definitions"]}
    assert set(defs) == {*BUILTIN, "shield_steps", "free_share"}
    assert defs["shield_steps"] == {"name": "shield_steps", "key": "shield_steps",
                                    "kind": "mean", "vehicles": "mean", "unit": "-",
                                    "label": "shield steps", "doc": ShieldSteps.doc,
                                    "depends": []}
    for run in doc["runs"]:
        per_ep = [float(r["shield_steps"]) for r in rows if r["shield"] == run["shield"]]
        assert run["shield_steps"] == summarise(per_ep, "mean")
        ir = run["intervention_rate"]["value"]
        assert run["shield_steps"]["value"] == pytest.approx(ir * 300, abs=1e-9)
        assert set(run["free_share"]) == {"value", "ci95", "n", "worst"}
    assert doc["runs"][0]["shield_steps"]["value"] > 0  # shield on
    assert doc["runs"][1]["shield_steps"]["value"] == 0  # shield off
    md = (out / "summary.md").read_text()
    assert "| shield steps |" in md and "free share" not in md  # table=True only


def test_eval_columns_select_the_table(shield_steps, tmp_path, capsys):
    out = tmp_path / "ev"
    assert ev.main([*EVAL, "--shield", "on", "--columns", "free_share,tracking_rmse",
                    "--out", str(out)]) == 0
    head = (out / "summary.md").read_text().splitlines()[0]
    assert head == "| policy | scenario | shield | episodes | free share | tracking RMSE [m] |"
    assert ev.main([*EVAL, "--columns", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "--columns: unknown metric 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "x" / "checkpoint.json").exists()


def test_a_registered_metric_is_in_the_comparison(shield_steps, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cmp.main(["--policies", "tracking,zero", "--scenarios", "clutter", "--shield", "on",
                     "--episodes", "2", "--max-steps", "300", "--seed", "1", "--quiet",
                     "--out", str(out)]) == 0
    with (out / "compare.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {"shield_steps", "shield_steps_lo", "shield_steps_hi", "free_share"} <= set(rows[0])
    for r in rows:
        assert float(r["shield_steps"]) == pytest.approx(
            float(r["intervention_rate"]) * 300, abs=1e-9)
    doc = json.loads((out / "compare.json").read_text())
    assert "shield_steps" in {d["name"] for d in doc["metric_definitions"]}
    head = (out / "compare.md").read_text().splitlines()[0]
    assert head.startswith("| policy | scenario | shield | episodes | unsafe (collision or "
                           "violation) | collisions |") and "| shield steps |" in head


def test_a_registered_metric_is_in_the_certification(shield_steps, tmp_path, capsys):
    out = tmp_path / "c"
    assert cf.main(["--episodes", "2", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0",
                    "--duration", "1", "--quiet", "--out", str(out)]) == 0
    doc = json.loads((out / "certify.json").read_text())
    inside = doc["inside"]["metrics"]
    assert inside["shield_steps"]["n"] == 2 and "shield_steps" in {
        d["name"] for d in doc["metric_definitions"]}
    assert inside["shield_steps"]["value"] == pytest.approx(
        inside["intervention_rate"]["value"] * inside["steps"]["value"], abs=1e-9)
    assert inside["avoidance_violation_rate"]["value"] == doc["inside"]["violations"] / 2
    assert "| shield steps |" in (out / "certify.md").read_text()


def test_a_certify_checkpoint_without_a_metric_registered_since_is_refused(tmp_path, capsys):
    args = ["--episodes", "2", "--vehicles", "1", "--outside-episodes", "0",
            "--neighbour-episodes", "0", "--duration", "1",
            "--quiet", "--out", str(tmp_path / "c")]
    assert cf.main(args) == 0
    mt.register_metric(ShieldSteps)
    try:
        assert cf.main(args) == 2
    finally:
        mt.unregister_metric("shield_steps")
    assert "units without the metric(s) shield_steps" in capsys.readouterr().err
    assert cf.main(args) == 0  # the same metrics again: resumed (nothing left to run)


def test_a_checkpoint_without_a_metric_registered_since_is_refused(tmp_path, capsys,
                                                                   interrupt_call):
    out = tmp_path / "ev"
    args = [*EVAL[:5], "1", *EVAL[6:], "--shield", "on"]  # --batch 1: two batches
    interrupt_call(ro, "_play")
    assert ev.main([*args, "--out", str(out)]) == INTERRUPTED
    mt.register_metric(ShieldSteps)
    try:
        assert ev.main([*args, "--out", str(out)]) == 2
    finally:
        mt.unregister_metric("shield_steps")
    err = capsys.readouterr().err
    assert "without the metric(s) shield_steps" in err and "--overwrite" in err


# --- 3. the registry's rules -----------------------------------------------------------------
def test_registration_errors():
    with pytest.raises(ValueError, match="already registered"):
        mt.register_metric(mt.Metric(name="collision", value=lambda s, d: 0))
    with pytest.raises(ValueError, match="reserved"):
        mt.Metric(name="episode")
    with pytest.raises(ValueError, match="kind must be one of"):
        mt.Metric(name="x", kind="median")
    with pytest.raises(ValueError, match="vehicles must be one of"):
        mt.Metric(name="x", vehicles="sum")
    with pytest.raises(ValueError, match="identifier"):
        mt.Metric(name="two words")
    with pytest.raises(TypeError, match="unknown field 'knd'"):
        mt.Metric(name="x", knd="rate")
    with pytest.raises(ValueError, match="must be registered first"):
        mt.register_metric(mt.Metric(name="x", depends=("nope",)))
    with pytest.raises(ValueError, match="summary key 'collision_rate' is taken"):
        mt.register_metric(mt.Metric(name="x", key="collision_rate"))
    with pytest.raises(ValueError, match="used by unsafe, success"):
        mt.unregister_metric("collision")
    with pytest.raises(ValueError, match="unknown metric 'nope'"):
        mt.get_metric("nope")
    assert tuple(mt.METRICS) == BUILTIN


def test_a_dependency_cycle_is_refused_and_replace_keeps_the_place():
    a = mt.register_metric(mt.Metric(name="a_", value=lambda s, d: 0.0))
    b = mt.register_metric(mt.Metric(name="b_", depends="a_", value=lambda s, d: d["a_"]))
    try:
        with pytest.raises(ValueError, match="cycle: a_ -> b_ -> a_"):
            mt.register_metric(mt.Metric(name="a_", depends=("b_",), value=lambda s, d: 0.0),
                               replace=True)
        assert mt.get_metric("a_") is a
        new = mt.register_metric(mt.Metric(name="a_", kind="rate", value=lambda s, d: 1.0),
                                 replace=True)
        assert tuple(mt.METRICS)[-2:] == ("a_", "b_") and mt.get_metric("a_") is new
        assert mt.get_metric("b_") is b
    finally:
        mt.unregister_metric("b_")
        mt.unregister_metric("a_")


def test_a_metric_of_the_wrong_shape_is_a_clear_error():
    bad = mt.Metric(name="bad", value=lambda s, d: np.zeros(7))
    tracked = mt.MetricSet(World(make_scenario("circle"), 2), [bad])
    with pytest.raises(ValueError, match=r"metric 'bad' gave values of shape \(7,\)"):
        tracked.rows()
    with pytest.raises(ValueError, match="depends on 'steps', which is not among"):
        mt.MetricSet(World(make_scenario("circle"), 2), [mt.get_metric("intervention_rate")])


def test_episode_values_and_the_max_kind():
    rows = [{"episode": 0, "agent": 0, "peak_torque_ratio": 0.2, "success": True},
            {"episode": 0, "agent": 1, "peak_torque_ratio": 0.5, "success": False},
            {"episode": 1, "agent": 0, "peak_torque_ratio": 0.1, "success": True},
            {"episode": 1, "agent": 1, "peak_torque_ratio": 0.3, "success": True}]
    assert mt.episode_values(rows, "peak_torque_ratio") == [0.5, 0.3]
    assert mt.episode_values(rows, "success") == [0.0, 1.0]
    s = summarise([0.5, 0.3, float("nan")], "max")
    assert s["worst"] == 0.5 and s["n"] == 2 and s["value"] == pytest.approx(0.4)
    with pytest.raises(ValueError, match="kind must be one of"):
        summarise([1.0], "median")


def test_the_readme_metric_example_runs_and_cleans_up():
    from tests.test_readme_examples import EXAMPLES

    code = EXAMPLES["docs/evaluation.md::metric"]
    assert "register_metric" in code and "run_episodes" in code
    exec(compile(code, "docs/evaluation.md <!-- example: metric -->", "exec"),
         {"__name__": "readme"})
    assert tuple(mt.METRICS) == BUILTIN


# --- 4. the arrival metrics -------------------------------------------------------------------
class _Track:
    """A stand-in world for the arrival metrics: B worlds of N vehicles whose front points are
    set by hand (``move``), their set-points ``goal`` fixed, time advancing by ``dt``."""

    def __init__(self, z, goal, dt=0.25):
        self.z, self.goal = np.array(z, float), np.array(goal, float)
        self.B, self.N = self.z.shape[:2]
        self.dt, self.t = dt, np.zeros(self.B)

    def front_points(self):
        return self.z

    def references(self):
        zero = np.zeros_like(self.goal)
        return self.goal, zero, zero

    def move(self, z, contact=None):
        """One step to front points ``z``: the step output the metrics read."""
        self.t = self.t + self.dt
        self.z = np.array(z, float)
        return {"tracking_error": np.linalg.norm(self.z - self.goal, axis=-1),
                "contact": np.zeros((self.B, self.N), bool) if contact is None else contact}


def _arrival_values(errors, contact_at=None, live_until=None, dt=0.25):
    """The arrival metrics of one stand-in world per row of ``errors`` ``(B, N, T + 1)``: the
    vehicles' tracking errors [m] at t = 0, dt, …, T·dt (along x from set-points at the origin);
    ``contact_at``: (b, i, step) of a contact; ``live_until[b]``: the last step world b runs."""
    errors = np.asarray(errors, float)
    B, N, T = errors.shape[0], errors.shape[1], errors.shape[2] - 1
    w = _Track(np.stack([errors[..., 0], np.zeros((B, N))], -1), np.zeros((B, N, 2)), dt)
    chosen = [mt.get_metric(n) for n in ("collision", *ARRIVAL)]
    tracked = mt.MetricSet(w, chosen)
    for k in range(1, T + 1):
        contact = np.zeros((B, N), bool)
        if contact_at is not None and contact_at[2] == k:
            contact[contact_at[0], contact_at[1]] = True
        out = w.move(np.stack([errors[..., k], np.zeros((B, N))], -1), contact)
        live = np.ones((B, 1), bool) if live_until is None else \
            (k <= np.asarray(live_until))[:, None]
        tracked.update(out, w, live)
    return tracked.values()


def test_arrival_is_being_at_the_reference_when_the_episode_ends():
    assert (mt.ARRIVAL_TOLERANCE, mt.ARRIVAL_HOLD) == (0.05, 1.0)
    far, near = 1.0, 0.01
    steps = 20  # 5 s at dt = 0.25 s; the hold is 4 samples apart
    rows = [
        [near] * (steps + 1),                       # at its set-point from t = 0
        [far] * 8 + [near] * (steps - 7),           # arrives at t = 2 s (the first sample)
        [near] * 12 + [far] * (steps - 11),         # arrived, then pushed off: not arrived
        [near] * 4 + [far] * 4 + [near] * (steps - 7),  # left once, back at 2 s for good
        [far] * 18 + [near] * 3,                    # below for the last 0.5 s < hold
        [far] * 16 + [near] * 5,                    # below for the last 1 s = hold: arrived
        [mt.ARRIVAL_TOLERANCE] * (steps + 1),       # at the tolerance: not below it
    ]
    v = _arrival_values([rows])
    want = [0.0, 2.0, math.nan, 2.0, math.nan, 4.0, math.nan]
    np.testing.assert_allclose(v["time_to_arrival"][0], want, atol=1e-12)
    assert v["arrival"][0].tolist() == [True, True, False, True, False, True, False]
    assert np.isnan(v["makespan"][0]).all()  # some vehicle did not arrive
    # a body in contact at the end never arrived (vehicle 0, at its set-point throughout)
    hit = _arrival_values([rows], contact_at=(0, 0, steps))
    assert hit["arrival"][0].tolist() == [False, True, False, True, False, True, False]


def test_an_episode_shorter_than_the_hold_arrives_nowhere_and_the_end_counts():
    near, far = 0.0, 1.0
    short = _arrival_values([[[near] * 4]])  # 0.75 s of a vehicle on its set-point
    assert not short["arrival"][0, 0] and math.isnan(short["makespan"][0, 0])
    # world 1 ends at step 8 (2 s, on its reference since 0): what follows does not count;
    # world 0 runs on and is pushed off at the end
    errs = [[[near] * 9 + [far] * 4], [[near] * 9 + [far] * 4]]
    v = _arrival_values(errs, live_until=[12, 8])
    assert v["arrival"][:, 0].tolist() == [False, True]
    assert v["time_to_arrival"][1, 0] == 0.0


def test_makespan_is_the_last_arrival_and_nan_without_one():
    near, far = 0.0, 1.0
    ok = [[far] * 4 + [near] * 17, [far] * 9 + [near] * 12, [near] * 21]  # arrive 1, 2.25, 0 s
    bad = [ok[0], ok[1], [far] * 21]
    v = _arrival_values([ok, bad])
    np.testing.assert_allclose(v["makespan"][0], [2.25] * 3)
    assert np.isnan(v["makespan"][1]).all()
    rows = [{"episode": b, "agent": i, **{n: v[n][b, i].item() for n in ARRIVAL}}
            for b in range(2) for i in range(3)]
    assert mt.episode_values(rows, "makespan")[0] == 2.25
    assert math.isnan(mt.episode_values(rows, "makespan")[1])
    assert mt.episode_values(rows, "arrival") == [1.0, 0.0]  # every vehicle
    assert mt.episode_values(rows, "time_to_arrival") == pytest.approx([3.25 / 3, 1.625])
    summary = mt.summarise_rows(rows, [mt.get_metric(n) for n in ("arrival", "makespan")])
    assert summary["arrival_rate"]["value"] == 0.5 and summary["arrival_rate"]["n"] == 2
    assert summary["makespan"] == summarise([2.25], "max")  # the NaN episode is left out
    assert summary["makespan"]["n"] == 1 and summary["makespan"]["worst"] == 2.25


def test_path_length_ratio_over_the_ideal_length():
    # vehicle 0: a detour of 4 + 3 + 4 m to a set-point 3 m away; vehicle 1: on its set-point
    w = _Track([[[0.0, 0.0], [5.0, 5.0]]], [[[3.0, 0.0], [5.0, 5.0]]])
    tracked = mt.MetricSet(w, [mt.get_metric("path_length_ratio")])
    for p in ([0.0, 2.0], [0.0, 4.0], [3.0, 4.0], [3.0, 0.0]):
        tracked.update(w.move([[p, [5.0, 5.0]]]), w, np.ones((1, 1), bool))
    ratio = tracked.values()["path_length_ratio"][0]
    assert ratio[0] == pytest.approx(11 / 3, abs=1e-12) and math.isnan(ratio[1])

    class Moving(_Track):  # a reference along x at 1 m/s, the vehicle 1 m behind on it
        def references(self):
            goal = np.stack([self.t[:, None] + np.zeros((self.B, self.N)),
                             np.zeros((self.B, self.N))], -1)
            return goal, np.zeros_like(goal), np.zeros_like(goal)

    w = Moving([[[-1.0, 0.0]]], np.zeros((1, 1, 2)), dt=0.5)
    tracked = mt.MetricSet(w, [mt.get_metric("path_length_ratio")])
    for k in range(1, 9):  # 4 s; the vehicle moves as the reference: path 4 m, ideal 1 + 4 m
        tracked.update(w.move([[[k * 0.5 - 1.0, 0.0]]]), w, np.ones((1, 1), bool))
    assert tracked.values()["path_length_ratio"][0, 0] == pytest.approx(4 / 5, abs=1e-12)


IROBOT = PRESETS["irobot-create"]


def _line(y: float, trip: float) -> AgentSpec:
    """A shielding vehicle at (−2, y) heading +x, its set-point ``trip`` [m] ahead of its front
    point."""
    return AgentSpec(params=IROBOT, reference=SetPoint((-2.0 + float(IROBOT.L) + trip, y)),
                     initial_state=(-2.0, y, 0.0, 0.0, 0.0), G=float(IROBOT.mu_bar),
                     kappa=6.0, shield=True, R=0.75)


def _rows(obstacles=(), trips=(0.5, 1.5, 3.0), shield=True, **kw):
    """Three vehicles on lines 2 m apart (never within R of each other), the last one's line
    through ``obstacles``; law (10), 30 s."""
    s = Scenario("lines", tuple(_line(2.0 - 2.0 * i, t) for i, t in enumerate(trips)),
                 tuple(obstacles), duration=30.0, arena=4.0)
    return ro.run_episodes(s, TrackingAgent(), shield=shield, episodes=1, seed=0, batch=1,
                           **kw)[0]


def test_arrival_in_rollouts_free_blocked_and_at_the_start():
    eta = float(IROBOT.eta)  # the front point's speed bound: nobody arrives sooner
    free = _rows()
    times = [r["time_to_arrival"] for r in free]
    assert all(r["arrival"] for r in free)
    for t, trip in zip(times, (0.5, 1.5, 3.0), strict=True):
        assert (trip - mt.ARRIVAL_TOLERANCE) / eta <= t < 30.0 - mt.ARRIVAL_HOLD
    assert times[0] < times[1] < times[2]
    assert all(r["makespan"] == max(times) for r in free)
    assert all(r["path_length_ratio"] == pytest.approx(1.0, abs=1e-3) for r in free)  # straight

    block = Obstacle((0.0, -2.0), 0.33)  # on the third vehicle's line
    blocked = _rows([block])
    assert [r["arrival"] for r in blocked] == [True, True, False]
    assert blocked[2]["deadlock"] and math.isnan(blocked[2]["time_to_arrival"])
    assert all(math.isnan(r["makespan"]) for r in blocked)
    assert blocked[2]["path_length_ratio"] < 0.6  # stopped in front of the disc
    # shield off: it hits the disc, which ends the episode; the vehicle that had arrived counts
    hit = _rows([block], shield=False)
    assert [r["collision"] for r in hit] == [False, False, True]
    assert [r["arrival"] for r in hit] == [True, False, False]

    # started at its set-point (the reference is its front point): arrived at t = 0, exactly
    # when the run lasts the hold
    at = _rows(trips=(0.0, 0.0, 0.0), max_steps=50)
    assert all(r["arrival"] and r["time_to_arrival"] == 0.0 for r in at)
    assert all(math.isnan(r["path_length_ratio"]) for r in at)  # nothing to travel
    assert not any(r["arrival"] for r in _rows(trips=(0.0, 0.0, 0.0), max_steps=49))
