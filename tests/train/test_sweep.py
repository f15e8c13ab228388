"""``unicycle sweep``: trials as ``unicycle train`` run folders, the summaries read back from
them, resuming, Ray Tune giving the same sweep, and options checked before any extra."""

import csv
import io
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from tests.helpers import run_unicycle  # noqa: E402
from unicycle_env.train import cli  # noqa: E402
from unicycle_env.train import sweep as sweep_mod  # noqa: E402
from unicycle_env.train._args import INTERRUPTED

pytestmark = pytest.mark.ray  # starts a Ray instance (tens of seconds)

ROOT = Path(__file__).resolve().parents[2]

TINY = """\
[train]
algo = "ppo"
env = "circle"
timesteps = 256
n_envs = 1
max_episode_steps = 50
checkpoint_every = 128

[train.hp]
n_steps = 64
batch_size = 64
net_arch = [16, 16]

[grid]
{grid}

[eval]
episodes = 2
max_steps = 20
"""

TIMING = set(sweep_mod.TIMING) | {"sha256"}


def _config(folder: Path, grid: str = "seed = [0, 1]", text: str = TINY) -> Path:
    path = folder / "sweep.toml"
    path.write_text(text.format(grid=grid))
    return path


def _read(path: Path) -> dict:
    return json.loads(path.read_text())


def _strip(d):
    """A summary without its content hash and its timings (wall time, steps/s, µs a step)."""
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if k not in TIMING}
    if isinstance(d, list):
        return [_strip(x) for x in d]
    return d


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """A two-trial seed sweep run here (shared by the tests that read or copy it)."""
    folder = tmp_path_factory.mktemp("sweep")
    config = _config(folder)
    t0 = time.perf_counter()
    code = cli.main(["sweep", "--config", str(config), "--out", str(folder / "here"),
                     "--quiet"])
    assert code == 0
    return config, folder / "here", time.perf_counter() - t0


def test_trials_are_the_grid_product_in_the_files_order(tmp_path):
    config = _config(tmp_path, 'seed = [0, 1]\n"hp.learning_rate" = [3e-4, 1e-4]')
    options = sweep_mod.read_sweep(str(config))
    got = sweep_mod.trials(options)
    assert [t["values"] for t in got] == [
        {"seed": 0, "hp.learning_rate": 3e-4}, {"seed": 0, "hp.learning_rate": 1e-4},
        {"seed": 1, "hp.learning_rate": 3e-4}, {"seed": 1, "hp.learning_rate": 1e-4}]
    assert got[1]["name"] == "1-seed=0,hp.learning_rate=0.0001"
    assert got[3]["train"]["seed"] == 1 and got[3]["hp"]["learning_rate"] == 1e-4
    assert got[3]["hp"]["n_steps"] == 64  # [train.hp] shared by every trial
    # A dotted key is the same grid key as the quoted one.
    dotted = _config(tmp_path, "seed = [0, 1]\nhp.learning_rate = [3e-4, 1e-4]")
    assert sweep_mod.read_sweep(str(dotted)) == options
    # Names are safe folder names, unique by their index.
    odd = sweep_mod.trial_name(7, 12, {"option.name": "a/b c", "hp.net_arch": [8, 8]})
    assert odd == "07-option.name=a_b_c,hp.net_arch=_8,8_"
    assert len(sweep_mod.trial_name(0, 1, {"env": "x" * 500})) <= 110


