"""unicycle certify: the random certified families, the report, resuming."""

import json

import numpy as np
import pytest

from unicycle_env.safety.avoidance import RULES
from unicycle_env.safety.design import agent_designs, max_control_dt
from unicycle_env.train import certify as cf
from unicycle_env.train._args import INTERRUPTED
from unicycle_env.train.stats import wilson

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes


@pytest.mark.parametrize("kind", ["static", "mover"])
def test_inside_families_are_certified_and_start_outside_detection(kind):
    rng = np.random.default_rng(3)
    family, _ = cf.random_family(rng, kind)
    assert family.assumed == family.sensing
    assert cf.MIN_CONTROL_DT <= family.control_dt <= float(max_control_dt(family.vehicle))
    for seed in range(5):
        ep = family.sample(np.random.default_rng(seed))
        designs = agent_designs(ep, family.control_dt)[0]
        assert all(d.certificate.certified for d in designs.values())
        assert all("eq21_sampled" in d.certificate.conditions for d in designs.values())
        a = ep.agents[0]
        z0 = np.asarray(a.reference(0.0)[0])
        x = np.asarray(a.initial_state)
        front = x[:2] + float(a.params.L) * np.array([np.cos(x[2]), np.sin(x[2])])
        np.testing.assert_allclose(front, z0, atol=1e-12)  # starts on its reference
        centres = [np.asarray(o.center) for o in ep.obstacles]
        centres += [np.asarray(m.path(0.0)[0]) for m in ep.movers]
        assert min(np.linalg.norm(c - z0) for c in centres) > a.R
        if kind == "static":
            assert np.linalg.norm(centres[0] - centres[1]) >= 2 * a.R
        else:
            assert ep.movers[0].speed_bound < float(a.params.eta)


@pytest.mark.parametrize("m", cf.NEIGHBOURS)
@pytest.mark.parametrize("kind", cf.SEVERAL)
def test_several_neighbour_families_keep_theorem_m_spacing_within_r(kind, m):
    """The m entities lie on an m-gon spaced beyond D (condition (S) by the spacing lemma),
    within R of its centre (all sensed there at once), and start outside detection."""
    from unicycle_env.safety.neighbours import neighbour_certificate

    family, _ = cf.random_family(np.random.default_rng([m, 7]), kind, neighbours=m)
    for seed in range(3):
        ep = family.sample(np.random.default_rng(seed))
        designs = agent_designs(ep, family.control_dt)[0]
        assert all(d.certificate.certified for d in designs.values())
        D = max(neighbour_certificate(designs).separation.values())
        assert D == pytest.approx(family.spacing)
        inner = [np.asarray(o.center) for o in ep.obstacles]
        inner += [np.asarray(mv.path(np.array([0.0]))[0]).reshape(2) for mv in ep.movers]
        if kind == "converging":  # at the inner end of their rays: the m-gon
            inner = [np.asarray(mv.path(np.linspace(0, 400, 40001))[0]) for mv in ep.movers]
            centre = np.mean([p[np.argmin(np.linalg.norm(p - p.mean(0), axis=1))]
                              for p in inner], axis=0)
            inner = [p[np.argmin(np.linalg.norm(p - centre, axis=1))] for p in inner]
        pts = np.array(inner)
        assert len(pts) == m
        gaps = np.linalg.norm(pts[:, None] - pts[None], axis=-1)[np.triu_indices(m, 1)]
        assert gaps.min() > 1.01 * D
        assert np.linalg.norm(pts - pts.mean(0), axis=1).max() < ep.agents[0].R
        assert all(mv.speed_bound < float(family.vehicle.eta) for mv in ep.movers)


