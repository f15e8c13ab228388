"""Outputs you can trust: --out checked before any work, counts >= 1, verified checkpoints,
no silent mixing of two runs in one folder, file modes from the umask, one-line errors."""

import importlib
import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import run_unicycle as _run
from unicycle_env.train import cli
from unicycle_env.train._args import INTERRUPTED

pytestmark = pytest.mark.e2e  # whole commands and their run folders

# Valid, tiny options of each command that writes into --out.
BASE = {
    "eval": ["--episodes", "1", "--max-steps", "2", "--shield", "on", "--quiet"],
    "certify": ["--episodes", "1", "--vehicles", "1", "--outside-episodes", "0",
    "--neighbour-episodes", "0",
                "--duration", "0.1", "--quiet"],
    "compare": ["--policies", "tracking", "--scenarios", "circle", "--shield", "on",
                "--episodes", "1", "--max-steps", "2", "--quiet"],
    "train": ["--env", "circle", "--timesteps", "64", "--n-envs", "1", "--quiet"],
    "bench": ["--quick", "--repeats", "1", "--skip-ppo", "--scale", "0.05"],
    "reproduce": ["--scenarios", "paper-example1", "--duration", "0.1", "--quiet"],
    "demo": ["--designs-only"],
}
# The first piece of real work of each command: it must not be reached on an error.
WORK = {"eval": ("unicycle_env.train.evaluate", "make_scenario"),
        "certify": ("unicycle_env.train.certify", "_run_unit"),
        "compare": ("unicycle_env.train.evaluate", "make_scenario"),
        "train": ("unicycle_env.train.train", "make_training_env"),
        "bench": ("unicycle_env.train.bench", "_single"),
        "reproduce": ("unicycle_env.train.reproduce", "reproduce_scenario"),
        "demo": ("unicycle_env.train.demo", "paper_scenario")}


def _no_work(monkeypatch, command):
    module, name = WORK[command]

    def work(*args, **kwargs):
        raise RuntimeError(f"unicycle {command} started working before checking its options")

    monkeypatch.setattr(importlib.import_module(module), name, work)


def _one_line_exit_2(code, err, *needles):
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err


# --- 1. an --out that cannot be a folder of outputs ------------------------------------------
def _unwritable_folder(tmp_path):
    """A folder this process cannot write into (root ignores permission bits: then /sys)."""
    if os.geteuid() != 0:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
        return folder
    folder = Path("/sys")
    try:
        (folder / ".probe").touch()
    except OSError:
        return folder
    (folder / ".probe").unlink()
    pytest.skip("no folder this (root) process cannot write into")


BAD_OUT = {
    "file": (lambda p: p / "plain.txt", "is a file, not a folder"),
    "under_a_file": (lambda p: p / "plain.txt" / "sub", "plain.txt is a file, not a folder"),
    "dev_null": (lambda p: Path("/dev/null"), "not a folder"),
    "name_too_long": (lambda p: p / ("x" * 300), "File name too long"),
    "read_only": (_unwritable_folder, "not writable"),
}


@pytest.mark.parametrize("kind", list(BAD_OUT))
@pytest.mark.parametrize("command", list(BASE))
def test_an_unusable_out_is_one_line_before_any_work(command, kind, tmp_path, capsys,
                                                     monkeypatch):
    (tmp_path / "plain.txt").write_text("not a folder")
    make, why = BAD_OUT[kind]
    out = make(tmp_path)
    _no_work(monkeypatch, command)
    code, err = _run([command, *BASE[command], "--out", out], capsys)
    _one_line_exit_2(code, err, f"--out {out}", why)
    assert (tmp_path / "plain.txt").read_text() == "not a folder"


