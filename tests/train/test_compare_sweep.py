"""``unicycle compare --sweep``: scenario options swept in one command (the N sweep of the
goal-reaching benchmark), each point its own run, its rows, its figure."""

from __future__ import annotations

import csv
import json

import pytest

from unicycle_env.train import cli
from unicycle_env.train.compare import parse_sweep, sweep_points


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