def test_the_several_neighbour_campaign_reports_each_m(tmp_path):
    assert cf.main(["--episodes", "2", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "12", "--duration", "40", "--quiet",
                    "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "certify.json").read_text())
    rows = {r["neighbours"]: r for r in res["neighbours"]}
    assert sorted(rows) == list(cf.NEIGHBOURS)
    for r in rows.values():
        assert r["episodes"] == 12 and r["violations"] == 0 and r["uncertified_time"] == 0.0
        assert r["kinds"] == sorted(cf.SEVERAL) and r["most_sensed"] >= 2
    assert "Several entities met at once" in (tmp_path / "certify.md").read_text()


def test_the_swarm_campaign_judges_each_vehicle_never_flagged(tmp_path):
    """--goals-episodes: goals at the default density in units of GOALS_UNIT episodes; every
    count adds up against the rows of the same episodes played again by run_episodes."""
    n_ep = cf.GOALS_UNIT + 1  # two units, the second of one episode
    assert cf.main(["--episodes", "1", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0", "--goals-episodes", str(n_ep),
                    "--goals-agents", "8", "--quiet", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "certify.json").read_text())
    (row,) = res["goals"]
    assert row["agents"] == 8 and row["episodes"] == n_ep and row["vehicles"] == 8 * n_ep
    assert row["unflagged_violations"] == row["inside_violations"] == 0
    assert row["episodes_unflagged_ci95"][0] == 0.0 and row["most_sensed"] >= 2
    assert row["episodes_with_shield_action"] > 0
    units = json.loads((tmp_path / "checkpoint.json").read_text())["units"]
    assert [units[f"goals_8/{t}"]["episodes"] for t in range(2)] == [cf.GOALS_UNIT, 1]
    _check_goals_unit(units["goals_8/1"], "avoidance")
    assert "The swarm: goals" in (tmp_path / "certify.md").read_text()


def _check_goals_unit(unit, shield):
    """Unit 1 of ``goals_8`` played again: its counts from the rows, by their definitions."""
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.train.evaluate import make_policy
    from unicycle_env.train.rollout import run_episodes

    family = make_scenario("goals", n_agents=8)
    seed = int(np.random.SeedSequence([0, 1008, 1, 1]).generate_state(1)[0])
    rows, _ = run_episodes(family, make_policy("tracking", family), shield=shield,
                           episodes=unit["episodes"], seed=seed, batch=unit["episodes"],
                           rule="most_urgent")
    never = [r for r in rows if r["uncertified_time"] == 0]
    assert unit["vehicles"] == len(rows)
    assert unit["inside_vehicles"] == len(never)
    assert unit["inside_violations"] == sum(r["violation"] for r in never)
    assert unit["violating_vehicles"] == sum(r["violation"] for r in rows)
    assert unit["unflagged_violations"] == sum(r["unflagged_violation"] for r in rows)
    assert unit["inside_min_margin"] == min(r["min_margin"] for r in never)
    return rows


def test_the_swarm_campaign_splits_flagged_from_never_flagged_vehicles(tmp_path):
    """Without a filter every period with something sensed is flagged: most vehicles are, and
    violate; the few never flagged are counted apart, and the report says why."""
    assert cf.main(["--episodes", "1", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0", "--goals-episodes", str(cf.GOALS_UNIT + 2),
                    "--goals-agents", "8", "--shield", "none", "--quiet",
                    "--out", str(tmp_path)]) == 0
    (row,) = json.loads((tmp_path / "certify.json").read_text())["goals"]
    assert 0 < row["inside_vehicles"] < row["vehicles"]
    assert row["violating_vehicles"] > 0 and row["uncertified_time"] > 0
    units = json.loads((tmp_path / "checkpoint.json").read_text())["units"]
    rows = _check_goals_unit(units["goals_8/1"], "none")
    assert any(r["uncertified_time"] > 0 for r in rows) and any(r["violation"] for r in rows)
    assert "never sensed anything" in (tmp_path / "certify.md").read_text()


def test_the_filter_comparison_carries_the_swarm(tmp_path):
    out = tmp_path / "filters"
    assert cf.main(["--episodes", "1", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0", "--goals-episodes", "2", "--goals-agents", "8",
                    "--shield", "avoidance,none", "--quiet", "--out", str(out)]) == 0
    rows = json.loads((out / "filters.json").read_text())["filters"]
    for r in rows:
        (g,) = r["goals"]
        sub = json.loads((out / r["shield"] / "certify.json").read_text())["goals"][0]
        assert g == {k: sub[k] for k in g} and g["agents"] == 8 and g["episodes"] == 2
    assert rows[1]["goals"][0]["violating_vehicles"] > rows[0]["goals"][0]["violating_vehicles"]
    assert "The swarm (goals" in (out / "filters.md").read_text()


def test_the_swarm_campaign_checks_its_n_before_any_work_and_is_not_recorded_when_off(
        tmp_path, capsys):
    out = tmp_path / "big"
    assert cf.main(["--episodes", "1", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0", "--goals-episodes", "1", "--goals-agents",
                    "5000", "--quiet", "--out", str(out)]) == 2
    assert "--goals-agents" in capsys.readouterr().err
    assert not (out / "checkpoint.json").exists()
    off = tmp_path / "off"
    assert cf.main(["--episodes", "1", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0", "--duration", "2", "--quiet",
                    "--out", str(off)]) == 0
    args = json.loads((off / "certify.json").read_text())["args"]
    assert "goals_episodes" not in args and "goals_agents" not in args  # older runs resume


def test_outside_cases_perturb_only_what_they_say():
    base, _ = cf.random_family(np.random.default_rng(5), "mover")
    under = cf._perturb(base, "delta_under_50", None)
    v = base.mover_speed
    assert under.assumed.error_bound(v) == pytest.approx(0.5 * base.sensing.error_bound(v))
    assert under.sensing == base.sensing
    fast = cf._perturb(base, "fast_mover", None)
    assert fast.mover_speed == pytest.approx(1.5 * float(base.vehicle.eta))
    assert fast.design_speed < float(base.vehicle.eta) < fast.mover_speed
    drop = cf._perturb(base, "dropouts", None)
    assert drop.sensing.dropout_prob == 0.5 and drop.assumed.dropout_prob == 0.0


def test_wilson_ends_are_exact():
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0
    lo, hi = wilson(3, 10)
    assert 0 < lo < 0.3 < hi < 1


def test_small_run_report_and_resume(tmp_path, interrupt_call):
    common = ["--episodes", "6", "--vehicles", "2", "--outside-episodes", "0",
              "--neighbour-episodes", "0", "--quiet",
              "--duration", "5"]
    ref = tmp_path / "ref"
    assert cf.main(common + ["--out", str(ref)]) == 0
    doc = json.loads((ref / "certify.json").read_text())
    inside = doc["inside"]
    for key in ("episodes", "violations", "collisions", "min_margin", "peak_torque_ratio"):
        assert key in inside
    assert inside["episodes"] == 6 and doc["outside"] == []
    assert "smallest margin" in (ref / "certify.md").read_text()
    assert (ref / "certify.png").read_bytes()[:4] == b"\x89PNG"

    cut = tmp_path / "cut"
    calls = interrupt_call(cf, "_run_unit")
    assert cf.main(common + ["--out", str(cut)]) == INTERRUPTED
    assert len(json.loads((cut / "checkpoint.json").read_text())["units"]) == 1
    calls["n"] = 10
    assert cf.main(common + ["--out", str(cut)]) == 0
    assert calls["n"] == 11  # only the missing unit ran
    a = json.loads((ref / "certify.json").read_text())
    b = json.loads((cut / "certify.json").read_text())
    assert a == b


def test_outside_case_table(tmp_path):
    out = tmp_path / "o"
    assert cf.main(["--episodes", "2", "--vehicles", "2", "--outside-episodes", "5",
                    "--neighbour-episodes", "0",
                    "--duration", "1", "--quiet", "--out", str(out)]) == 0
    doc = json.loads((out / "certify.json").read_text())
    cases = [o["case"] for o in doc["outside"]]
    assert cases == [c for c in cf.CASES if c != "inside" and not c.startswith("neighbours_")]
    for o in doc["outside"]:
        assert o["episodes"] == 5 and 0 <= o["violation_rate"] <= 1
        assert set(o["ci95"]) == {"violation", "collision"}


def test_bad_options(capsys):
    assert cf.main(["--episodes", "0", "--quiet"]) == 2
    assert "--episodes must be >= 1" in capsys.readouterr().err
    assert cf.main(["--episodes", "3", "--vehicles", "5", "--quiet"]) == 2
    assert "--vehicles" in capsys.readouterr().err


def test_corrupted_or_foreign_checkpoint_is_a_clear_error(tmp_path, capsys):
    out = tmp_path / "c"
    out.mkdir()
    (out / "checkpoint.json").write_text("{not json")
    assert cf.main(["--episodes", "2", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0",
                    "--quiet", "--out", str(out)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    (out / "checkpoint.json").write_text(json.dumps({"schema_version": 99, "units": {}}))
    assert cf.main(["--episodes", "2", "--vehicles", "1", "--outside-episodes", "0",
                    "--neighbour-episodes", "0",
                    "--quiet", "--out", str(out)]) == 2
    assert "schema version 99" in capsys.readouterr().err


def test_control_period_and_rule_sweeps_and_adversary_in_the_report(tmp_path):
    """certify reports the control periods it sampled (by k·dt), every composition rule on
    crossing N = 3 … 8, and with --adversarial the adversary's smallest margins."""
    out = tmp_path / "c"
    assert cf.main(["--episodes", "4", "--vehicles", "4", "--outside-episodes", "2",
                    "--neighbour-episodes", "0", "--quiet",
                    "--duration", "4", "--adversarial", "--adversary-population", "4",
                    "--adversary-iterations", "1", "--adversary-horizon", "2",
                    "--adversary-sensing", "searched", "--out", str(out)]) == 0
    doc = json.loads((out / "certify.json").read_text())
    lo, hi = doc["inside"]["control_dt"]
    assert cf.MIN_CONTROL_DT <= lo <= hi
    assert sum(b["episodes"] for b in doc["inside"]["by_period"]) == doc["inside"]["episodes"]
    assert all(0 <= b["k_control_dt"][0] < b["k_control_dt"][1] <= 1
               for b in doc["inside"]["by_period"])
    assert [r["rule"] for r in doc["rules"]] == list(RULES)
    assert all(set(r["crossing"]) == {str(n) for n in cf.CROSSING_N} for r in doc["rules"])
    beyond, = [o for o in doc["outside"] if o["case"] == "period_beyond"]
    assert beyond["episodes"] > 0 and beyond["by_period"]
    adv = doc["adversarial"]
    assert len(adv) == len(cf.adversarial_cases(0))
    assert all("min_margin" in a and a["episodes"] > 0 and a["horizon"] == 2.0 for a in adv)
    assert all(a["sensing"] == "searched" and len(a["best_angles"]) > 0 for a in adv)
    md = (out / "certify.md").read_text()
    assert "Composition rules" in md and "Cross-entropy adversary" in md and "k·control_dt" in md
    assert "sensing errors (their directions searched per neighbour; horizon 2 s per episode)" in md