def test_a_local_sweep_writes_run_folders_and_summaries_of_them(local_sweep):
    _, out, seconds = local_sweep
    summary = _read(out / "sweep.json")
    assert summary["command"] == "sweep" and summary["args"]["grid"] == [["seed", [0, 1]]]
    assert [t["name"] for t in summary["trials"]] == ["0-seed=0", "1-seed=1"]
    rows = list(csv.DictReader(io.StringIO((out / "sweep.csv").read_text())))
    table = (out / "sweep.md").read_text()
    for trial, row in zip(summary["trials"], rows, strict=True):
        folder = out / trial["folder"]
        for name in ("args.json", "run.json", "model.zip", "checkpoints/latest.json",
                     "eval/summary.json", "eval/episodes.csv"):
            assert (folder / name).is_file(), name
        try:
            import tensorboard  # noqa: F401
            assert list((folder / "tb").rglob("events.out.tfevents.*"))
        except ImportError:
            pass
        args = _read(folder / "args.json")
        assert args["options"]["seed"] == trial["values"]["seed"]
        assert args["hyperparameters"]["n_steps"] == 64
        run = _read(folder / "run.json")
        ev = _read(folder / "eval" / "summary.json")
        assert trial["status"] == "done"
        assert trial["timesteps"] == run["timesteps"] == 256
        assert trial["mean_episode_return_last_100"] == run["mean_episode_return_last_100"]
        assert [r["shield"] for r in trial["eval"]] == [r["shield"] for r in ev["runs"]] == \
            ["avoidance", "none"]
        for mine, theirs in zip(trial["eval"], ev["runs"], strict=True):
            assert mine == {k: v for k, v in theirs.items() if k != "policy"}
            assert theirs["policy"] == str(folder) and theirs["episodes"] == 2
        # The CSV and the markdown table show the same numbers.
        assert row["name"] == trial["name"] and row["status"] == "done"
        assert float(row["mean_episode_return_last_100"]) == run["mean_episode_return_last_100"]
        for r in ev["runs"]:
            assert float(row[f"{r['shield']}.tracking_rmse"]) == r["tracking_rmse"]["value"]
            assert float(row[f"{r['shield']}.collision_rate_hi"]) == \
                r["collision_rate"]["ci95"][1]
        line = next(x for x in table.splitlines() if x.startswith(f"| {trial['name']} |"))
        assert f"| {run['mean_episode_return_last_100']:.4g} |" in line
        assert f"{ev['runs'][0]['tracking_rmse']['value']:.4g} [" in line
    assert "tracking RMSE [m] (avoidance)" in table and "collisions (none)" in table
    print(f"local sweep of 2 trials: {seconds:.1f} s")


def test_a_rerun_skips_finished_trials_and_resumes_an_interrupted_one(
        local_sweep, tmp_path, capsys, monkeypatch):
    config, _, _ = local_sweep
    out = tmp_path / "sweep"
    from unicycle_env.train import sb3

    real = sb3.CheckpointCallback.save

    def save_then_stop(self):  # trial 1 stops after its checkpoint at step 128
        entry = real(self)
        if "1-seed=1" in str(self.folder) and entry["timesteps"] == 128:
            raise KeyboardInterrupt
        return entry

    monkeypatch.setattr(sb3.CheckpointCallback, "save", save_then_stop)
    assert sweep_mod.main(["--config", str(config), "--out", str(out), "--quiet"]) == INTERRUPTED
    monkeypatch.setattr(sb3.CheckpointCallback, "save", real)
    first, second = out / "trials" / "0-seed=0", out / "trials" / "1-seed=1"
    partial = _read(out / "sweep.json")
    assert [t["status"] for t in partial["trials"]] == ["done", "pending"]
    assert not (second / "run.json").exists()
    assert _read(second / "checkpoints" / "latest.json")["timesteps"] == 128
    stamps = {p: p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file()}

    code, err = run_unicycle(["sweep", "--config", config, "--out", out, "--quiet"], capsys)
    assert code == 0, err
    assert "trial 1/2 0-seed=0: skipped (finished)" in err
    assert "trial 2/2 1-seed=1: resumed (256 steps" in err
    assert {p: p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file()} == stamps
    history = _read(second / "checkpoints" / "latest.json")["history"]
    assert [h["timesteps"] for h in history] == [128, 256]  # from 128 on, not from 0
    summary = _read(out / "sweep.json")
    assert [t["status"] for t in summary["trials"]] == ["done", "done"]
    run = _read(second / "run.json")
    assert summary["trials"][1]["timesteps"] == run["timesteps"] == 256
    assert summary["trials"][1]["mean_episode_return_last_100"] == \
        run["mean_episode_return_last_100"]
    assert summary["trials"][0] == partial["trials"][0]

    # Once more: nothing to do, nothing rewritten but the summaries.
    code, err = run_unicycle(["sweep", "--config", config, "--out", out, "--quiet"], capsys)
    assert code == 0 and err.count("skipped (finished)") == 2
    assert {p: p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file()} == stamps


