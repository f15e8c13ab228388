"""unicycle train / compare, the SB3 adapter, learned policies and normalisation."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from unicycle_env.agents.learned import LearnedPolicy, load_policy, normalize_observation  # noqa: E402
from unicycle_env.envs.vector import TrackingVectorEnv  # noqa: E402
from unicycle_env.train import compare as compare_cli  # noqa: E402
from unicycle_env.train import train as train_cli  # noqa: E402
from unicycle_env.train.sb3 import (  # noqa: E402
    DEFAULTS,
    SB3VecEnv,
    normalization_state,
    resolve_hyperparameters,
)

pytestmark = pytest.mark.e2e  # training runs (SB3) and their comparisons

TINY = {"ppo": ["--hp", "n_steps=32", "--hp", "batch_size=64", "--hp", "net_arch=[16,16]"],
        "sac": ["--hp", "learning_starts=40", "--hp", "batch_size=32",
                "--hp", "net_arch=[16,16]"],
        "td3": ["--hp", "learning_starts=40", "--hp", "batch_size=32",
                "--hp", "net_arch=[16,16]"]}


def _train(tmp_path, algo, *extra, name="run"):
    """A tiny run; an ``--hp`` of ``extra`` replaces TINY's of the same key (a key given twice
    is refused)."""
    out = tmp_path / name
    given = {v.split("=")[0] for k, v in zip(extra, extra[1:], strict=False) if k == "--hp"}
    tiny = [a for k, v in zip(TINY[algo][::2], TINY[algo][1::2], strict=True)
            if v.split("=")[0] not in given for a in (k, v)]
    code = train_cli.main(["--algo", algo, "--env", "clutter", "--n-envs", "2", "--quiet",
                           "--out", str(out), *tiny, *extra])
    return code, out


# --- hyperparameters ---------------------------------------------------------------------
def test_hyperparameter_table_and_overrides(tmp_path):
    hp = resolve_hyperparameters("ppo", {"learning_rate": 1e-4}, {"net_arch": [8, 8]})
    assert hp["learning_rate"] == 1e-4 and hp["net_arch"] == [8, 8]
    assert hp["n_steps"] == DEFAULTS["ppo"]["n_steps"]
    with pytest.raises(ValueError, match="unknown hyperparameter 'buffer_size' for ppo"):
        resolve_hyperparameters("ppo", {"buffer_size": 10})
    with pytest.raises(ValueError, match="'n_steps' of ppo must be an integer"):
        resolve_hyperparameters("ppo", {"n_steps": 1.5})
    with pytest.raises(ValueError, match="'net_arch'"):
        resolve_hyperparameters("sac", {"net_arch": [0]})
    with pytest.raises(ValueError, match="algo must be one of"):
        resolve_hyperparameters("dqn")


def test_config_file_tables_and_cli_errors(tmp_path, capsys):
    cfg = tmp_path / "hp.toml"
    cfg.write_text("[ppo]\nlearning_rate = 0.001\n[sac]\nbuffer_size = 5\n")
    assert train_cli._read_config(str(cfg), "ppo") == {"learning_rate": 0.001}
    bad = tmp_path / "bad.toml"
    bad.write_text("gamma = 0.9\nwhatever = 3\n")
    code = train_cli.main(["--config", str(bad), "--out", str(tmp_path / "x"), "--quiet"])
    assert code == 2 and "unknown hyperparameter 'whatever'" in capsys.readouterr().err
    code = train_cli.main(["--env", "nowhere", "--out", str(tmp_path / "y"), "--quiet"])
    assert code == 2 and "--env must be" in capsys.readouterr().err
    code = train_cli.main(["--hp", "oops", "--out", str(tmp_path / "z"), "--quiet"])
    assert code == 2 and "KEY=VALUE" in capsys.readouterr().err
    code = train_cli.main(["--option", "n_agents=3", "--out", str(tmp_path / "w"), "--quiet"])
    assert code == 2 and "n_agents" in capsys.readouterr().err  # circle has no n_agents


# --- the SB3 adapter ---------------------------------------------------------------------
def test_same_step_autoreset_with_time_limit_flags():
    venv = TrackingVectorEnv(3, "circle", max_episode_steps=4)
    sb = SB3VecEnv(venv)
    sb.seed(0)
    sb.reset()
    for k in range(4):
        obs, r, done, infos = sb.step(np.zeros((3, 2)))
        assert done.all() == (k == 3)
    assert all(i["TimeLimit.truncated"] for i in infos)
    final = np.stack([i["terminal_observation"] for i in infos])
    assert not np.array_equal(final, obs)  # obs is the first of the next episode
    np.testing.assert_array_equal(venv.world.t, 0.0)


def test_termination_is_not_a_time_out():
    venv = TrackingVectorEnv(2, "paper-example1", max_episode_steps=5000,
                             action_type="wheel_torque")
    sb = SB3VecEnv(venv)
    sb.reset()
    for _ in range(5000):  # full torque on one wheel: the vehicle spins up and over-speeds
        obs, r, done, infos = sb.step(np.tile([1.0, -1.0], (2, 1)))
        if done.any():
            break
    assert done.all()
    assert not any(i["TimeLimit.truncated"] for i in infos)


def test_shared_policy_env_matches_the_pettingzoo_env():
    from unicycle_env import multi_v0

    vec = TrackingVectorEnv(1, "crossing", agents="all", shield=True, n_agents=3)
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True)
    ov, _ = vec.reset(seed=4)
    op, _ = par.reset(seed=4)
    names = par.possible_agents
    np.testing.assert_array_equal(ov, np.stack([op[a] for a in names]))
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = rng.uniform(-1, 1, (3, 2))
        ov, rv, tv, uv, _ = vec.step(a)
        op, rp, tp, up, _ = par.step({n: a[i] for i, n in enumerate(names)})
        np.testing.assert_array_equal(ov, np.stack([op[n] for n in names]))
        np.testing.assert_array_equal(rv, [rp[n] for n in names])
        assert list(tv) == [tp[n] for n in names]
        if tv.any():
            break


# --- normalisation -----------------------------------------------------------------------
def test_frozen_normalisation_equals_vecnormalize():
    from stable_baselines3.common.vec_env import VecNormalize

    sb = SB3VecEnv(TrackingVectorEnv(4, "clutter"))
    vn = VecNormalize(sb, clip_obs=10.0)
    vn.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        vn.step(rng.uniform(-1, 1, (4, 2)))
    state = normalization_state(vn)
    json.dumps(state)  # plain numbers
    raw = vn.get_original_obs()
    vn.training = False
    np.testing.assert_allclose(normalize_observation(state, raw), vn.normalize_obs(raw),
                               rtol=1e-6, atol=1e-6)
    assert normalize_observation(None, raw) is raw


# --- training, checkpoints, resume -------------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_smoke_training_and_resume(tmp_path, algo):
    code, out = _train(tmp_path, algo, "--timesteps", "128", "--checkpoint-every", "64",
                       "--shield", "on")
    assert code == 0
    run = json.loads((out / "run.json").read_text())
    assert run["timesteps"] >= 128 and run["trained_through_shield"] is True
    args = json.loads((out / "args.json").read_text())
    assert args["options"]["algo"] == algo and args["hyperparameters"]["net_arch"] == [16, 16]
    latest = json.loads((out / "checkpoints" / "latest.json").read_text())
    assert latest["timesteps"] == run["timesteps"]
    if algo != "ppo":
        assert (out / "checkpoints" / latest["replay_buffer"]).exists()
    assert (out / "tb").is_dir()
    code = train_cli.main(["--resume", str(out), "--timesteps", "256", "--quiet"])
    assert code == 0
    run2 = json.loads((out / "run.json").read_text())
    assert 256 <= run2["timesteps"] < 256 + 128
    policy = load_policy(out)
    assert isinstance(policy, LearnedPolicy) and policy.action_type == "acceleration"
    a, _ = policy.predict(np.zeros((5, policy.obs_dim), np.float32))
    assert a.shape == (5, 2) and np.all(np.abs(a) <= 1)
    b, _ = policy.predict(np.zeros((5, policy.obs_dim), np.float32))
    np.testing.assert_array_equal(a, b)  # deterministic by default


def test_an_existing_run_is_not_overwritten(tmp_path, capsys):
    code, out = _train(tmp_path, "ppo", "--timesteps", "64")
    assert code == 0
    code, _ = _train(tmp_path, "ppo", "--timesteps", "64")
    assert code == 2 and "--resume" in capsys.readouterr().err


@pytest.mark.e2e  # a killed training process
def test_killed_run_resumes_from_its_last_checkpoint(tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "unicycle_env.train.train", "--algo", "ppo", "--env", "circle",
           "--n-envs", "2", "--timesteps", "1000000", "--checkpoint-every", "64", "--quiet",
           "--out", str(out), *TINY["ppo"]]
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    latest = out / "checkpoints" / "latest.json"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if latest.exists() and json.loads(latest.read_text())["timesteps"] >= 192:
                break
            time.sleep(0.2)
        else:
            pytest.fail("no checkpoint within 120 s")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = json.loads(latest.read_text())["timesteps"]
    assert not (out / "run.json").exists()
    target = done + 128
    assert train_cli.main(["--resume", str(out), "--timesteps", str(target), "--quiet"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["timesteps"] == target  # from the checkpoint, nothing counted twice
    hist = json.loads(latest.read_text())["history"]
    steps = [h["timesteps"] for h in hist]
    assert steps == sorted(steps) and steps[-1] == target


# --- loading errors ----------------------------------------------------------------------
def test_load_policy_rejects_foreign_and_broken_files(tmp_path):
    import zipfile

    junk = tmp_path / "junk.zip"
    with zipfile.ZipFile(junk, "w") as zf:
        zf.writestr("hello.txt", "hi")
    with pytest.raises(ValueError, match="not an SB3 model"):
        load_policy(junk)
    (tmp_path / "text.zip").write_text("not a zip")
    with pytest.raises(ValueError, match="not an SB3 model file"):
        load_policy(tmp_path / "text.zip")
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_policy(run)
    (run / "run.json").write_text(json.dumps({"schema_version": 0}))
    with pytest.raises(ValueError, match="schema version 0"):
        load_policy(run)


def test_learned_policy_checks_the_observation_size(tmp_path):
    code, out = _train(tmp_path, "ppo", "--timesteps", "64", "--n-neighbours", "2")
    policy = load_policy(out)
    assert policy.n_neighbours == 2 and policy.obs_dim == 16 + 4 * 2
    with pytest.raises(ValueError, match="observations of size 24"):
        policy.predict(np.zeros((1, 32), np.float32))


# --- compare -----------------------------------------------------------------------------
def test_compare_table_and_plots(tmp_path):
    code, run = _train(tmp_path, "ppo", "--timesteps", "64")
    out = tmp_path / "cmp"
    code = compare_cli.main(["--policies", f"tracking,zero,{run}", "--scenarios",
                             "clutter,intruder", "--episodes", "2", "--max-steps", "60",
                             "--out", str(out), "--quiet"])
    assert code == 0
    data = json.loads((out / "compare.json").read_text())
    keys = {(r["policy"], r["scenario"], r["shield"]) for r in data["runs"]}
    assert len(keys) == 3 * 2 * 2 and ("run", "intruder", "none") in keys
    table = (out / "compare.md").read_text()
    assert table.count("\n") == 2 + 12
    assert (out / "compare.csv").read_text().count("\n") == 1 + 12
    for png in ("safety_vs_tracking.png", "intervention.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"


def test_eval_takes_scenario_options(tmp_path):
    from unicycle_env.train import evaluate as eval_cli

    out = tmp_path / "ev"
    assert eval_cli.main(["--scenario", "crossing", "--option", "n_agents=3", "--episodes",
                          "1", "--max-steps", "20", "--out", str(out), "--quiet"]) == 0
    rows = (out / "episodes.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2 * 3  # shield on and off, three vehicles each



def test_resume_of_a_broken_run_is_a_clear_error(tmp_path, capsys):
    run = tmp_path / "r"
    run.mkdir()
    assert train_cli.main(["--resume", str(run), "--quiet"]) == 2
    assert "args.json not found" in capsys.readouterr().err
    (run / "args.json").write_text("\x00\x01")
    assert train_cli.main(["--resume", str(run), "--quiet"]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_resume_refuses_checkpoints_it_did_not_write(tmp_path, capsys):
    """A run resumes only from its own checkpoint files: another run's model zip copied over
    one of them, or another run's whole checkpoint folder, is refused before any step."""
    import shutil

    code, a = _train(tmp_path, "ppo", "--timesteps", "64", "--checkpoint-every", "32",
                     name="a")
    assert code == 0
    code, b = _train(tmp_path, "ppo", "--timesteps", "64", "--checkpoint-every", "32",
                     "--seed", "1", name="b")
    assert code == 0
    entry = json.loads((a / "checkpoints" / "latest.json").read_text())
    assert len(entry["run"]) == 64 and set(entry["file_sha256"]) == {"model", "normalization"}
    mine = a / "checkpoints" / entry["model"]
    kept = mine.read_bytes()
    theirs = json.loads((b / "checkpoints" / "latest.json").read_text())["model"]
    shutil.copyfile(b / "checkpoints" / theirs, mine)
    assert train_cli.main(["--resume", str(a), "--timesteps", "128", "--quiet"]) == 2
    assert "not the one this run wrote" in capsys.readouterr().err
    mine.write_bytes(kept)
    shutil.rmtree(a / "checkpoints")
    shutil.copytree(b / "checkpoints", a / "checkpoints")
    assert train_cli.main(["--resume", str(a), "--timesteps", "128", "--quiet"]) == 2
    assert "checkpoint of another run" in capsys.readouterr().err
    # The same options, other hyperparameters: another run too.
    code, c = _train(tmp_path, "ppo", "--timesteps", "64", "--checkpoint-every", "32",
                     "--hp", "learning_rate=0.0001", name="c")
    assert code == 0
    shutil.rmtree(a / "checkpoints")
    shutil.copytree(c / "checkpoints", a / "checkpoints")
    assert train_cli.main(["--resume", str(a), "--timesteps", "128", "--quiet"]) == 2
    assert "checkpoint of another run" in capsys.readouterr().err


