"""The paper's scenarios with and without the shield; eval and reproduce end to end."""

import csv
import json

import numpy as np
import pytest

from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.scenarios import PAPER_SCENARIOS, make_scenario
from unicycle_env.train import evaluate as ev
from unicycle_env.train import reproduce as rp
from unicycle_env.train.rollout import run_episodes

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes


@pytest.fixture(scope="module")
def shielded():
    return {name: rp.reproduce_scenario(name) for name in PAPER_SCENARIOS}


@pytest.mark.parametrize("name", list(PAPER_SCENARIOS))
def test_shield_keeps_every_paper_scenario_out_of_the_avoidance_region(shielded, name):
    summary, rec, world = shielded[name]
    assert summary["duration"] == pytest.approx(make_scenario(name).duration)
    assert not summary["entered_avoidance_region"]
    assert summary["min_distance"] > summary["r"]
    assert summary["peak_torque_ratio"] <= 1.0
    assert not summary["collision"]


def test_example1_returns_to_its_circle_once_the_obstacle_is_out_of_range(shielded):
    summary, rec, _ = shielded["paper-example1"]
    assert len(summary["error_after_free_stretches"]) >= 2  # several conflicts resolved
    assert max(summary["error_after_free_stretches"]) < 0.01
    # Its 180 s end inside the fifth encounter (173-187 s); 210 s cover the return.
    longer, _, _ = rp.reproduce_scenario("paper-example1", duration=210.0)
    assert longer["tracking_claim_holds"] and 187.0 < longer["converged_at"] < 210.0


ENDS_IN_CONFLICT = {"paper-example1"}
"""Paper scenarios whose horizon cuts a conflict: Example 1's 180 s, its fifth encounter."""


@pytest.mark.parametrize("name", list(PAPER_SCENARIOS))
def test_every_paper_scenario_converges_within_its_horizon(shielded, name):
    """The tracking claim holds at the scenarios' own horizons where they end outside conflict
    (Example 2 runs 600 s, past its third conflict; Experiment 3 starts off the diagonal)."""
    summary, rec, _ = shielded[name]
    if name in ENDS_IN_CONFLICT:
        assert summary["ends_in_conflict"] and not summary["tracking_claim_holds"]
        return
    assert summary["tracking_claim_holds"] and not summary["ends_in_conflict"]
    t = summary["converged_at"]
    assert t is not None and t < summary["duration"]
    err = rec.arrays()["error"].max(axis=1)
    times = rec.arrays()["t"]
    assert np.all(err[times >= t] < summary["convergence_tolerance"])
    assert err[times < t][-1] >= summary["convergence_tolerance"]


@pytest.mark.parametrize("duration,why", [(180.0, "cut inside the fifth encounter"),
                                          (195.0, "apart, but not yet back on the circle")])
def test_the_tracking_claim_is_never_judged_vacuously(duration, why):
    """Example 1 cut at the horizon inside a conflict (173-187 s), or 8 s after it with the
    error still 0.3 m: every free stretch of 20 s before ended below 1 cm, which alone judged
    the claim true; the honest judgement also checks the end of the run."""
    summary, _, _ = rp.reproduce_scenario("paper-example1", duration=duration)
    assert all(e < 0.01 for e in summary["error_after_free_stretches"])  # the old test passes
    assert not summary["tracking_claim_holds"], why
    assert summary["converged_at"] is None
    assert summary["ends_in_conflict"] == (duration == 180.0)


@pytest.mark.parametrize("name", list(PAPER_SCENARIOS))
def test_without_the_shield_the_references_conflict(name):
    scenario = make_scenario(name)
    rows, _ = run_episodes(scenario, TrackingAgent(), shield=False, episodes=1, seed=0, batch=1)
    assert any(r["violation"] or r["collision"] for r in rows)


def test_reproduce_cli_end_to_end(tmp_path, capsys):
    assert rp.main(["--out", str(tmp_path), "--scenarios", "paper-example1,paper-experiment3",
                    "--duration", "12", "--quiet"]) == 0
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["schema_version"] == 3
    s = doc["scenarios"]["paper-experiment3"]
    for key in ("min_distance", "r", "entered_avoidance_region", "peak_torque_ratio",
                "final_tracking_error", "heading_settled", "certificate"):
        assert key in s
    assert s["heading_settled"] is not None
    assert doc["scenarios"]["paper-example1"]["heading_settled"] is None
    for kind in ("trajectories", "distances", "tracking", "torques"):
        assert (tmp_path / f"paper-example1_{kind}.png").stat().st_size > 5000
    report = (tmp_path / "report.md").read_text()
    assert "paper-experiment3" in report and "safety holds" in report
    assert rp.main(["--out", str(tmp_path), "--scenarios", "nope"]) == 2