def test_train_checks_out_before_importing_stable_baselines3(tmp_path):
    (tmp_path / "f").write_text("")
    code = ("import sys\nfrom train import train\n"
            f"rc = train.main({BASE['train'] + ['--out', str(tmp_path / 'f')]!r})\n"
            "print(rc, 'stable_baselines3' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], check=False)
    assert res.stdout.split() == ["2", "False"], res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "--out" in res.stderr


def test_resume_folder_is_checked_like_out(tmp_path, capsys):
    (tmp_path / "f").write_text("")
    code, err = _run(["train", "--resume", tmp_path / "f", "--quiet"], capsys)
    _one_line_exit_2(code, err, f"--resume {tmp_path / 'f'} is a file")


def test_filesystem_errors_and_multi_line_messages_are_one_line(capsys):
    from unicycle_env.train._args import run_cli

    def refused():
        raise PermissionError(13, "Permission denied", "/somewhere/summary.json")

    assert run_cli(refused) == 2
    err = capsys.readouterr().err
    assert err == "error: /somewhere/summary.json: Permission denied\n"

    def two_lines():
        raise ValueError("first\nsecond")

    assert run_cli(two_lines) == 2
    assert capsys.readouterr().err == "error: first second\n"


# --- 2. counts must be >= 1 ------------------------------------------------------------------
COUNTS = [
    ("eval", ["--max-steps", "0"], "--max-steps must be >= 1, got 0"),
    ("eval", ["--max-steps", "-5"], "--max-steps must be >= 1, got -5"),
    ("eval", ["--batch", "0"], "--batch must be >= 1, got 0"),
    ("eval", ["--episodes", "-1"], "--episodes must be >= 1, got -1"),
    ("eval", ["--seed", "-1"], "--seed must be >= 0, got -1"),
    ("compare", ["--max-steps", "0"], "--max-steps must be >= 1, got 0"),
    ("compare", ["--batch", "-2"], "--batch must be >= 1, got -2"),
    ("compare", ["--episodes", "0"], "--episodes must be >= 1, got 0"),
    ("train", ["--seed", "-1"], "--seed must be >= 0, got -1"),
    ("train", ["--checkpoint-every", "0"], "--checkpoint-every must be >= 1, got 0"),
    ("bench", ["--repeats", "0"], "--repeats must be >= 1, got 0"),
    ("bench", ["--scale", "inf"], "--scale must be a number in (0, 100]"),
    ("reproduce", ["--duration", "inf"], "--duration must be a number in (0, 86400]"),
    ("reproduce", ["--scenarios", ","], "--scenarios must list at least one"),
]


@pytest.mark.parametrize("command,extra,message", COUNTS)
def test_counts_below_one_are_one_line_errors(command, extra, message, tmp_path, capsys,
                                              monkeypatch):
    _no_work(monkeypatch, command)
    out = tmp_path / "o"
    code, err = _run([command, *BASE[command], *extra, "--out", out], capsys)
    _one_line_exit_2(code, err, message)
    assert not out.exists()


def test_eval_max_steps_0_no_longer_reports_success(tmp_path, capsys):
    out = tmp_path / "o"
    code, err = _run(["eval", "--scenario", "circle", "--episodes", "1", "--max-steps", "0",
                      "--quiet", "--out", out], capsys)
    _one_line_exit_2(code, err, "error: --max-steps must be >= 1, got 0")
    assert not (out / "summary.json").exists()


def test_run_episodes_rejects_zero_steps():
    from unicycle_env.agents.tracking import TrackingAgent
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.train.rollout import run_episodes

    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        run_episodes(make_scenario("circle"), TrackingAgent(), shield=False, episodes=1, seed=0,
                     max_steps=0)


# --- 3. checkpoints record their arguments and a content hash --------------------------------
def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=2))


EVAL = ["eval", "--scenario", "circle", "--episodes", "4", "--batch", "2", "--max-steps", "5",
        "--shield", "on", "--quiet"]


def test_eval_checkpoint_with_edited_batches_is_refused(tmp_path, capsys):
    out = tmp_path / "ev"
    assert _run([*EVAL, "--out", out], capsys)[0] == 0
    ckpt = out / "checkpoint.json"

    def drop_a_batch(d):  # batch count kept, rows of one batch gone: 2 of 4 episodes
        d["runs"]["avoidance"]["rows"] = d["runs"]["avoidance"]["rows"][:2]

    _edit_json(ckpt, drop_a_batch)
    code, err = _run([*EVAL, "--out", out], capsys)
    _one_line_exit_2(code, err, "checkpoint.json does not match its sha256", "--overwrite")
    assert json.loads((out / "summary.json").read_text())["runs"][0]["episodes"] == 4


def test_eval_checkpoint_of_other_options_is_refused(tmp_path, capsys, interrupt_call):
    import unicycle_env.train.rollout as ro

    out = tmp_path / "ev"
    interrupt_call(ro, "_play")
    assert cli.main([*EVAL, "--out", str(out)]) == INTERRUPTED
    assert json.loads((out / "checkpoint.json").read_text())["args"]["episodes"] == 4
    longer = [a if a != "4" else "6" for a in EVAL]  # --episodes 6
    code, err = _run([*longer, "--out", out], capsys)
    _one_line_exit_2(code, err, str(out), "checkpoint.json", "--episodes 4 there, 6 here")