def test_another_sweep_into_the_same_folder_needs_overwrite(local_sweep, tmp_path, capsys):
    _, here, _ = local_sweep
    out = tmp_path / "sweep"
    out.mkdir()
    shutil.copy(here / "sweep.json", out / "sweep.json")
    other = _config(tmp_path, "seed = [5]")
    code, err = run_unicycle(["sweep", "--config", other, "--out", out], capsys)
    assert code == 2 and len(err.splitlines()) == 1
    assert "other options" in err and "--overwrite" in err
    assert not (out / "trials").exists()


def test_the_trials_folder_exists_before_any_trial_runs(tmp_path, capsys, monkeypatch):
    """Trials that run at once (Ray) each check their --out, which creates and removes the
    folders missing above it: the shared trials/ folder is made first, so one trial's check
    cannot remove it under another (a fresh-clone CI run failed that way)."""
    seen = []

    def trial(spec):
        parent = Path(spec["folder"]).parent
        seen.append(parent.is_dir())
        from unicycle_env.train.io import validate_out

        validate_out(spec["folder"])  # the check a trial makes: it must leave trials/ alone
        seen.append(parent.is_dir())
        return {"error": "stopped by the test"}

    monkeypatch.setattr(sweep_mod, "_guarded", trial)
    config = _config(tmp_path)
    code, err = run_unicycle(["sweep", "--config", config, "--out", tmp_path / "s", "--quiet"],
                           capsys)
    assert code == 2 and seen == [True] * 4, err


def test_a_failing_trial_is_recorded_and_the_others_run(tmp_path, capsys):
    # batch_size = 1 passes the table's checks; SB3's PPO refuses it when the model is built.
    config = _config(tmp_path, '"hp.batch_size" = [64, 1]',
                     TINY.replace("batch_size = 64\n", ""))
    out = tmp_path / "sweep"
    code, err = run_unicycle(["sweep", "--config", config, "--out", out, "--quiet"], capsys)
    assert code == 2
    assert err.splitlines()[-1].startswith("error: 1 of 2 trials did not finish")
    summary = _read(out / "sweep.json")
    ok, bad = summary["trials"]
    assert ok["status"] == "done" and bad["status"] == "failed" and bad["error"]
    assert "Traceback" in (out / bad["folder"] / "error.txt").read_text()
    assert "failed" in (out / "sweep.md").read_text()


def test_on_ray_the_sweep_is_the_same_as_here(local_sweep, tmp_path, capsys):
    ray = pytest.importorskip("ray")
    config, here, _ = local_sweep
    out = tmp_path / "ray"
    t0 = time.perf_counter()
    try:
        code, err = run_unicycle(["sweep", "--config", config, "--out", out, "--ray", "local",
                                  "--workers", "2"], capsys)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    seconds = time.perf_counter() - t0
    assert code == 0, err
    assert "trial 1/2 0-seed=0: trained" in err and "trial 2/2 1-seed=1: trained" in err
    mine, theirs = _read(here / "sweep.json"), _read(out / "sweep.json")
    assert _strip(mine) == _strip(theirs)  # --ray and --workers are not recorded
    for trial in theirs["trials"]:  # the Ray trials' run folders, as the local ones
        assert (out / trial["folder"] / "model.zip").is_file()
    print(f"sweep of 2 trials on Ray (local, 2 workers): {seconds:.1f} s")


ERRORS = {
    "unknown train key": ("[train]\nalgo = 'ppo'\nlearning_rate = 3e-4\n",
                          "[train] has unknown key(s) learning_rate"),
    "owned train key": ("[train]\nout = 'x'\n", "out: set by the sweep"),
    "empty grid list": ("[grid]\nseed = []\n", "[grid] seed is an empty list"),
    "bad grid prefix": ("[grid]\n'hq.lr' = [1]\n", "'hq.lr' must be an option of unicycle train"),
    "bad grid key": ("[grid]\nfoo = [1]\n", "'foo' is not an option of unicycle train"),
    "grid not a list": ("[grid]\nseed = 3\n", "[grid] seed must be a list"),
    "bad grid value": ("[grid]\nseed = ['a']\n", "seed: value seed must be an integer"),
    "duplicate grid value": ("[grid]\nseed = [1, 1]\n", "[grid] seed lists 1 twice"),
    "train and grid": ("[train]\nseed = 1\n[grid]\nseed = [0]\n", "seed is both in [train]"),
    "unknown table": ("[trian]\nseed = 1\n", "unknown key(s) trian"),
    "bad choice": ("[train]\nagents = 'some'\n", "agents must be one of ego, all"),
    "bad count": ("[grid]\nn_envs = [0]\n", "--n-envs must be >= 1"),
    "bad scenario option": ("[train.option]\nn_agents = 3\n", "n_agents"),
    "bad eval key": ("[eval]\nepisodes = 2\nbogus = 1\n", "[eval] has unknown key(s) bogus"),
    "bad toml": ("[train\n", "is not valid TOML"),
    "empty file": ("", "neither a [train] nor a [grid] table"),
    "only eval": ("[eval]\nepisodes = 2\n", "neither a [train] nor a [grid] table"),
    "duplicate after coercion": ("[grid]\n'hp.gamma' = [1, 1.0]\n",
                                 "[grid] hp.gamma lists 1.0 twice (as 1"),
    "too many trials": (f"[grid]\nseed = {list(range(101))}\n'hp.gamma' = {list(range(100))}\n",
                        "makes 10100 trials, more than 10000"),
}