def test_reward_only_normalisation_trains_and_loads(tmp_path):
    code, out = _train(tmp_path, "ppo", "--timesteps", "64", "--hp", "normalize_obs=false")
    assert code == 0
    policy = load_policy(out)
    obs = np.ones((2, policy.obs_dim), np.float32)
    assert normalize_observation(policy.normalization, obs) is obs


@pytest.mark.parametrize("extra,needle", [
    (["--hp", "batch_size=1"], "rejected the hyperparameters"),
    (["--option", "control_dt=0.1"], "control_dt"),
    (["--option", "shield=true"], "shield"),
    (["--timesteps", "0"], "--timesteps"),
])
def test_bad_runs_fail_cleanly_and_leave_no_run(tmp_path, capsys, extra, needle):
    code, out = _train(tmp_path, "ppo", *extra)
    assert code == 2 and needle in capsys.readouterr().err
    assert not (out / "args.json").exists()


def test_config_with_a_non_table_section(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("ppo = 3\n")
    code = train_cli.main(["--config", str(cfg), "--out", str(tmp_path / "x"), "--quiet"])
    assert code == 2 and "must be a table" in capsys.readouterr().err


def test_resume_keeps_the_env_generator(tmp_path, monkeypatch):
    code, out = _train(tmp_path, "ppo", "--timesteps", "64")
    entry = json.loads((out / "checkpoints" / "latest.json").read_text())
    seen = {}
    real = train_cli.make_training_env

    def spy(options, hp):
        env, sb, norm = real(options, hp)
        orig = sb.venv.reset

        def reset(*, seed=None, options=None):
            seen.setdefault("state", sb.venv.rng_state)
            seen["seed"] = seed
            return orig(seed=seed, options=options)

        sb.venv.reset = reset
        return env, sb, norm

    monkeypatch.setattr(train_cli, "make_training_env", spy)
    assert train_cli.main(["--resume", str(out), "--timesteps", "128", "--quiet"]) == 0
    assert seen["seed"] is None and seen["state"] == entry["env_rng"]
