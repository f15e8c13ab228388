"""``unicycle compare --sweep``: scenario options swept in one command (the N sweep of the
goal-reaching benchmark), each point its own run, its rows, its figure."""

from __future__ import annotations

import csv
import json

import pytest

from unicycle_env.train import cli
from unicycle_env.train.compare import parse_policy_shields, parse_sweep, sweep_points


def test_the_sweep_is_parsed_with_its_episode_counts():
    sweep = parse_sweep(["n_agents=8,32,512:10", "density=0.39,0.0975"])
    assert sweep == [["n_agents", [[8, None], [32, None], [512, 10]]],
                     ["density", [[0.39, None], [0.0975, None]]]]
    points = sweep_points(sweep)
    assert len(points) == 6 and points[0] == ({"n_agents": 8, "density": 0.39}, None)
    assert points[-1] == ({"n_agents": 512, "density": 0.0975}, 10)
    assert sweep_points([]) == [({}, None)]
    for bad, match in (("n_agents", "KEY=V1,V2"), ("n_agents=", "KEY=V1,V2"),
                       ("n_agents=8,8", "repeated"), ("n_agents=8:0", "int >= 1"),
                       ("n_agents=8:x", "int >= 1")):
        with pytest.raises(ValueError, match=match):
            parse_sweep([bad])
    with pytest.raises(ValueError, match="swept twice"):
        parse_sweep(["n_agents=2", "n_agents=3"])