def test_checkpoint_with_a_recomputed_hash_but_other_arguments_is_refused(tmp_path):
    from unicycle_env.train.io import content_hash, read_checkpoint, write_checkpoint

    path = tmp_path / "checkpoint.json"
    write_checkpoint(path, "eval", {"episodes": 4, "seed": 0}, {"runs": {}})
    assert read_checkpoint(path, "eval", {"episodes": 4, "seed": 0})["runs"] == {}

    def other_args(d):
        d["args"]["seed"] = 1
        d["sha256"] = content_hash(d)

    _edit_json(path, other_args)
    with pytest.raises(ValueError, match="other options .--seed 1 there, 0 here"):
        read_checkpoint(path, "eval", {"episodes": 4, "seed": 0})
    with pytest.raises(ValueError, match="of unicycle eval, not of unicycle certify"):
        read_checkpoint(path, "certify", {"episodes": 4, "seed": 1})
    assert read_checkpoint(tmp_path / "none.json", "eval", {}) is None


CERTIFY = ["certify", "--episodes", "2", "--vehicles", "1", "--outside-episodes", "0",
           "--neighbour-episodes", "0",
           "--duration", "1", "--quiet"]


def test_certify_checkpoint_with_edited_violations_is_refused(tmp_path, capsys):
    out = tmp_path / "c"
    assert _run([*CERTIFY, "--out", out], capsys)[0] == 0

    def violate(d):
        d["units"]["inside/0"]["violations"] = 2

    _edit_json(out / "checkpoint.json", violate)
    code, err = _run([*CERTIFY, "--out", out], capsys)
    _one_line_exit_2(code, err, "checkpoint.json does not match its sha256")
    assert json.loads((out / "certify.json").read_text())["inside"]["violations"] == 0


COMPARE = ["compare", "--policies", "tracking", "--scenarios", "circle", "--shield", "on",
           "--episodes", "2", "--max-steps", "5", "--quiet"]


def test_compare_run_checkpoint_with_edited_content_is_refused(tmp_path, capsys,
                                                              monkeypatch):
    out = tmp_path / "cmp"
    assert _run([*COMPARE, "--out", out], capsys)[0] == 0
    ckpt = out / "runs" / "tracking__circle" / "checkpoint.json"

    def collide(d):
        d["runs"]["avoidance"]["rows"][0]["collision"] = True

    _edit_json(ckpt, collide)
    _no_work(monkeypatch, "compare")
    code, err = _run([*COMPARE, "--out", out], capsys)
    _one_line_exit_2(code, err, f"{ckpt} does not match its sha256")


def test_read_json_keeps_its_clear_errors_and_checks_the_hash(tmp_path):
    from unicycle_env.train.io import SCHEMA_VERSION, atomic_write_json, read_json

    assert SCHEMA_VERSION == 3
    path = tmp_path / "a.json"
    atomic_write_json(path, {"x": [1.5, float("nan"), None], "k": {"2": "b"}})
    assert read_json(path, "a test file", ("x",))["k"] == {"2": "b"}
    _edit_json(path, lambda d: d["x"].append(3))
    with pytest.raises(ValueError, match="does not match its sha256.*a test file"):
        read_json(path, "a test file")
    path.write_text(json.dumps({"schema_version": 1, "x": 1}))
    with pytest.raises(ValueError, match="schema version 1, expected 3"):
        read_json(path, "a test file")
    path.write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_json(path, "a test file")


# --- 4. one --out, one run ------------------------------------------------------------------
def test_eval_into_the_folder_of_another_run(tmp_path, capsys):
    out = tmp_path / "ev"
    first = [*EVAL[:4], "2", *EVAL[5:]]  # --episodes 2
    assert _run([*first, "--out", out], capsys)[0] == 0
    code, err = _run([*EVAL, "--out", out], capsys)
    _one_line_exit_2(code, err, f"--out {out} holds the outputs of a run with other options",
                     "--episodes 2 there, 4 here", "--overwrite")
    assert json.loads((out / "summary.json").read_text())["runs"][0]["episodes"] == 2
    assert _run([*EVAL, "--out", out, "--overwrite"], capsys)[0] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"][0]["episodes"] == 4 and summary["args"]["episodes"] == 4
    assert _run([*EVAL, "--out", out], capsys)[0] == 0  # the same options reuse the folder


