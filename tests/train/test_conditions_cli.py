"""Sensing conditions as a dimension of ``unicycle eval --condition`` and ``unicycle compare
--conditions``: the condition column, run folders, conditions.png, the measured step time,
and options checked before any work."""

import csv
import importlib
import json

import pytest

from tests.helpers import run_unicycle as _run
from unicycle_env.train import compare as cmp
from unicycle_env.train import evaluate as ev
from unicycle_env.train.plugins import parse_conditions

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes

TINY = ["--episodes", "2", "--max-steps", "20", "--quiet"]


def _no_work(monkeypatch):
    def work(*args, **kwargs):
        raise RuntimeError("started working before checking its options")

    monkeypatch.setattr(importlib.import_module("unicycle_env.train.evaluate"), "make_scenario",
                        work)


def test_parse_conditions():
    assert parse_conditions("delta-2x, exact,delta-2x") == ["delta-2x", "exact"]
    assert parse_conditions("all") == ["as-designed", "exact", "delta-2x", "delay+0.5"]
    assert parse_conditions("exact", flag="--condition", single=True) == ["exact"]
    with pytest.raises(ValueError, match="--conditions 'exact,nope': unknown sensing "
                                         "condition\\(s\\) nope; registered: as-designed"):
        parse_conditions("exact,nope")
    with pytest.raises(ValueError, match="--condition takes one sensing condition"):
        parse_conditions("all", flag="--condition", single=True)
    with pytest.raises(ValueError, match="unknown sensing condition"):
        parse_conditions(" , ")


@pytest.mark.parametrize("argv, needle", [
    (["eval", "--condition", "nope"], "--condition 'nope': unknown sensing condition(s) nope"),
    (["eval", "--condition", "exact,delta-2x"], "--condition takes one sensing condition"),
    (["compare", "--conditions", "exact,nope"], "unknown sensing condition(s) nope"),
])
def test_an_unknown_condition_is_one_line_before_any_work(argv, needle, tmp_path, capsys,
                                                          monkeypatch):
    _no_work(monkeypatch)
    code, err = _run([*argv, *TINY, "--out", tmp_path / "out"], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and needle in err, err
    assert "registered: as-designed, exact, delta-2x, delay+0.5" in err or "takes one" in err
    assert not (tmp_path / "out").exists()


def test_eval_under_a_condition(tmp_path):
    out = tmp_path / "ev"
    assert ev.main(["--scenario", "clutter", "--condition", "delta-2x", *TINY,
                    "--out", str(out)]) == 0
    doc = json.loads((out / "summary.json").read_text())
    assert doc["args"]["condition"] == "delta-2x"
    for run in doc["runs"]:
        assert run["condition"] == "delta-2x"
        assert isinstance(run["step_time_us"], float) and run["step_time_us"] > 0
        assert "step_time_us" not in doc["args"]
    with (out / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["condition"] for r in rows} == {"delta-2x"} and len(rows) == 2 * 2
    head = (out / "summary.md").read_text().splitlines()[0]
    assert head.startswith("| policy | scenario | condition | shield | episodes |")
    # The condition is a recorded option: another one into the same folder is refused.
    assert ev.main(["--scenario", "clutter", "--condition", "exact", *TINY,
                    "--out", str(out)]) == 2
    # The same options reuse the finished run, and its step time comes from the checkpoint.
    assert ev.main(["--scenario", "clutter", "--condition", "delta-2x", *TINY,
                    "--out", str(out)]) == 0
    again = json.loads((out / "summary.json").read_text())
    assert [r["step_time_us"] for r in again["runs"]] == [r["step_time_us"]
                                                          for r in doc["runs"]]


def test_compare_across_conditions(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["--policies", "tracking", "--scenarios", "clutter", "--conditions",
            "exact,delta-2x", "--shield", "both", *TINY, "--out", str(out)]
    assert cmp.main(argv) == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "tracking__clutter__delta-2x", "tracking__clutter__exact"]
    with (out / "compare.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["condition"], r["shield"]) for r in rows] == [
        ("exact", "avoidance"), ("exact", "none"), ("delta-2x", "avoidance"),
        ("delta-2x", "none")]
    assert all(float(r["step_time_us"]) > 0 for r in rows)
    # Unshielded, the tracking agent ignores what it senses: the paired episodes agree.
    none = [r for r in rows if r["shield"] == "none"]
    assert none[0]["tracking_rmse"] == none[1]["tracking_rmse"]
    assert none[0]["min_distance_margin"] == none[1]["min_distance_margin"]
    head = (out / "compare.md").read_text().splitlines()[0]
    assert head.startswith("| policy | scenario | condition | shield | episodes |")
    assert head.endswith("| step [µs] |")
    doc = json.loads((out / "compare.json").read_text())
    assert doc["args"]["conditions"] == "exact,delta-2x"
    assert [r["condition"] for r in doc["runs"]] == ["exact", "exact", "delta-2x", "delta-2x"]
    assert (out / "conditions.png").read_bytes()[:4] == b"\x89PNG"
    # Resumed with the same options: the finished runs are reused; "all" is other options.
    assert cmp.main(argv) == 0
    code, err = _run(["compare", *argv[:4], "--conditions", "all", *argv[6:]], capsys)
    assert code == 2 and "--conditions exact,delta-2x there" in err, err
    # Only the default condition: the folders and files of before; --overwrite removes the
    # earlier comparison's conditions.png.
    assert cmp.main([*argv[:4], "--conditions", "as-designed", *argv[6:], "--overwrite"]) == 0
    assert not (out / "conditions.png").exists()
    assert [p.name for p in (out / "runs").iterdir() if (p / "summary.json").exists()] == [
        "tracking__clutter"]
    head = (out / "compare.md").read_text().splitlines()[0]
    assert head.startswith("| policy | scenario | shield | episodes |")
    with (out / "compare.csv").open() as fh:
        assert {r["condition"] for r in csv.DictReader(fh)} == {"as-designed"}