def test_a_sweep_runs_every_point_once(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = cli.main(["compare", "--policies", "tracking", "--scenarios", "goals",
                     "--shield", "avoidance", "--sweep", "n_agents=2,3:2",
                     "--episodes", "1", "--max-steps", "5", "--quiet",
                     "--columns", "safety_rate,reach_rate", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert (out / "sweep.png").is_file()
    runs = json.loads((out / "compare.json").read_text())["runs"]
    assert [(r["point"], r["episodes"]) for r in runs] == [("n_agents=2", 1),
                                                           ("n_agents=3", 2)]
    rows = list(csv.DictReader((out / "compare.csv").read_text().splitlines()))
    assert [row["n_agents"] for row in rows] == ["2", "3"]
    assert "| point |" in (out / "compare.md").read_text()
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "tracking__goals__n_agents_2", "tracking__goals__n_agents_3"]
    code = cli.main(["compare", "--scenarios", "goals", "--sweep", "n_agents=2",
                     "--option", "n_agents=3", "--out", str(tmp_path / "clash")])
    assert code == 2 and "--sweep and --option both set n_agents" in capsys.readouterr().err


def test_a_policy_gets_its_own_filters_with_shield_of(tmp_path, capsys):
    """--shield-of: the study's rows (the N sweep's four), not every policy × filter pair; the
    pairs not asked for are not run."""
    out = tmp_path / "rows"
    code = cli.main(["compare", "--policies", "tracking,tracking-detour", "--scenarios",
                     "goals", "--shield", "none,avoidance",
                     "--shield-of", "tracking-detour=avoidance,cbf-qp-robust",
                     "--option", "n_agents=2", "--episodes", "1", "--max-steps", "5",
                     "--quiet", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    doc = json.loads((out / "compare.json").read_text())
    rows = sorted((r["policy"], r["shield"]) for r in doc["runs"])
    assert rows == [("tracking", "avoidance"), ("tracking", "none"),
                    ("tracking-detour", "avoidance"), ("tracking-detour", "cbf-qp-robust")]
    assert doc["args"]["policy_shields"] == {"tracking-detour": "avoidance,cbf-qp-robust"}
    assert parse_policy_shields(["runs/a=b=avoidance"]) == {"runs/a=b": "avoidance"}
    for bad, match in ((["tracking"], "POLICY=NAME1"), (["tracking="], "POLICY=NAME1"),
                       (["tracking=none", "tracking=avoidance"], "given twice")):
        with pytest.raises(ValueError, match=match):
            parse_policy_shields(bad)
    for extra, match in ((["--shield-of", "zero=none"], "not among --policies"),
                         (["--shield-of", "tracking=nosuch"], "nosuch")):
        code = cli.main(["compare", "--policies", "tracking", "--scenarios", "goals",
                         "--option", "n_agents=2", "--episodes", "1", "--max-steps", "2",
                         "--quiet", "--out", str(tmp_path / "bad"), *extra])
        assert code == 2 and match in capsys.readouterr().err
    assert not (tmp_path / "bad" / "compare.json").exists()


def test_the_published_curves_are_drawn_where_the_sweep_matches_them():
    """``goals`` lists GCBF's success rates against N (``published``); the sweep figure takes
    them for that metric and key only with the other swept keys at their defaults."""
    from unicycle_env.scenarios.goals import DEFAULT_DENSITY
    from unicycle_env.scenarios.published import GCBF_SUCCESS, PublishedCurve
    from unicycle_env.train.compare import _published

    assert _published("goals", "goal_success_rate", "n_agents", {}) == list(GCBF_SUCCESS)
    assert _published("goals", "goal_success_rate", "n_agents",
                      {"density": DEFAULT_DENSITY}) == list(GCBF_SUCCESS)
    assert _published("goals", "goal_success_rate", "n_agents", {"density": 0.0975}) == []
    assert _published("goals", "reach_rate", "n_agents", {}) == []
    assert _published("goals", "goal_success_rate", "density", {}) == []
    assert _published("crossing", "goal_success_rate", "n_agents", {}) == []
    assert _published("paper-example1", "goal_success_rate", "n_agents", {}) == []
    with pytest.raises(ValueError, match="share in"):
        PublishedCurve("x", "goal_success_rate", "n_agents", ((16, 99.0),), "here")


def test_the_docs_table_of_the_field_is_the_published_data():
    """docs/evaluation.md's reference table prints the numbers the figure draws."""
    import re
    from pathlib import Path

    from unicycle_env.scenarios.published import GCBF_SUCCESS

    text = (Path(__file__).parents[2] / "docs" / "evaluation.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| GCBF") or
            line.startswith("| GCBF's baseline")]
    tables = [[int(v) for v in re.findall(r"(\d+) %", line)] for line in rows
              if "success rate |" in line and "%" in line]
    expected = [[round(100 * v) for _, v in c.points] for c in GCBF_SUCCESS]
    assert tables[:3] == expected


def test_a_fixed_option_counts_for_the_published_curves(tmp_path, capsys, monkeypatch):
    """``--option density=...`` (not swept) moves the runs off GCBF's density: no curves."""
    from unicycle_env.train import compare

    asked = []
    real = compare._published
    monkeypatch.setattr(compare, "_published",
                        lambda *a: asked.append(a) or real(*a))
    for density, drawn in ((0.0975, False), (0.39, True)):
        asked.clear()
        code = cli.main(["compare", "--policies", "tracking", "--scenarios", "goals",
                         "--shield", "none", "--option", f"density={density}",
                         "--sweep", "n_agents=2,3", "--episodes", "1", "--max-steps", "3",
                         "--quiet", "--columns", "goal_success_rate",
                         "--out", str(tmp_path / str(density))])
        assert code == 0, capsys.readouterr().err
        assert asked and all(a[3] == {"density": density} for a in asked)
        assert bool(real(*asked[0])) is drawn


def test_each_sensing_condition_of_a_sweep_is_its_own_line(tmp_path, capsys, monkeypatch):
    """With ``--conditions`` the sweep figure draws one line per condition (it drew the first
    matching condition's rows only)."""
    from unicycle_env.train import compare

    drawn = []
    real = compare._plot_sweep

    def spy(runs, *a, **k):
        drawn.append({(r["policy"], r["shield"], r.get("condition")) for r in runs})
        return real(runs, *a, **k)

    monkeypatch.setattr(compare, "_plot_sweep", spy)
    import matplotlib.axes

    labels = []
    errorbar = matplotlib.axes.Axes.errorbar
    monkeypatch.setattr(matplotlib.axes.Axes, "errorbar",
                        lambda self, *a, **k: labels.append(k.get("label"))
                        or errorbar(self, *a, **k))
    code = cli.main(["compare", "--policies", "tracking", "--scenarios", "crossing",
                     "--shield", "avoidance", "--conditions", "as-designed,exact",
                     "--sweep", "n_agents=2,3", "--episodes", "1", "--max-steps", "3",
                     "--quiet", "--columns", "collision", "--out", str(tmp_path / "c")])
    assert code == 0, capsys.readouterr().err
    assert drawn and {c for *_, c in drawn[0]} == {"as-designed", "exact"}
    assert {"avoidance / as-designed", "avoidance / exact"} <= set(labels)
