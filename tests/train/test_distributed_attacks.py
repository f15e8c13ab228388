"""Attacks on --ray (certify/eval/compare), unicycle sweep and the numba cache (issue 16).

Part 1: defects an adversarial review found in 8f08b21, each reproduced here and fixed since
(the policy path a worker opens, a stale cached model, ``--ray local`` joining a cluster, sweep
weights depending on where a trial ran, an older random-policy checkpoint, an interrupt inside
a unit's recording, forged checkpoints, no writable numba cache, duplicate grid values, a
unit's error on Ray). Part 2: attacks the code withstood (guards).
"""

from __future__ import annotations

import copy
import csv
import inspect
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from unicycle_env.train import cli
from unicycle_env.train import evaluate as ev
from unicycle_env.train.io import write_checkpoint

pytestmark = pytest.mark.e2e  # commands run end to end, fresh processes

ROOT = Path(ev.__file__).resolve().parents[1]  # the checkout under test
PY = sys.executable


def _cli(argv, env=None, timeout=240) -> subprocess.CompletedProcess:
    """``unicycle ARGV`` in a fresh process (own Ray / numba state)."""
    code = "import sys; from unicycle_env.train.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([PY, "-c", code, *map(str, argv)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})


def _errors(stderr: str) -> list[str]:
    """The lines of stderr that are not Ray's own log lines."""
    return [line for line in stderr.splitlines()
            if line.strip() and " WARNING " not in line and " INFO " not in line]


def _main(argv) -> int | str:
    """``unicycle eval ARGV`` in this process: its exit status, or the exception it let out."""
    try:
        return ev.main([str(a) for a in argv])
    except Exception as exc:  # noqa: BLE001 - a traceback is the finding
        return f"{type(exc).__name__}: {exc}"