def test_reproduce_with_another_filter(tmp_path, capsys):
    """--shield runs the paper's scenarios with another filter: the summary records it, the
    report and the figures' titles name it, and the run differs from the paper's law's."""
    out = tmp_path / "cbf"
    assert rp.main(["--out", str(out), "--scenarios", "paper-example1", "--duration", "60",
                    "--shield", "cbf-qp-robust", "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())["scenarios"]["paper-example1"]
    assert s["shield"] == "cbf-qp-robust" and s["safety_claim_holds"]
    assert "'cbf-qp-robust'" in (out / "report.md").read_text()
    paper, _, _ = rp.reproduce_scenario("paper-example1", duration=60)
    assert paper["shield"] == "avoidance" and paper["min_distance"] != s["min_distance"]
    capsys.readouterr()
    assert rp.main(["--out", str(tmp_path / "bad"), "--shield", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_eval_cli_end_to_end_and_keys(tmp_path, capsys):
    out = tmp_path / "ev"
    assert ev.main(["--scenario", "paper-example1", "--episodes", "3", "--batch", "2",
                    "--max-steps", "400", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "summary.json").read_text())
    assert [r["shield"] for r in doc["runs"]] == ["avoidance", "none"]
    keys = {"collision_rate", "avoidance_violation_rate", "min_distance_margin",
            "tracking_rmse", "intervention_rate", "peak_torque_ratio", "deadlock_rate",
            "success_rate"}
    for run in doc["runs"]:
        assert keys <= set(run) and run["episodes"] == 3
        for k in keys:
            lo, hi = run[k]["ci95"]
            assert lo <= run[k]["value"] + 1e-12 and run[k]["value"] <= hi + 1e-12
    with (out / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 3  # 2 runs x 3 episodes x 1 vehicle
    assert (out / "summary.png").exists() and "| tracking |" in (out / "summary.md").read_text()
    assert ev.main(["--policy", "nothing-here", "--out", str(out)]) == 2


def test_eval_resumes_without_losing_or_double_counting(tmp_path, monkeypatch,
                                                        interrupt_call):
    common = ["--scenario", "clutter", "--episodes", "4", "--batch", "2", "--max-steps", "150",
              "--shield", "on", "--quiet", "--seed", "3"]
    ref = tmp_path / "ref"
    assert ev.main(common + ["--out", str(ref)]) == 0
    cut = tmp_path / "cut"
    import unicycle_env.train.rollout as ro

    real = ro._play
    interrupt_call(ro, "_play")
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(ev.parse_into(ev.EvalArgs, ev.build_parser(), common + ["--out", str(cut)]))
    ckpt = json.loads((cut / "checkpoint.json").read_text())
    assert ckpt["runs"]["avoidance"]["batches"] == [0]  # the finished batches
    monkeypatch.setattr(ro, "_play", real)
    assert ev.main(common + ["--out", str(cut)]) == 0
    assert (cut / "episodes.csv").read_text() == (ref / "episodes.csv").read_text()


def test_random_and_zero_policies_evaluate(tmp_path):
    for policy in ("zero", "random"):
        out = tmp_path / policy
        assert ev.main(["--policy", policy, "--scenario", "circle", "--episodes", "2",
                        "--max-steps", "100", "--out", str(out), "--shield", "on",
                        "--quiet"]) == 0
        assert np.isfinite(json.loads((out / "summary.json").read_text())["runs"][0]
                           ["tracking_rmse"]["value"])


def test_eval_of_a_trained_sb3_model_path(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium as gym

    import unicycle_env  # noqa: F401

    model = sb3.PPO("MlpPolicy", gym.make("unicycle_env/Tracking-v0", scenario="circle"),
                    n_steps=64, batch_size=32, seed=0, device="cpu")
    model.learn(64)
    path = tmp_path / "ppo.zip"
    model.save(path)
    out = tmp_path / "ev"
    assert ev.main(["--policy", str(path), "--scenario", "circle", "--episodes", "2",
                    "--max-steps", "50", "--shield", "on", "--out", str(out), "--quiet"]) == 0
    run = json.loads((out / "summary.json").read_text())["runs"][0]
    assert run["policy"] == str(path) and run["episodes"] == 2
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"not a zip")
    assert ev.main(["--policy", str(bad), "--scenario", "circle", "--out", str(out)]) == 2


def test_every_subcommand_has_a_module_form():
    import subprocess
    import sys

    from unicycle_env.train.cli import COMMANDS

    for name, (module, _) in COMMANDS.items():
        assert module == f"unicycle_env.train.{name}"
        res = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                             text=True, check=False)
        assert res.returncode == 0 and "usage" in res.stdout, (name, res.stderr)
