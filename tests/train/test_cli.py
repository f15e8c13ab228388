"""The ``unicycle`` command: design reports, JSON, errors, help, demo."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from unicycle_env.train import cli, demo
from unicycle_env.train import design as design_cli

RAW = ["--m", "2.5", "--l", "0.26", "--rho", "0.032", "--J", "0.08", "--M", "0.333333",
       "--k", "8.23", "--R", "0.75", "--r-star", "0.443"]


def test_scenario_json_has_the_documented_keys(capsys):
    assert design_cli.main(["--scenario", "paper-example2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["vehicles"]) == 2
    v = doc["vehicles"][0]
    assert set(v["vehicle"]) == {"F", "tau_max", "L", "mu_bar", "eta", "v_max", "omega_max"}
    assert set(v["avoidance"]) == {"r", "r_eps", "r_bar", "h", "R", "Delta", "theta", "eps",
                                   "Gamma", "c", "K_a", "control_dt", "Delta_hold"}
    assert v["avoidance"]["control_dt"] == 0.02  # the envs' period by default
    assert {"hold_stability", "eq21_sampled"} <= set(v["certificate"]["conditions"])
    cert = v["certificate"]
    assert isinstance(cert["certified"], bool) and cert["suggestions"]
    assert all(set(c) >= {"holds", "margin"} for c in cert["conditions"].values())


def test_raw_parameters_with_paper_theta_reproduce_example1(capsys):
    assert design_cli.main(RAW + ["--noise", "0.2", "--theta", "0.04", "--eps", "0.01",
                                  "--json"]) == 0
    v = json.loads(capsys.readouterr().out)["vehicles"][0]
    assert v["avoidance"]["K_a"] == pytest.approx(0.341, abs=1e-3)
    assert v["certificate"]["certified"] is True


def test_automatic_design_and_report(capsys):
    assert design_cli.main(RAW + ["--delay", "0.5", "--other-speed", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "CERTIFIED by Theorem 4.1" in out and "eq21" in out


def test_neighbour_certificate_in_the_report_and_json(capsys):
    """Theorem M's certificate per design, m asked with --neighbours, a generator scenario with
    --option (identical vehicles share one report) and its densities."""
    argv = ["--scenario", "crossing", "--option", "n_agents=4", "--draws", "2"]
    assert design_cli.main(argv + ["--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["vehicles"]) == 1  # four identical vehicles, one design
    nb = doc["vehicles"][0]["neighbours"]
    assert nb["certified"] and nb["rule"] == "most_urgent"
    assert nb["most_sensed"] == {"moving/moving": 3}
    assert doc["density"]["starts"]["inside"] == 1.0
    assert design_cli.main(argv + ["--neighbours", "4", "--require-certified"]) == 1
    out = capsys.readouterr().out
    assert "NOT CERTIFIED by Theorem M" in out and "suggestion: R >=" in out
    assert design_cli.main(argv + ["--neighbours", "3", "--require-certified"]) == 0
    assert design_cli.main(argv + ["--rule", "normalised_sum", "--neighbours", "4",
                                   "--require-certified"]) == 1


def test_require_certified_exit_status(capsys):
    assert design_cli.main(["--scenario", "paper-experiment1", "--require-certified"]) == 1
    assert design_cli.main(["--scenario", "paper-example1", "--require-certified"]) == 0


@pytest.mark.parametrize("argv,match", [
    (["--m", "2.5"], "missing"),
    (RAW[:-4] + ["--R", "-1"], "R must be finite"),
    (RAW + ["--k", "3"], "sqrt\\(tau_max\\)"),
    (RAW + ["--theta", "0.04"], "both --theta and --eps"),
    (RAW + ["--noise", "0.5"], "infeasible"),
    (["--scenario", "paper-example1", "--m", "3"], "cannot be combined"),
    (RAW + ["--option", "n_agents=3"], "--option needs --scenario"),
    (["--scenario", "crossing", "--option", "n_agents=0"], "n_agents"),
    (["--scenario", "paper-example1", "--neighbours", "0"], "--neighbours"),
])
def test_invalid_input_is_one_line_and_exit_2(argv, match, capsys):
    assert design_cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: ")
    import re
    assert re.search(match, err), err


def test_help_documents_units(capsys):
    with pytest.raises(SystemExit) as exc:
        design_cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for unit in ("[kg]", "[m]", "[N m]", "[1/s]", "[s]", "[m/s]", "[rad]"):
        assert unit in out


def test_dispatcher(capsys):
    assert cli.main(["nope"]) == 2
    assert "unknown command" in capsys.readouterr().err
    assert cli.main(["--help"]) == 0
    assert "design" in capsys.readouterr().out
    assert cli.main(["design", "--scenario", "paper-example1"]) == 0


def test_console_script_installed():
    exe = Path(sys.executable).with_name("unicycle")
    if not exe.exists():
        pytest.skip("console script not installed in this interpreter's environment")
    res = subprocess.run([str(exe), "design", "--scenario", "paper-experiment3", "--json"],
                         capture_output=True, text=True, check=False, env={**os.environ})
    assert res.returncode == 0, res.stderr
    assert len(json.loads(res.stdout)["vehicles"]) == 2


def test_python_m_module():
    res = subprocess.run([sys.executable, "-m", "unicycle_env.train.design", "--scenario",
                          "paper-example1"],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "CERTIFIED" in res.stdout


@pytest.mark.e2e  # the demo's job
def test_demo_writes_results(tmp_path, capsys):
    assert demo.main(["--out", str(tmp_path), "--designs-only"]) == 0
    tmp_path = tmp_path / "design"
    doc = json.loads((tmp_path / "designs.json").read_text())
    assert doc["schema_version"] == 3 and len(doc["designs"]) == 8
    assert (tmp_path / "designs.png").stat().st_size > 10_000
    assert "paper-example1" in (tmp_path / "designs.md").read_text()
    assert len(list((tmp_path / "frames").glob("paper-*.png"))) == 5
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.e2e  # the whole bench, quick
def test_bench_smoke_writes_ratios(tmp_path, capsys):
    from unicycle_env.train import bench

    assert bench.main(["--quick", "--repeats", "1", "--skip-ppo", "--scale", "0.05",
                       "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    assert set(bench.RATIO_KEYS) == set(doc["ratios"])
    assert doc["ratios"]["single_vs_pendulum"] > 0
    assert "| single_vs_pendulum |" in (tmp_path / "bench.md").read_text()
    cold = doc["results"]["cold_start"]["second"]  # a second fresh process compiles nothing
    assert cold["compiled"] == 0 and cold["first_step_s"] > 0
    assert "Cold start:" in (tmp_path / "bench.md").read_text()


@pytest.mark.e2e  # four short PPO runs
def test_bench_ppo_item_measures_the_free_env_ceiling():
    """Item 6 times PPO on a free env with Tracking-v0's spaces beside ours and Pendulum's, and
    its two ratios are those fps' quotients (the ceiling of ppo_fps_vs_pendulum, our env's
    share of the run)."""
    pytest.importorskip("stable_baselines3")
    from unicycle_env.train import bench

    lines: list[str] = []
    res = bench._ppo(256, 1, lines.append)
    fps = {k: v["median"] for k, v in res["fps"].items()}
    assert set(fps) == {"ours", "pendulum", "ours_native", "free"} and min(fps.values()) > 0
    assert res["ceiling_ratio"] == pytest.approx(fps["free"] / fps["pendulum"])
    assert res["env_share"] == pytest.approx(1.0 - fps["ours"] / fps["free"])
    assert "a free env with our spaces" in lines[-1]


def test_bench_warns_on_a_loaded_machine(monkeypatch):
    """Other processes keeping cores busy give the warning line (a reviewer measured a
    B = 1024 step 13x slower with one core taken), an idle machine none; /proc/stat is read
    while the bench sleeps."""
    from unicycle_env.train import bench

    assert "keep 1.9 cores busy" in bench._load_warning(1.9)
    assert "OMP_WAIT_POLICY=passive" in bench._load_warning(1.0)
    assert bench._load_warning(0.3) == ""
    busy = bench._busy_cores(0.05)
    assert busy is None or 0.0 <= busy <= (__import__("os").cpu_count() or 1) + 1e-9


BAD = [
    ("design", ["--m", "-1", "--l", "0.26", "--rho", "0.032", "--J", "0.08", "--M", "0.3",
                "--k", "8.23", "--R", "0.75", "--r-star", "0.443"], "VehicleParams.m"),
    ("design", ["--scenario", "nowhere"], "nowhere"),
    ("eval", ["--scenario", "nowhere"], "--scenario"),
    ("eval", ["--episodes", "0"], "--episodes"),
    ("eval", ["--policy", "no/such/run"], "policy"),
    ("eval", ["--option", "n_agents=3"], "n_agents"),
    ("eval", ["--control-dt", "1e-300"], "MAX_EPISODE_STEPS"),
    ("eval", ["--control-dt", "5e-324"], "MAX_EPISODE_STEPS"),
    ("eval", ["--max-steps", "100000000"], "MAX_EPISODE_STEPS"),
    ("eval", ["--scenario", "crossing", "--option", "n_agents=3", "--option", "n_agents=4"],
     "'n_agents' is given twice"),
    ("compare", ["--scenarios", "crossing", "--option", "radius=2", "--option", "radius=3"],
     "given twice"),
    ("train", ["--hp", "gamma=0.9", "--hp", "gamma=0.8"],
     "'gamma' is given twice"),
    ("reproduce", ["--scenarios", "nowhere"], "nowhere"),
    ("bench", ["--repeats", "x"], "--repeats"),
    ("demo", ["--bogus"], "--bogus"),
    ("train", ["--algo", "dqn"], "--algo"),
    ("train", ["--n-envs", "0"], "--n-envs"),
    ("compare", ["--scenarios", "nowhere"], "nowhere"),
    ("compare", ["--policies", "tracking,tracking"], "twice"),
    ("certify", ["--episodes", "0"], "--episodes"),
    ("certify", ["--duration", "nan"], "--duration"),
    ("certify", ["--adversary-horizon", "-1"], "--adversary-horizon"),
    ("certify", ["--adversary-sensing", "random"], "--adversary-sensing"),
    ("certify", ["--adversarial", "--adversary-horizon", "0.01"], "longest control period"),
]


@pytest.mark.parametrize("command,args,needle", BAD)
def test_every_cli_fails_with_one_line(command, args, needle, capsys, tmp_path):
    try:
        code = cli.main([command, *args, "--out", str(tmp_path / "o")]
                        if command not in ("design",) else [command, *args])
    except SystemExit as exc:  # argparse
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and needle in err, err