def test_option_errors_are_one_line_before_any_extra_is_imported(tmp_path):
    cases = {}
    for k, (name, (text, needle)) in enumerate(ERRORS.items()):
        path = tmp_path / f"c{k}.toml"
        path.write_text(text)
        cases[name] = (["sweep", "--config", str(path), "--out", str(tmp_path / "o")], needle)
    good = tmp_path / "good.toml"
    good.write_text("[train]\nalgo = 'ppo'\n")
    cases["--workers without --ray"] = (["sweep", "--config", str(good), "--workers", "2"],
                                        "--workers is an option of --ray")
    cases["missing config"] = (["sweep", "--config", str(tmp_path / "none.toml")],
                               "none.toml: file not found")
    cases["config a folder"] = (["sweep", "--config", str(tmp_path)], "is a folder")
    cases["bad ray address"] = (["sweep", "--config", str(good), "--ray", "lokal"],
                                "--ray must be local, auto or a cluster address")
    cases["no config"] = (["sweep"], "--config FILE is required")
    code = (
        "import contextlib, io, json, sys\n"
        "from unicycle_env.train import cli\n"
        f"cases = {json.dumps({k: v[0] for k, v in cases.items()})}\n"
        "got = {}\n"
        "for name, argv in cases.items():\n"
        "    err = io.StringIO()\n"
        "    with contextlib.redirect_stderr(err):\n"
        "        status = cli.main(argv)\n"
        "    got[name] = [status, err.getvalue()]\n"
        "extras = sorted({m.split('.')[0] for m in sys.modules} & {'ray', 'torch', "
        "'stable_baselines3', 'tensorboard'})\n"
        "print(json.dumps({'got': got, 'extras': extras}))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    data = json.loads(res.stdout.strip().splitlines()[-1])
    assert data["extras"] == []
    assert not (tmp_path / "o").exists()  # nothing was written
    for name, (_, needle) in cases.items():
        status, err = data["got"][name]
        assert status == 2, (name, err)
        assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), (name, err)
        assert needle in err, (name, err)


def test_a_bad_hyperparameter_names_the_config_and_the_trial(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    config = tmp_path / "bad.toml"
    config.write_text("[train]\nalgo = 'ppo'\n[train.hp]\nlearnin_rate = 1e-3\n")
    code, err = run_unicycle(["sweep", "--config", config, "--out", tmp_path / "o"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"{config}: trial 0: " in err and "learnin_rate" in err
    assert not (tmp_path / "o").exists()  # checked before any work


def test_a_trial_sets_its_torch_threads_wherever_it_runs(tmp_path):
    """A trial trains and evaluates with train's ``threads`` (default 1), here as on a Ray
    worker: with torch's default (all cores) here and 1 on Ray, the weights differed."""
    torch = pytest.importorskip("torch")
    folder = tmp_path / "trial"
    folder.mkdir()
    (folder / "run.json").write_text("{}")  # finished: run_trial only sets up and skips
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        for threads, want in (({}, 1), ({"threads": 2}, 2)):
            result = sweep_mod.run_trial({"index": 0, "folder": str(folder), "quiet": True,
                                          "train": threads, "eval": None})
            assert result["action"] == "skipped" and torch.get_num_threads() == want
    finally:
        torch.set_num_threads(old)
