"""A filter in one file, run through every command with ``--plugin FILE --shield ...``: the
results name it and change with it (with numba installed the filter still runs, in numpy)."""

from __future__ import annotations

import csv
import json
import sys
import textwrap
from pathlib import Path

import pytest

from unicycle_env.safety import filter_names, unregister_filter
from unicycle_env.train.plugins import load_plugins, parse_shields

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes

PLUGIN = textwrap.dedent('''
    import numpy as np
    from unicycle_env.safety import SafetyFilter, register_filter

    @register_filter("freeze_cli")
    class FreezeCLI(SafetyFilter):
        """Brake (u = -k z_dot) whenever anything is sensed."""
        diagnostics = ("n_sensed",)

        def filter(self, inputs):
            near = inputs.sensed.any(axis=-1) & inputs.on
            u = np.where(near[..., None], -inputs.k[:, None] * inputs.z_dot, inputs.u_nominal)
            return u, {"active": near, "n_sensed": inputs.sensed.sum(axis=-1)}
''')


@pytest.fixture
def plugin(tmp_path):
    path = tmp_path / "freeze_cli.py"
    path.write_text(PLUGIN)
    yield str(path)
    if "freeze_cli" in filter_names():
        unregister_filter("freeze_cli")
    for key in [k for k, m in sys.modules.items()
                if k.startswith("unicycle_plugin_") and getattr(m, "__file__", "") == str(path)]:
        del sys.modules[key]


def test_parse_shields_and_plugin_errors(plugin, tmp_path):
    assert parse_shields("both") == ["avoidance", "none"]
    assert parse_shields("on,off,avoidance") == ["avoidance", "none"]
    with pytest.raises(ValueError, match="unknown safety filter.*freeze_cli"):
        parse_shields("freeze_cli")
    load_plugins([plugin])
    assert parse_shields("none,freeze_cli") == ["none", "freeze_cli"]
    with pytest.raises(ValueError, match="one filter here"):
        parse_shields("none,freeze_cli", single=True)
    with pytest.raises(ValueError, match="no such file"):
        load_plugins([str(tmp_path / "missing.py")])
    with pytest.raises(ValueError, match="no module of that name"):
        load_plugins(["no_such_module_xyz"])
    (tmp_path / "filters").write_text("x = 1\n")  # a file, but not a .py one
    with pytest.raises(ValueError, match="not a Python file"):
        load_plugins([str(tmp_path / "filters")])