def test_outputs_that_record_no_options_are_not_replaced(tmp_path, capsys, monkeypatch):
    out = tmp_path / "ev"
    out.mkdir()
    (out / "summary.md").write_text("| an older run |\n")
    _no_work(monkeypatch, "eval")
    code, err = _run([*EVAL, "--out", out], capsys)
    _one_line_exit_2(code, err, f"--out {out} holds outputs of another run (summary.md)",
                     "do not record its options")
    assert (out / "summary.md").read_text() == "| an older run |\n"


def test_certify_into_the_folder_of_another_run(tmp_path, capsys, monkeypatch):
    out = tmp_path / "c"
    assert _run([*CERTIFY, "--out", out], capsys)[0] == 0
    _no_work(monkeypatch, "certify")
    code, err = _run([*CERTIFY, "--seed", "1", "--out", out], capsys)
    _one_line_exit_2(code, err, str(out), "--seed 0 there, 1 here")


def test_compare_into_the_folder_of_another_comparison(tmp_path, capsys, monkeypatch):
    out = tmp_path / "cmp"
    assert _run([*COMPARE, "--out", out], capsys)[0] == 0
    _no_work(monkeypatch, "compare")
    code, err = _run([*COMPARE, "--seed", "3", "--out", out], capsys)
    _one_line_exit_2(code, err, "compare.json", "--seed 0 there, 3 here")


def test_reproduce_into_the_folder_of_another_run(tmp_path, capsys, monkeypatch):
    out = tmp_path / "rp"
    assert _run(["reproduce", *BASE["reproduce"], "--out", out], capsys)[0] == 0
    _no_work(monkeypatch, "reproduce")
    code, err = _run(["reproduce", "--scenarios", "paper-example1", "--duration", "0.2",
                      "--quiet", "--out", out], capsys)
    _one_line_exit_2(code, err, "summary.json", "--duration 0.1 there, 0.2 here")


def test_bench_into_the_folder_of_another_run(tmp_path, capsys, monkeypatch):
    from unicycle_env.train.io import atomic_write_json, run_record

    out = tmp_path / "b"
    atomic_write_json(out / "bench.json", {**run_record("bench", {
        "quick": False, "repeats": 5, "skip_ppo": False, "scale": 1.0}), "ratios": {}})
    _no_work(monkeypatch, "bench")
    code, err = _run(["bench", *BASE["bench"], "--out", out], capsys)
    _one_line_exit_2(code, err, "bench.json", "--quick false there, true here")
    (out / "bench.json").unlink()
    (out / "bench.md").write_text("an older table\n")
    code, err = _run(["bench", *BASE["bench"], "--out", out], capsys)
    _one_line_exit_2(code, err, "bench.md", "do not record its options")


def test_demo_into_a_folder_of_other_outputs(tmp_path, capsys, monkeypatch):
    (tmp_path / "design").mkdir()
    (tmp_path / "design" / "designs.md").write_text("older\n")
    _no_work(monkeypatch, "demo")
    code, err = _run(["demo", "--designs-only", "--out", tmp_path], capsys)
    _one_line_exit_2(code, err, f"--out {tmp_path / 'design'}", "designs.md")


def test_outputs_of_another_command_are_not_replaced(tmp_path, capsys, monkeypatch):
    out = tmp_path / "o"
    assert _run([*EVAL, "--out", out], capsys)[0] == 0
    _no_work(monkeypatch, "reproduce")
    code, err = _run(["reproduce", *BASE["reproduce"], "--out", out], capsys)
    _one_line_exit_2(code, err, "outputs of unicycle eval", "not of unicycle reproduce")


