"""Every command works on an install without numba (the numpy stages step): numba is made
unimportable in a fresh process, which runs a tiny job of each command that has a quick one
and the help of the others."""

import json
import subprocess
import sys

import pytest

from unicycle_env.train.cli import COMMANDS

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes

RUNS = {  # a tiny job per command (the others, long by nature, show their help)
    "scenarios": [],
    "design": ["--scenario", "paper-example1"],
    "eval": ["--policy", "tracking", "--scenario", "clutter", "--shield", "both",
             "--episodes", "1", "--max-steps", "40", "--out", "{tmp}/eval"],
    "train": ["--algo", "ppo", "--env", "circle", "--timesteps", "128", "--n-envs", "2",
              "--hp", "n_steps=64", "--out", "{tmp}/train"],
    "compare": ["--policies", "tracking,zero", "--scenarios", "clutter", "--episodes", "1",
                "--max-steps", "40", "--out", "{tmp}/compare"],
}

SCRIPT = r"""
import contextlib, io, json, sys
sys.modules["numba"] = None  # as if it were not installed
from unicycle_env.train import cli
runs, tmp = json.loads(sys.argv[1]), sys.argv[2]
res = {}
for name, args in runs.items():
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            code = cli.main([name, *[a.replace("{tmp}", tmp) for a in args]])
        except SystemExit as exc:
            code = exc.code
    res[name] = [code, err.getvalue()]
res["numba_imported"] = any(m.split(".")[0] == "numba" and sys.modules[m] is not None
                            for m in sys.modules)
print(json.dumps(res))
"""


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    runs = {name: RUNS.get(name, ["--help"]) for name in COMMANDS}
    tmp = tmp_path_factory.mktemp("nonumba")
    done = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(runs), str(tmp)],
                          capture_output=True, text=True, timeout=600, cwd=tmp)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_numba_is_not_imported(results):
    assert results["numba_imported"] is False


@pytest.mark.parametrize("name", list(COMMANDS))
def test_each_command_runs_without_numba(results, name):
    code, err = results[name]
    assert "Traceback" not in err, err[-2000:]
    assert code in (0, None), err[-2000:]


def test_the_tiny_jobs_wrote_their_outputs(results, tmp_path_factory):
    tmp = next(tmp_path_factory.getbasetemp().glob("nonumba*"))
    assert (tmp / "train" / "model.zip").is_file()
    for job in ("eval", "compare"):
        assert any((tmp / job).iterdir()), job