def test_eval_and_compare_run_a_plugin_filter(plugin, tmp_path):
    from unicycle_env.train import compare, evaluate

    out = tmp_path / "eval"
    assert evaluate.main(["--plugin", plugin, "--shield", "none,avoidance,freeze_cli",
                          "--scenario", "clutter", "--episodes", "2", "--max-steps", "600",
                          "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    runs = {r["shield"]: r for r in summary["runs"]}
    assert list(runs) == ["none", "avoidance", "freeze_cli"]
    assert runs["none"]["intervention_rate"]["value"] == 0
    assert runs["freeze_cli"]["intervention_rate"]["value"] > 0
    # Freeze stops the vehicle at the first obstacle it senses: it falls behind its reference.
    assert runs["freeze_cli"]["return"]["value"] < runs["avoidance"]["return"]["value"] - 1.0
    with open(out / "episodes.csv") as f:
        assert {row["shield"] for row in csv.DictReader(f)} == set(runs)

    cmp_out = tmp_path / "cmp"
    assert compare.main(["--plugin", plugin, "--policies", "tracking", "--scenarios", "clutter",
                         "--shield", "avoidance,freeze_cli", "--episodes", "1", "--max-steps",
                         "300", "--quiet", "--out", str(cmp_out)]) == 0
    with open(cmp_out / "compare.csv") as f:
        assert {row["shield"] for row in csv.DictReader(f)} == {"avoidance", "freeze_cli"}
    assert (cmp_out / "intervention.png").stat().st_size > 0


def test_an_unknown_filter_is_one_line_before_any_work(tmp_path, capsys):
    from unicycle_env.train import evaluate

    code = evaluate.main(["--shield", "avoidance,nope", "--quiet", "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "nope" in err and "registered" in err
    assert not (tmp_path / "e").exists()


def test_certify_compares_filters_on_the_same_episodes(plugin, tmp_path):
    from unicycle_env.train import certify

    out = tmp_path / "cert"
    assert certify.main(["--plugin", plugin, "--shield", "avoidance,freeze_cli", "--episodes",
                         "4", "--vehicles", "2", "--outside-episodes", "0",
                         "--neighbour-episodes", "0", "--duration", "20",
                         "--quiet", "--out", str(out)]) == 0
    doc = json.loads((out / "filters.json").read_text())
    assert [r["shield"] for r in doc["filters"]] == ["avoidance", "freeze_cli"]
    assert all(r["episodes"] == 4 for r in doc["filters"])
    for name in ("avoidance", "freeze_cli"):
        sub = json.loads((out / name / "certify.json").read_text())
        assert sub["shield"] == name and sub["options"]["shield"] == name
    assert "freeze_cli" in (out / "filters.md").read_text()


@pytest.mark.slow
def test_train_through_a_plugin_filter(plugin, tmp_path):
    from unicycle_env.train import train as train_cli

    out = tmp_path / "run"
    assert train_cli.main(["--plugin", plugin, "--shield", "freeze_cli", "--env", "clutter",
                           "--timesteps", "64", "--n-envs", "1", "--quiet", "--out",
                           str(out)]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["shield"] == "freeze_cli" and run["trained_through_shield"] is True


EXTENSIONS = textwrap.dedent('''
    import dataclasses

    import numpy as np
    from unicycle_env.train.metrics import Metric, register_metric
    from unicycle_env.params import PRESETS
    from unicycle_env.scenarios import (AgentSpec, Obstacle, Scenario, register_scenario,
                                        scenario_option)
    from unicycle_env.trajectories import Circle

    @register_scenario("ring_cli")
    @dataclasses.dataclass(frozen=True)
    class RingCLI:
        """One shielding vehicle on a circle with an obstacle on it."""
        radius: float = scenario_option(1.0, "m", "circle radius")

        def sample(self, rng):
            robot = AgentSpec(PRESETS["irobot-create"], Circle(self.radius, 0.08),
                              initial_state=(self.radius, 0.0, 1.57, 0.0, 0.0), G=0.7,
                              shield=True, R=0.75)
            at = (self.radius * np.cos(0.9), self.radius * np.sin(0.9))  # ahead, out of R
            return Scenario("ring_cli", (robot,), (Obstacle(at, 0.3),),
                            duration=30.0, arena=self.radius + 1.5)

        def bounds(self):
            return self.sample(None).bounds()

    @register_metric
    class NearSteps(Metric):
        name, kind, label, unit, table = "near_steps_cli", "mean", "near steps", "-", True
        doc = "control periods with something sensed"
        def start(self, w): return {"n": np.zeros((w.B, w.N))}
        def update(self, s, out, w, live): s["n"] += w.sensed.any(axis=-1) & live
        def value(self, s, deps): return s["n"]
''')


@pytest.fixture
def extensions(tmp_path):
    from unicycle_env.scenarios import unregister_scenario
    from unicycle_env.train.metrics import unregister_metric

    path = tmp_path / "extensions_cli.py"
    path.write_text(EXTENSIONS)
    yield str(path)
    for undo, name in ((unregister_metric, "near_steps_cli"),
                       (unregister_scenario, "ring_cli")):
        try:
            undo(name)
        except (KeyError, ValueError):
            pass
    for key in [k for k, m in sys.modules.items()
                if k.startswith("unicycle_plugin_") and getattr(m, "__file__", "") == str(path)]:
        del sys.modules[key]


def test_a_plugin_scenario_and_metric_through_eval(extensions, tmp_path):
    from unicycle_env.train import evaluate

    out = tmp_path / "eval"
    assert evaluate.main(["--plugin", extensions, "--scenario", "ring_cli", "--option",
                          "radius=1.2", "--shield", "both", "--episodes", "1", "--max-steps",
                          "400", "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    runs = {r["shield"]: r for r in summary["runs"]}
    assert runs["avoidance"]["near_steps_cli"]["value"] > 0
    assert runs["avoidance"]["intervention_rate"]["value"] > 0
    assert "near_steps_cli" in {d["name"] for d in summary["metric_definitions"]}


def test_an_edited_plugin_is_refused_on_resume(plugin, tmp_path, capsys):
    from unicycle_env.train import evaluate

    out = tmp_path / "e"
    argv = ["--plugin", plugin, "--shield", "freeze_cli", "--scenario", "clutter", "--episodes",
            "2", "--batch", "1", "--max-steps", "20", "--quiet", "--out", str(out)]
    assert evaluate.main(argv) == 0
    doc = json.loads((out / "summary.json").read_text())
    assert list(doc["args"]["plugin_sha256"].values())[0]  # recorded
    with open(plugin, "a") as f:
        f.write("\n# edited\n")
    assert evaluate.main(argv) == 2
    assert "--plugin-sha256" in capsys.readouterr().err


@pytest.mark.slow
def test_train_resume_loads_the_runs_plugin(plugin, tmp_path):
    from unicycle_env.train import train as train_cli

    out = tmp_path / "run"
    assert train_cli.main(["--plugin", plugin, "--shield", "freeze_cli", "--env", "clutter",
                           "--timesteps", "64", "--n-envs", "1", "--checkpoint-every", "32",
                           "--quiet", "--out", str(out)]) == 0
    unregister_filter("freeze_cli")
    for key in [k for k in sys.modules if k.startswith("unicycle_plugin_")]:
        del sys.modules[key]
    assert train_cli.main(["--resume", str(out), "--timesteps", "128", "--quiet"]) == 0
    with open(plugin, "a") as f:
        f.write("\n# edited\n")
    assert train_cli.main(["--resume", str(out), "--timesteps", "192", "--quiet"]) == 2


def test_a_module_plugin_and_its_siblings_are_fingerprinted(tmp_path, monkeypatch):
    from unicycle_env.train.plugins import changed_plugins, plugin_fingerprints

    pkg = tmp_path / "mods"
    pkg.mkdir()
    (pkg / "helper_fp.py").write_text("GAIN = 0.5\n")
    (pkg / "plug_fp.py").write_text(textwrap.dedent('''
        import numpy as np
        import helper_fp
        from unicycle_env.safety import SafetyFilter, register_filter

        @register_filter("half_fp")
        class HalfFP(SafetyFilter):
            def filter(self, inputs):
                return helper_fp.GAIN * np.asarray(inputs.u_nominal)
    '''))
    monkeypatch.chdir(pkg)
    try:
        prints = plugin_fingerprints("plug_fp")
        assert {Path(p).name for p in prints} == {"plug_fp.py", "helper_fp.py"}
        assert changed_plugins(prints) == []
        (pkg / "helper_fp.py").write_text("GAIN = 0.25\n")
        assert [Path(p).name for p in changed_plugins(prints)] == ["helper_fp.py"]
    finally:
        unregister_filter("half_fp")
        for name in ("plug_fp", "helper_fp"):
            sys.modules.pop(name, None)


def test_a_huge_integer_scenario_option_is_one_line(tmp_path, capsys):
    from unicycle_env.train import evaluate

    code = evaluate.main(["--scenario", "crossing", "--option", f"n_agents={10**400}",
                          "--episodes", "1", "--quiet", "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "n_agents" in err