# --- train: run folders ----------------------------------------------------------------------
TINY_PPO = ["--algo", "ppo", "--env", "circle", "--n-envs", "1", "--timesteps", "64",
            "--checkpoint-every", "32", "--hp", "n_steps=32", "--hp", "batch_size=32",
            "--hp", "net_arch=[8]", "--quiet"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    pytest.importorskip("stable_baselines3")
    out = tmp_path_factory.mktemp("trained") / "run"
    old = os.umask(0o022)
    try:
        assert cli.main(["train", *TINY_PPO, "--out", str(out)]) == 0
    finally:
        os.umask(old)
    return out


@pytest.fixture
def run_copy(trained, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(trained, dst)
    return dst


def test_train_into_a_run_of_other_options(run_copy, capsys):
    code, err = _run(["train", *TINY_PPO, "--seed", "1", "--out", run_copy], capsys)
    _one_line_exit_2(code, err, f"--out {run_copy} already holds a run",
                     "--seed 0 there, 1 here", "--resume", "--overwrite")
    assert json.loads((run_copy / "args.json").read_text())["options"]["seed"] == 0
    code, err = _run(["train", *TINY_PPO, "--seed", "1", "--overwrite", "--out", run_copy],
                     capsys)
    assert code == 0, err
    assert json.loads((run_copy / "args.json").read_text())["options"]["seed"] == 1
    latest = json.loads((run_copy / "checkpoints" / "latest.json").read_text())
    assert [h["timesteps"] for h in latest["history"]] == [32, 64]  # none of the old run's


@pytest.mark.parametrize("extra,needle", [
    (["--algo", "sac"], "--algo ppo there, sac here"),
    (["--seed", "5"], "--seed 0 there, 5 here"),
    (["--hp", "learning_rate=0.5"], "--hp learning_rate 0.0003 there, 0.5 here"),
    (["--overwrite"], "--overwrite cannot be combined with --resume"),
])
def test_resume_with_options_other_than_the_runs(run_copy, capsys, extra, needle):
    code, err = _run(["train", "--resume", run_copy, "--quiet", *extra], capsys)
    _one_line_exit_2(code, err, needle)


def test_resume_from_an_edited_checkpoint_index(run_copy, capsys):
    def rewind(d):
        d["timesteps"] = 32

    _edit_json(run_copy / "checkpoints" / "latest.json", rewind)
    code, err = _run(["train", "--resume", run_copy, "--timesteps", "96", "--quiet"], capsys)
    _one_line_exit_2(code, err, "latest.json does not match its sha256")
    assert json.loads((run_copy / "args.json").read_text())["options"]["timesteps"] == 64


# --- 5. file modes follow the umask ----------------------------------------------------------
def _modes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): stat.S_IMODE(p.stat().st_mode)
            for p in folder.rglob("*") if p.is_file() and "tb" not in p.parts}


@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_eval_outputs_get_the_umask_mode(tmp_path, capsys, umask, mode):
    out = tmp_path / "ev"
    old = os.umask(umask)
    try:
        assert _run([*EVAL, "--out", out], capsys)[0] == 0
    finally:
        os.umask(old)
    modes = _modes(out)
    assert set(modes) == {"checkpoint.json", "summary.json", "summary.md", "summary.png",
                          "episodes.csv"}  # and no temporary file left
    assert set(modes.values()) == {mode}, {k: oct(v) for k, v in modes.items()}


def test_run_folder_files_get_the_umask_mode(trained):
    modes = _modes(trained)
    assert {"args.json", "run.json", "model.zip", "normalization.json",
            "checkpoints/latest.json"} <= set(modes)
    assert set(modes.values()) == {0o644}, {k: oct(v) for k, v in modes.items()}


def test_atomic_writes_get_the_umask_mode(tmp_path):
    from unicycle_env.train.io import atomic_write_bytes

    old = os.umask(0o002)
    try:
        path = atomic_write_bytes(tmp_path / "sub" / "x.bin", b"abc")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o664 and path.read_bytes() == b"abc"
    assert [p.name for p in path.parent.iterdir()] == ["x.bin"]


@pytest.mark.parametrize("module,flag", [("evaluate", "--episodes"), ("evaluate", "--max-steps"),
                                         ("certify", "--episodes"), ("compare", "--episodes")])
def test_counts_have_an_upper_bound(module, flag, tmp_path, capsys):
    import importlib

    mod = importlib.import_module(f"unicycle_env.train.{module}")
    assert mod.main([flag, str(10**20), "--out", str(tmp_path / "o")]) == 2
    assert f"{flag} must be <= 1e+09" in capsys.readouterr().err


def test_a_throttled_checkpoint_writes_at_most_once_an_interval_and_always_at_the_end():
    from unicycle_env.train.io import Throttled

    writes = []
    ckpt = Throttled(lambda: writes.append(len(writes)), min_interval=3600.0)
    with pytest.raises(KeyboardInterrupt), ckpt:
        ckpt.touch()  # the first change is written at once
        ckpt.touch()
        ckpt.touch()  # within the interval: pending
        assert writes == [0]
        raise KeyboardInterrupt
    assert writes == [0, 1]  # flushed on the way out
    ckpt.flush()
    assert writes == [0, 1]  # nothing pending: no write