def _summary(path: Path) -> str:
    """summary.json without its hash and measured step times, as text (NaN equal to NaN)."""
    d = json.loads(path.read_text())
    d.pop("sha256", None)
    for r in d["runs"]:
        r.pop("step_time_us", None)
    return json.dumps(d, sort_keys=True)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Two tiny trained run folders (unicycle train) with different weights."""
    root = tmp_path_factory.mktemp("models")
    out = []
    for seed in (0, 1):
        folder = root / f"ppo{seed}"
        code = cli.main(["train", "--algo", "ppo", "--env", "crossing", "--timesteps", "128",
                         "--n-envs", "2", "--hp", "n_steps=64", "--hp", "batch_size=64",
                         "--seed", str(seed), "--out", str(folder), "--quiet"])
        assert code == 0
        out.append(folder)
    return out


@pytest.fixture(autouse=True)
def _fresh_unit_cache():
    ev._UNIT_SETUP.clear()
    yield
    ev._UNIT_SETUP.clear()


# =================================================================================================
# Part 1 — defects found by the review, fixed
# =================================================================================================

# --- D1: a policy given as a relative path is opened in the *worker's* folder ---------------------
def test_fixed_relative_policy_path_is_opened_in_the_workers_folder(models, tmp_path,
                                                                    monkeypatch):
    """``unicycle eval --policy runs/ppo --ray auto`` sends the path as typed; a cluster worker
    runs in the folder ``ray start`` ran in and loads whatever model is at ``runs/ppo`` there
    (or fails). The driver records *its* model's sha256, so the run is silently the wrong model.
    Reproduced for real with ``ray start --head`` in another folder holding another model under
    the same relative name: exit 0, other rows, same recorded policy_sha256. Here the worker's
    folder is simulated with chdir around the unit function Ray runs."""
    here, there = tmp_path / "driver", tmp_path / "worker"
    shutil.copytree(models[0], here / "runs" / "ppo")
    shutil.copytree(models[1], there / "runs" / "ppo")  # another model, same relative name
    monkeypatch.chdir(here)
    args = ev.EvalArgs(policy="runs/ppo", scenario="crossing", episodes=2, batch=2,
                       max_steps=20, shield="none", out=str(tmp_path / "out"))
    spec = ev.EvalRun(args).spec  # what the driver ships to the workers
    want = json.dumps(ev.run_unit(spec, "none", 0)["rows"])
    ev._UNIT_SETUP.clear()  # a fresh worker process
    monkeypatch.chdir(there)  # ... started where `ray start` ran
    try:
        got = json.dumps(ev.run_unit(spec, "none", 0)["rows"])
    except ValueError:
        return  # refusing a model other than the driver's is also a fix
    assert got == want, "the unit evaluated the model at the worker's runs/ppo, not the driver's"


# --- D2: the per-process unit cache serves a stale model -----------------------------------------
def test_fixed_same_process_evaluation_uses_the_stale_cached_model(models, tmp_path):
    """``unicycle_env.train.evaluate._UNIT_SETUP`` is keyed by the options only (the policy *path*),
    not by the model: evaluate a run folder, retrain it in place, evaluate again in the same process
    (library use, a notebook) -> the old model's rows under the new model's policy_sha256."""
    pol = tmp_path / "pol"
    shutil.copytree(models[0], pol)
    common = dict(policy=str(pol), scenario="crossing", episodes=2, batch=2, max_steps=20,
                  shield="none", quiet=True)
    ev.evaluate(ev.EvalArgs(**common, out=str(tmp_path / "a")))
    for name in ("model.zip", "normalization.json"):  # the run folder, retrained in place
        shutil.copy(models[1] / name, pol / name)
    ev.evaluate(ev.EvalArgs(**common, out=str(tmp_path / "b")))
    ev._UNIT_SETUP.clear()  # what a fresh process sees
    ev.evaluate(ev.EvalArgs(**common, out=str(tmp_path / "fresh")))
    assert (tmp_path / "b" / "episodes.csv").read_text() == \
        (tmp_path / "fresh" / "episodes.csv").read_text()


# --- D3: --ray local does not start a local instance when a cluster is known ----------------------
@pytest.mark.ray  # starts a Ray instance (tens of seconds)
def test_fixed_ray_local_joins_an_existing_cluster_instead(tmp_path):
    """``--ray local`` calls ``ray.init(num_cpus=...)`` without ``address="local"``, so with
    ``RAY_ADDRESS`` set (or a ``ray start`` cluster on the machine, or a stale
    /tmp/ray/ray_current_cluster) it joins that cluster: with ``--workers`` it fails ("When
    connecting to an existing cluster, num_cpus and num_gpus must not be provided"), without
    it runs on the cluster or hangs on a dead one. Fix: ``ray.init(address="local", ...)``."""
    r = _cli(["eval", "--policy", "tracking", "--scenario", "crossing", "--episodes", "2",
              "--batch", "1", "--max-steps", "10", "--shield", "none", "--quiet",
              "--ray", "local", "--workers", "1", "--out", tmp_path / "e"],
             env={"RAY_ADDRESS": "127.0.0.1:1"})
    assert r.returncode == 0, _errors(r.stderr)[-1:]


# --- D4: sweep trials train different models on Ray than here ------------------------------------
SWEEP = """\
[train]
algo = "ppo"
env = "crossing"
timesteps = 128
n_envs = 2
[train.hp]
n_steps = 64
batch_size = 64
[grid]
seed = [0]
[eval]
episodes = 2
batch = 2
max_steps = 20
"""


@pytest.mark.slow  # CI time: run with -m slow
def test_fixed_sweep_on_ray_trains_other_models_than_here(tmp_path):
    """The Tune trainable calls ``torch.set_num_threads(1)``; a trial run here trains with
    torch's default (all cores). With the default net (64, 64) and n_envs = 2 the weights and
    so every eval metric of sweep.json differ (1e-9 relative) between ``--ray`` and the local
    sweep (a local sweep under OMP_NUM_THREADS=1 equals the Ray one byte for byte), against the
    README's "the same whichever way the trials ran"; a sweep started here and resumed on Ray
    mixes both. The shipped test passes only because its net is [16, 16] on 1 env."""
    if (os.cpu_count() or 1) == 1:
        pytest.skip("one core: torch's default is one thread, both ways train alike")
    config = tmp_path / "sweep.toml"
    config.write_text(SWEEP)
    for out, extra in (("here", []), ("ray", ["--ray", "local", "--workers", "1"])):
        r = _cli(["sweep", "--config", config, "--out", tmp_path / out, "--quiet", *extra])
        assert r.returncode == 0, _errors(r.stderr)[-1:]
    trial = "0-seed=0"

    def weights(out):
        with zipfile.ZipFile(tmp_path / out / "trials" / trial / "model.zip") as z:
            return z.read("policy.pth")

    assert weights("here") == weights("ray"), "the trial's model depends on where it ran"


# --- D5: an old count checkpoint of the random policy is merged -----------------------------------
EVAL_RANDOM = ["--policy", "random", "--scenario", "crossing", "--episodes", "6", "--batch",
               "2", "--max-steps", "20", "--shield", "none", "--quiet"]


def test_fixed_old_count_checkpoint_of_random_policy_is_merged_silently(tmp_path):
    """Checkpoints written before per-batch reseeding (``"batches": 2``, same schema version
    3) are "still read". For ``--policy random`` (or resolve:random) their batches came from
    one RandomPolicy stream running on over the batches, while the batches played now are
    reseeded per batch: the resumed run is neither the old nor the new result, exit 0. (Made
    for real with the code of 9b7166c: interrupted after 2 batches, resumed here -> episodes.csv
    differs from an uninterrupted run, tracking_rmse 2.87651 vs 2.87634.)"""
    from unicycle_env.agents.base import RandomPolicy
    from unicycle_env.scenarios import conditioned, make_scenario
    from unicycle_env.train.rollout import run_episodes

    ref, cut = tmp_path / "ref", tmp_path / "cut"
    assert ev.main(EVAL_RANDOM + ["--out", str(ref)]) == 0
    assert ev.main(EVAL_RANDOM + ["--out", str(cut)]) == 0
    options = json.loads((cut / "checkpoint.json").read_text())["args"]
    for name in ("checkpoint.json", "summary.json", "episodes.csv", "summary.md", "summary.png"):
        (cut / name).unlink()

    class OldRandom(RandomPolicy):  # the random policy before reseed(c) existed
        reseed = None

    scenario = conditioned(make_scenario("crossing"), "as-designed")
    rows, _ = run_episodes(scenario, OldRandom(0), shield="none", episodes=6, seed=0, batch=2,
                           max_steps=20, stop_batch=2)
    write_checkpoint(cut / "checkpoint.json", "eval", options, {"runs": {"none": {
        "batches": 2, "rows": rows, "timing": {"seconds": 0.0, "steps": 0}}}})
    code = _main(EVAL_RANDOM + ["--out", cut])
    if code == 2:
        return  # refused: the fix
    assert code == 0
    assert (cut / "episodes.csv").read_text() == (ref / "episodes.csv").read_text(), \
        "an old checkpoint's batches of another random stream were merged"


# --- D6: an interrupt inside EvalRun.finished wrote an unresumable checkpoint ------------------
EVAL_TRACK = ["--policy", "tracking", "--scenario", "crossing", "--episodes", "6", "--batch",
              "2", "--max-steps", "20", "--shield", "none", "--quiet"]


@pytest.mark.ray  # starts a Ray instance (tens of seconds)
def test_fixed_an_interrupt_anywhere_in_a_units_recording_leaves_a_resumable_checkpoint(
        tmp_path):
    """``EvalRun.finished`` updated the batch list and then the rows: Ctrl-C between them (with
    an earlier unit's write pending) left a checkpoint listing a batch without its rows, which
    only --overwrite got out of. Now the interrupt is raised, in turn, at every line of it
    (for its second unit; a trace hook puts it exactly there): each interrupted run resumes to
    the uninterrupted run's episodes."""
    ref = tmp_path / "ref"
    assert ev.main(EVAL_TRACK + ["--out", str(ref)]) == 0
    src, start = inspect.getsourcelines(ev.EvalRun.finished)
    code = ev.EvalRun.finished.__code__
    fired_at = []
    for target in range(start + 1, start + len(src)):
        calls, fired = [0], [False]

        def tracer(frame, event, arg, target=target, calls=calls, fired=fired):
            if frame.f_code is not code:
                return None
            calls[0] += 1

            def local(frame, event, arg):
                if event == "line" and frame.f_lineno == target and calls[0] == 2:
                    fired[0] = True
                    raise KeyboardInterrupt
                return local
            return local

        out = tmp_path / f"cut{target}"
        sys.settrace(tracer)
        try:
            status = ev.main(EVAL_TRACK + ["--out", str(out)])
        finally:
            sys.settrace(None)
        if not fired[0]:
            continue  # a line that does not run (a docstring, a branch not taken)
        fired_at.append(target)
        assert status == 130, target
        ev._UNIT_SETUP.clear()
        assert _main(EVAL_TRACK + ["--out", out]) == 0, f"unresumable after line {target}"
        assert (out / "episodes.csv").read_text() == (ref / "episodes.csv").read_text()
    assert len(fired_at) >= 4  # the interrupt really landed at several lines


# --- D7/D8: a hand-edited checkpoint (hash recomputed) merged or crashing ----------------------
def _forged(tmp_path, name, mutate) -> tuple[int | str, Path, Path]:
    """A finished run's checkpoint edited by ``mutate`` and re-hashed (unicycle_env.train.io is
    public), then resumed; returns (exit status or exception, the run folder, the reference)."""
    ref = tmp_path / "ref"
    if not ref.exists():
        assert ev.main(EVAL_TRACK + ["--out", str(ref)]) == 0
    good = json.loads((ref / "checkpoint.json").read_text())
    out = tmp_path / name
    out.mkdir()
    runs = copy.deepcopy(good["runs"])
    mutate(runs["none"])
    write_checkpoint(out / "checkpoint.json", "eval", good["args"], {"runs": runs})
    return _main(EVAL_TRACK + ["--out", out]), out, ref


@pytest.mark.parametrize("name, batches", [("half", [0.5, 1, 2]), ("text", ["0", 1, 2])])
def test_fixed_non_integer_batch_indices_are_merged_or_crash(tmp_path, name, batches):
    """``_check_state`` validates ``{int(c) for c in batches}`` but the run then tests
    ``c in st["batches"]`` on the raw values: ``0.5`` passes as batch 0, batch 0 is played
    again and its rows are counted twice (24 rows for 6 episodes, summary says 6 episodes,
    exit 0); ``"0"`` crashes with a TypeError traceback. Must be a clear one-line error."""
    code, out, _ = _forged(tmp_path, name, lambda s: s.update(batches=batches))
    assert code == 2, f"resumed: {code}"


@pytest.mark.parametrize("edit", ["drop_one_vehicle_row", "duplicate_a_row"])
def test_fixed_checkpoint_rows_missing_or_duplicated_are_merged(tmp_path, edit):
    """The consistency check compares the *set* of episodes with the finished batches only:
    a row of one vehicle missing, or a row twice, is accepted and summarised (exit 0)."""
    def mutate(s):
        if edit == "drop_one_vehicle_row":
            s["rows"] = [r for r in s["rows"] if not (r["episode"] == 3 and r["agent"] == 1)]
        else:
            s["rows"] = s["rows"] + [s["rows"][0]]

    code, out, _ = _forged(tmp_path, edit, mutate)
    assert code == 2, f"merged: {code}"


# --- D9: no writable cache folder -> the package cannot be imported -------------------------------
@pytest.mark.slow  # CI time: run with -m slow
def test_fixed_import_fails_when_numba_finds_no_writable_cache_folder():
    """``_entry`` uses ``numba.njit(cache=True)``, which raises at decoration ("cannot cache
    function '_rk4_kernel': no locator available") when neither the package's __pycache__
    nor ~/.cache/numba (nor NUMBA_CACHE_DIR) is writable: a read-only install run by a user
    without a writable home (containers, shared clusters). Before 9b7166c nothing was cached
    and the import worked. Simulated by making numba's writability probe fail as it does on a
    read-only folder (root here bypasses permissions). Fix: fall back to cache=False."""
    script = textwrap.dedent("""
        import numba.core.caching as c
        def deny(self):
            raise PermissionError(13, "Permission denied", self.get_cache_path())
        c._CacheLocator.ensure_cache_path = deny
        import unicycle_env.world.kernels  # noqa: F401
        from unicycle_env.train.rollout import run_episodes
        from unicycle_env.train.evaluate import make_policy
        from unicycle_env.scenarios import make_scenario
        sc = make_scenario("crossing")
        run_episodes(sc, make_policy("tracking", sc), shield="avoidance", episodes=2, seed=0,
                     batch=2, max_steps=5)
        print("ok")
    """)
    r = subprocess.run([PY, "-c", script], cwd=ROOT, capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr.strip().splitlines()[-1]


# --- D10: grid values that are equal after coercion make duplicate trials ----------------------
def test_fixed_sweep_grid_values_equal_after_coercion_are_two_trials(tmp_path):
    """``[grid] "hp.learning_rate" = [1, 1.0]`` passes the duplicate check (it compares the
    JSON text) and trains two identical trials (both record learning_rate 1.0, byte-identical
    weights). The duplicate check should run on the resolved values."""
    config = tmp_path / "sweep.toml"
    config.write_text(SWEEP.replace("seed = [0]", '"hp.learning_rate" = [1, 1.0]')
                      .split("[eval]")[0])
    r = _cli(["sweep", "--config", config, "--out", tmp_path / "s", "--quiet"])
    if r.returncode == 2 and "twice" in r.stderr:
        return  # refused: the fix
    assert r.returncode == 0, _errors(r.stderr)[-1:]
    resolved = [json.dumps(json.loads((p / "args.json").read_text())["hyperparameters"],
                           sort_keys=True)
                for p in sorted((tmp_path / "s" / "trials").iterdir())]
    assert len(set(resolved)) == len(resolved), "two trials with the same hyperparameters"


# --- D11 (minor): a unit's error on Ray is not the local one line --------------------------------
@pytest.mark.ray  # starts a Ray instance (tens of seconds)
def test_fixed_a_units_error_on_ray_is_not_the_same_one_line():
    """A ValueError raised in a unit surfaces through ``run_cli`` as ``error: \\x1b[36mray::
    _call()\\x1b[39m (pid=..., ip=...) File "...distributed.py", line 101, in _call return
    fn(*args) ^^^^ ValueError: ...`` (ANSI colours, the remote traceback folded into the line)
    instead of the message a local run prints; the other in-flight units are not cancelled
    and Ray logs "Unhandled error" for them afterwards. Fix: catch RayTaskError in run_units
    and re-raise its ``cause``; ``ray.cancel`` the rest."""
    script = textwrap.dedent("""
        import ray
        from unicycle_env.train._args import run_cli
        from unicycle_env.train.distributed import run_units
        run_cli(lambda: run_units([(0, ("x",))], int, lambda k, r: None, ray="local",
                                  workers=1))
        ray.shutdown()
    """)
    r = subprocess.run([PY, "-c", script], cwd=ROOT, capture_output=True, text=True,
                       timeout=240)
    lines = [x for x in _errors(r.stderr) if x.startswith("error:")]
    assert lines == ["error: invalid literal for int() with base 10: 'x'"], lines


# =================================================================================================
# Part 2 — guards: attacks that held up (keep them)
# =================================================================================================

@pytest.mark.parametrize("name, batches", [("duplicate", [0, 0, 1, 2]),
                                           ("out_of_range", [0, 1, 2, 3]),
                                           ("negative", [-1, 0, 1, 2])])
def test_forged_batch_indices_are_refused(tmp_path, name, batches):
    code, _, _ = _forged(tmp_path, name, lambda s: s.update(batches=batches))
    assert code == 2


def test_old_count_checkpoint_of_a_deterministic_policy_resumes(tmp_path):
    """``"batches": <int>`` of the tracking policy (its batches do not depend on reseeding)."""
    code, out, ref = _forged(tmp_path, "count", lambda s: (
        s.update(batches=1), s.update(rows=[r for r in s["rows"] if r["episode"] < 2])))
    assert code == 0
    assert (out / "episodes.csv").read_text() == (ref / "episodes.csv").read_text()


def test_edited_checkpoint_without_rehash_is_refused(tmp_path):
    ref = tmp_path / "ref"
    assert ev.main(EVAL_TRACK + ["--out", str(ref)]) == 0
    p = ref / "checkpoint.json"
    data = json.loads(p.read_text())
    data["runs"]["none"]["rows"][0]["collision"] = 1.0  # edited, hash left as it was
    p.write_text(json.dumps(data))
    assert _main(EVAL_TRACK + ["--out", ref]) == 2


def _no_ray_env(tmp_path) -> dict:
    site = tmp_path / "noray"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text("import sys\nsys.modules['ray'] = None\n")
    return {"PYTHONPATH": str(site)}


@pytest.mark.parametrize("command", ["eval", "compare", "certify", "sweep"])
@pytest.mark.parametrize("where, message", [
    (["--ray", ""], "--ray must be local, auto or a cluster address"),
    (["--ray", "local", "--workers", "0"], "--workers must be >= 1"),
    (["--workers", "2"], "--workers is an option of --ray"),
    (["--ray", "local", "NO_RAY"], "--ray needs the 'distributed' extra")])
def test_ray_options_fail_in_one_line_before_any_work(tmp_path, command, where,
                                                            message):
    env = None
    if "NO_RAY" in where:
        where, env = where[:-1], _no_ray_env(tmp_path)
    config = tmp_path / "s.toml"
    config.write_text('[train]\nalgo = "ppo"\nenv = "crossing"\ntimesteps = 64\n')
    extra = ["--config", config] if command == "sweep" else []
    r = _cli([command, *extra, "--quiet", *where, "--out", tmp_path / "o"], env=env)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and message in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("policy, size", [
    pytest.param("resolve:random", ["--episodes", "5", "--batch", "2"], marks=pytest.mark.slow),
    pytest.param("random", ["--episodes", "3", "--batch", "8"], marks=pytest.mark.slow)])
def test_eval_on_ray_equals_here_with_filters_condition_and_figures(tmp_path, policy,
                                                                          size):
    argv = ["eval", "--policy", policy, "--scenario", "crossing", *size, "--max-steps", "25",
            "--shield", "none,avoidance,cbf-qp", "--condition", "delta-2x", "--seed", "7",
            "--quiet", "--trajectories"]
    for out, extra in (("here", []), ("ray", ["--ray", "local", "--workers", "2"])):
        r = _cli([*argv, *extra, "--out", tmp_path / out])
        assert r.returncode == 0, _errors(r.stderr)[-1:]
    assert _summary(tmp_path / "here" / "summary.json") == \
        _summary(tmp_path / "ray" / "summary.json")
    for name in ("episodes.csv", "trajectories_none.png", "trajectories_cbf-qp.png"):
        assert (tmp_path / "here" / name).read_bytes() == (tmp_path / "ray" / name).read_bytes()


@pytest.mark.slow  # CI time: run with -m slow
def test_eval_of_a_trained_ego_policy_on_ray_equals_here(models, tmp_path):
    argv = ["eval", "--policy", models[0], "--scenario", "crossing", "--episodes", "128",
            "--batch", "64", "--max-steps", "30", "--shield", "none", "--quiet"]
    for out, extra in (("here", []), ("ray", ["--ray", "local", "--workers", "2"])):
        r = _cli([*argv, *extra, "--out", tmp_path / out])
        assert r.returncode == 0, _errors(r.stderr)[-1:]
    assert (tmp_path / "here" / "episodes.csv").read_bytes() == \
        (tmp_path / "ray" / "episodes.csv").read_bytes()


@pytest.mark.slow  # CI time: run with -m slow
def test_kill_9_of_the_driver_then_resume_equals_an_uninterrupted_run(tmp_path):
    argv = ["eval", "--policy", "random", "--scenario", "crossing", "--episodes", "40",
            "--batch", "2", "--max-steps", "200", "--shield", "both", "--quiet"]
    assert _cli([*argv, "--out", tmp_path / "ref"]).returncode == 0
    cut = tmp_path / "cut"
    code = "import sys; from unicycle_env.train.cli import main; sys.exit(main(sys.argv[1:]))"
    p = subprocess.Popen([PY, "-c", code, *map(str, argv), "--out", str(cut)], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None:
        ck = cut / "checkpoint.json"
        if ck.exists() and sum(len(s["batches"]) for s in json.loads(
                ck.read_text())["runs"].values()) >= 5:
            break
        time.sleep(0.05)
    if p.poll() is not None:
        pytest.skip("the run finished before it could be killed")
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (cut / "summary.json").exists()
    assert _cli([*argv, "--out", cut]).returncode == 0
    assert (cut / "episodes.csv").read_bytes() == (tmp_path / "ref" / "episodes.csv").read_bytes()


# --- numba cache ----------------------------------------------------------------------------------
PROBE = textwrap.dedent("""
    import json, sys
    import numba
    import unicycle_env.world.kernels as A
    from unicycle_env.train.rollout import run_episodes
    from unicycle_env.train.evaluate import make_policy
    from unicycle_env.scenarios import make_scenario
    B = int(sys.argv[1])
    if len(sys.argv) > 2:
        A.PARALLEL_MIN_WORLDS = 10 ** 9
    sc = make_scenario("crossing")
    rows, _ = run_episodes(sc, make_policy("tracking", sc), shield="avoidance", episodes=B,
                           seed=0, batch=B, max_steps=40)
    try:
        layer = numba.threading_layer()
    except ValueError:
        layer = None
    stats = {k: [sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values())]
             for k, d in A.ENTRY_KERNELS.items()} if A.enabled() else {}
    print(json.dumps({"ret": repr(sum(r["return"] for r in rows)),
                      "margin": repr(min(r["min_margin"] for r in rows)),
                      "layer": layer, "stats": stats}))
""")


def _probe(cwd, *args, env=None) -> dict:
    r = subprocess.run([PY, "-c", PROBE, *map(str, args)], cwd=cwd, capture_output=True,
                       text=True, timeout=300, env={**os.environ, **(env or {})})
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # CI time: run with -m slow
def test_editing_a_terms_file_recompiles_and_runs_the_new_code(tmp_path):
    """A copy of the packages (its own __pycache__): the second process loads, an edit of
    unicycle_env/rewards.py recompiles and uses the new reward, the cache stays one entry per
    kernel."""
    shutil.copytree(ROOT / "unicycle_env", tmp_path / "unicycle_env",  # links as folders
                    ignore=shutil.ignore_patterns("__pycache__"))
    env = {"PYTHONPATH": str(tmp_path)}
    first = _probe(tmp_path, 4, env=env)
    second = _probe(tmp_path, 4, env=env)
    assert second["stats"]["run"] == [1, 0] and second["ret"] == first["ret"]
    cache = tmp_path / "unicycle_env" / "__pycache__"
    files = sorted(p.name for p in cache.glob("*.nb*"))
    rewards = tmp_path / "unicycle_env" / "rewards.py"
    rewards.write_text(rewards.read_text().replace("return (-w_tracking * error,",
                                                   "return (-2.0 * w_tracking * error,"))
    edited = _probe(tmp_path, 4, env=env)
    assert edited["stats"]["run"] == [0, 1], "stale compiled step after an edit"
    assert edited["ret"] != first["ret"]
    numpy = _probe(tmp_path, 4, env={**env, "UNICYCLE_BACKEND": "numpy"})
    assert float(numpy["ret"]) == pytest.approx(float(edited["ret"]), rel=1e-9)
    again = _probe(tmp_path, 4, env=env)
    assert again["stats"]["run"] == [1, 0]
    assert sorted(p.name for p in cache.glob("*.nb*")) == files  # bounded: no new files


@pytest.mark.slow  # CI time: run with -m slow
def test_serial_and_parallel_kernels_are_distinct_and_agree():
    par = _probe(ROOT, 64)
    ser = _probe(ROOT, 64, "serial")
    assert par["layer"] is not None and ser["layer"] is None  # the parallel one ran threads
    assert par["stats"]["run_parallel"][0] + par["stats"]["run_parallel"][1] == 1
    assert ser["stats"]["run"][0] + ser["stats"]["run"][1] == 1
    assert (par["ret"], par["margin"]) == (ser["ret"], ser["margin"])


def test_every_entry_kernel_carries_the_source_stamp():
    from unicycle_env.world import kernels as _accel

    if not _accel.enabled():
        pytest.skip("numba off")
    for name, d in _accel.ENTRY_KERNELS.items():
        assert d._cache._cache_file._source_stamp == _accel.SOURCE_STAMP, name
    assert {Path(f).name for f in _accel._SOURCES} >= {"rewards.py", "dynamics.py", "qp2.py",
                                                       "cbf.py", "avoidance.py", "tracking.py"}


@pytest.mark.slow  # CI time: run with -m slow
def test_numba_cache_dir_is_honoured(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "nc")}
    _probe(ROOT, 4, env=env)
    assert _probe(ROOT, 4, env=env)["stats"]["run"] == [1, 0]
    assert any((tmp_path / "nc").rglob("*.nbi"))


@pytest.mark.slow  # CI time: run with -m slow
def test_sweep_local_then_ray_then_local_skips_finished_trials(tmp_path):
    config = tmp_path / "sweep.toml"
    config.write_text(SWEEP.replace("seed = [0]", "seed = [0, 1]"))
    out = tmp_path / "s"
    r = _cli(["sweep", "--config", config, "--out", out, "--quiet"])
    assert r.returncode == 0
    shutil.rmtree(out / "trials" / "1-seed=1")  # one trial lost: redone on Ray
    r = _cli(["sweep", "--config", config, "--out", out, "--ray", "local", "--workers", "1"])
    assert r.returncode == 0 and "1 of 2 trials to run on Ray" in r.stderr
    r = _cli(["sweep", "--config", config, "--out", out, "--quiet"])
    assert r.returncode == 0 and r.stderr.count("skipped (finished)") == 2
    rows = list(csv.DictReader((out / "sweep.csv").read_text().splitlines()))
    assert [row["status"] for row in rows] == ["done", "done"]
    config.write_text(SWEEP.replace("seed = [0]", "seed = [0, 2]"))  # another sweep, same --out
    r = _cli(["sweep", "--config", config, "--out", out, "--quiet"])
    assert r.returncode == 2 and "--overwrite" in r.stderr


@pytest.mark.parametrize("grid, message", [
    ('"hp." = [1]', "must be an option of unicycle train"),
    ("n_envs = [true]", "n_envs must be an integer"),
    ('engine = ["sb3", "benchmarl"]', "benchmarl"),
    ("seed = [1, 1]", "lists 1 twice"),
])
def test_sweep_grid_edge_cases_fail_before_any_work(tmp_path, grid, message):
    config = tmp_path / "sweep.toml"
    config.write_text(SWEEP.replace("seed = [0]", grid))
    r = _cli(["sweep", "--config", config, "--out", tmp_path / "s", "--quiet"])
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (tmp_path / "s" / "trials").exists()


def test_an_empty_grid_is_one_trial(tmp_path):
    from unicycle_env.train import sweep as sw

    config = tmp_path / "sweep.toml"
    config.write_text(SWEEP.replace("[grid]\nseed = [0]\n", "[grid]\n"))
    assert [t["name"] for t in sw.trials(sw.read_sweep(str(config)))] == ["0"]


def test_a_random_batch_depends_on_seed_and_index_alone():
    from unicycle_env.agents.base import RandomPolicy

    spec = ev.unit_spec(ev.EvalArgs(policy="resolve:random", scenario="crossing", episodes=6,
                                    batch=2, max_steps=20))
    whole = [r for c in (2, 0, 1) for r in ev.run_unit(spec, "none", c)["rows"]]
    ev._UNIT_SETUP.clear()
    alone = ev.run_unit(spec, "none", 1)["rows"]
    assert json.dumps(alone) == json.dumps([r for r in whole if r["episode"] in (2, 3)])
    a, b = RandomPolicy(3), RandomPolicy(3)
    a.reseed(5)
    b.act(np.zeros((4, 3)), True)
    b.reseed(5)
    assert np.array_equal(a.act(np.zeros((4, 3)), True), b.act(np.zeros((4, 3)), True))
