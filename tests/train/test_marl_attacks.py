"""Adversarial checks of the flat infos, the batched TorchRL env, the termination penalty and
``unicycle train --engine benchmarl`` (issue 15).

Ten of them reproduced defects the review found (their docstrings describe the defect; they
pass since the fix); the others passed from the start and are kept as guards. Runs are tiny:
one BenchMARL run of 60 frames (module fixture), worlds of a few vehicles, a few dozen steps.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import unicycle_env  # noqa: F401  (registers the ids)
from tests.helpers import run_unicycle
from unicycle_env import multi_v0
from unicycle_env.agents.learned import BenchMARLPolicy, load_policy
from unicycle_env.envs.shield import ShieldParallelWrapper, ShieldWrapper
from unicycle_env.envs.torchrl_env import TorchRLTrackingEnv
from unicycle_env.envs.vector import TrackingVectorEnv
from unicycle_env.safety import SafetyFilter, register_filter
from unicycle_env.safety.base import unregister_filter
from unicycle_env.train import cli, marl

TRACKING = "unicycle_env/Tracking-v0"


# --- flat infos: a plugin filter with integer and boolean diagnostics, on every path ---------
@pytest.fixture
def counting_filter():
    """A registered filter whose diagnostics are an int32 count and a bool flag (the world
    must report both as float64, at reset and at every step)."""

    class Counting(SafetyFilter):
        diagnostics = ("n_sensed", "any_sensed")

        def filter(self, inputs):
            near = inputs.sensed.any(axis=-1) & inputs.on
            u = np.where(near[..., None], -inputs.k[:, None] * inputs.z_dot, inputs.u_nominal)
            return u, {"active": near,
                       "n_sensed": inputs.sensed.sum(axis=-1).astype(np.int32),
                       "any_sensed": inputs.sensed.any(axis=-1)}

    register_filter("attack-counting", Counting)
    yield "attack-counting"
    unregister_filter("attack-counting")


def _strict(info: dict) -> dict:
    """``{key: (type, dtype, shape)}``, asserting the documented types: ``np.float64``
    scalars, 0-d bool arrays, 1-d float arrays (nested dicts recursively)."""
    sig = {}
    for key, value in info.items():
        if isinstance(value, dict):
            sig[key] = _strict(value)
            continue
        ok = (type(value) is np.float64 or (isinstance(value, np.ndarray) and (
            (value.ndim == 0 and value.dtype == bool) or (value.ndim == 1
                                                          and value.dtype == np.float64))))
        assert ok, f"{key}: {type(value).__name__} {value!r}"
        sig[key] = (type(value).__name__, np.asarray(value).dtype.str, np.shape(value))
    return sig


@pytest.mark.parametrize("info_format", ["flat", "nested"])
@pytest.mark.parametrize("path", ["inside", "wrapper-fallback"])
def test_single_env_plugin_diagnostics_keep_the_reset_signature(counting_filter, path,
                                                                info_format):
    kw = dict(scenario="intruder", action_type="wheel_torque", info_format=info_format,
              max_episode_steps=25)
    env = (gym.make(TRACKING, shield=counting_filter, **kw) if path == "inside"
           else ShieldWrapper(gym.make(TRACKING, **kw), counting_filter))
    _, info = env.reset(seed=0)
    reset = _strict(info)
    for _ in range(25):
        _, _, term, trunc, info = env.step(np.array([1.0, -1.0], np.float32))
        assert _strict(info) == reset
        if term or trunc:
            _, info = env.reset()
            assert _strict(info) == reset


@pytest.mark.parametrize("fallback", [False, True])
def test_parallel_env_shielded_subset_keeps_the_reset_signature(counting_filter, fallback):
    from pettingzoo.utils.wrappers import BaseParallelWrapper

    env = multi_v0.parallel_env(scenario="crossing", n_agents=2, max_steps=15,
                                action_type="wheel_torque")
    if fallback:
        env = BaseParallelWrapper(env)
    env = ShieldParallelWrapper(env, counting_filter, shielded_agents="robot_1")
    _, infos = env.reset(seed=0)
    reset = {a: _strict(i) for a, i in infos.items()}
    assert reset["robot_0"] == reset["robot_1"]
    while env.agents:
        _, _, _, _, infos = env.step({a: np.array([1.0, -0.5], np.float32) for a in env.agents})
        assert {a: _strict(i) for a, i in infos.items()} == reset


# --- the batched TorchRL env -----------------------------------------------------------------
@pytest.mark.parametrize("config", [
    dict(scenario="clutter"),  # N = 1, obstacles
    dict(scenario="intruder", shield=True),  # a mover
    dict(scenario="crossing", n_agents=2, action_type="wheel_torque"),
    dict(scenario="crossing", n_agents=3, shield="cbf-qp"),
    dict(scenario="crossing", n_agents=2, max_steps=1),
    dict(scenario="swap", n_agents=2, termination_penalty=True, termination_discount=0.9),
])
def test_torchrl_env_specs_in_unusual_configs(config):
    env = TorchRLTrackingEnv(2, **config)
    check_env_specs(env, seed=0)
    td = env.rollout(12, break_when_any_done=False)
    assert env.full_observation_spec.is_in(
        td[:, -1]["next"].select(*env.full_observation_spec.keys(True, True)))


def test_torchrl_env_equals_the_vector_env_across_episode_ends():
    """TorchRL's step_and_maybe_reset against TrackingVectorEnv(agents="all", SAME_STEP):
    one world over-speeds again and again, the others are truncated; same numbers."""
    B, N = 3, 2
    kw = dict(n_agents=N, action_type="wheel_torque", noise=0.05)
    env = TorchRLTrackingEnv(B, "crossing", max_steps=12, **kw)
    venv = TrackingVectorEnv(B, "crossing", agents="all", max_episode_steps=12,
                             autoreset_mode="SAME_STEP", **kw)
    env.set_seed(4)
    td = env.reset()
    obs, _ = venv.reset(seed=4)
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(40):
        a = rng.uniform(-0.3, 0.3, (B, N, 2)).astype(np.float32)
        if t % 10 < 6:
            a[0] = [1.0, -1.0]  # world 0 spins up until it over-speeds
        np.testing.assert_array_equal(td["agents", "observation"].numpy().reshape(B * N, -1),
                                      obs)
        td["agents", "action"] = torch.from_numpy(a)
        out, td = env.step_and_maybe_reset(td)
        obs, rew, te, tr, inf = venv.step(a.reshape(-1, 2).astype(np.float64))
        np.testing.assert_allclose(out["next", "agents", "reward"].numpy().reshape(-1), rew,
                                   rtol=1e-6)
        np.testing.assert_array_equal(out["next", "terminated"].numpy().ravel(),
                                      te.reshape(B, N)[:, 0])
        np.testing.assert_array_equal(out["next", "truncated"].numpy().ravel(),
                                      tr.reshape(B, N)[:, 0])
        if (te | tr).any():
            ends += 1
            final = np.stack([inf["final_obs"][k] if inf["_final_obs"][k] else obs[k]
                              for k in range(B * N)])
            np.testing.assert_array_equal(
                out["next", "agents", "observation"].numpy().reshape(B * N, -1), final)
    assert ends >= 5


def test_torchrl_env_rejects_non_finite_actions_and_clips_out_of_range():
    env = TorchRLTrackingEnv(2, "crossing", n_agents=2)
    env.set_seed(0)
    for bad in (float("nan"), float("inf")):
        td = env.reset()
        td["agents", "action"] = torch.full((2, 2, 2), bad)
        with pytest.raises(ValueError, match="finite"):
            env.step(td)
    td = env.reset()
    td["agents", "action"] = torch.full((2, 2, 2), 5.0)
    big = env.step(td)["next", "agents", "info", "shield_u_nominal"]
    td = env.reset()
    td["agents", "action"] = torch.full((2, 2, 2), 1.0)
    one = env.step(td)["next", "agents", "info", "shield_u_nominal"]
    torch.testing.assert_close(big, one)


def test_unseeded_torchrl_envs_play_different_episodes():
    """Without set_seed every TorchRLTrackingEnv plays the same episodes: building the specs
    resets the vector env with seed=0 (multi_v0 and TrackingVectorEnv draw fresh entropy)."""
    a, b = TorchRLTrackingEnv(2, "clutter"), TorchRLTrackingEnv(2, "clutter")
    assert not torch.equal(a.reset()["agents", "observation"],
                           b.reset()["agents", "observation"])


def test_an_all_false_reset_mask_resets_nothing():
    """A ``_reset`` of all False is a valid TorchRL partial reset (no world to reset); it
    raises a ValueError about ``options['reset_mask']``, an argument the caller never gave."""
    env = TorchRLTrackingEnv(3, "crossing", n_agents=2)
    env.set_seed(0)
    td = env.reset()
    td["agents", "action"] = torch.full((3, 2, 2), 0.5)
    td = env.step(td)["next"]
    out = env.reset(td.clone().set("_reset", torch.zeros(3, 1, dtype=torch.bool)))
    torch.testing.assert_close(out["agents", "observation"], td["agents", "observation"])


def test_the_torchrl_env_refuses_boolean_actions():
    """Every other env refuses boolean actions (unicycle_env.actions.check_action); the
    TorchRL env casts them to 0/1 floats before the check."""
    env = TorchRLTrackingEnv(2, "crossing", n_agents=2)
    td = env.reset()
    td["agents", "action"] = torch.ones(2, 2, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match="real numbers"):
        env.step(td)


def test_the_torchrl_env_refuses_a_wrong_action_layout():
    """An action of shape (B, 2, N) (transposed) has B·N·2 numbers and is reshaped into
    (B·N, 2) rows without a word: vehicles get each other's actions."""
    B, N = 2, 3
    env = TorchRLTrackingEnv(B, "crossing", n_agents=N)
    env.reset()
    td = TensorDict({"agents": TensorDict({"action": torch.zeros(B, 2, N)}, batch_size=[B])},
                    batch_size=[B])
    with pytest.raises(ValueError, match="shape"):
        env.step(td)


# --- the termination penalty -----------------------------------------------------------------
def _penalty_run(gamma, action_type, action, max_steps, mode="SAME_STEP", **opts):
    """Rows ``(terminated, truncated, penalty, expected)`` of every step of two identical
    vector envs, with and without the penalty, under constant actions."""
    kw = dict(agents=opts.pop("agents", "ego"), action_type=action_type,
              max_episode_steps=max_steps, autoreset_mode=mode, **opts)
    scenario = "crossing" if kw["agents"] == "all" else "circle"
    on = TrackingVectorEnv(2, scenario, termination_penalty=True, termination_discount=gamma,
                           **kw)
    off = TrackingVectorEnv(2, scenario, **kw)
    on.reset(seed=3)
    off.reset(seed=3)
    episode = np.zeros(on.num_envs, int)
    rows = []
    for _ in range(2 * max_steps):
        a = np.tile(np.asarray(action, float), (on.num_envs, 1))
        o1, r1, te, tr, info = on.step(a)
        o2, r2, te2, tr2, _ = off.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(te, te2)
        np.testing.assert_array_equal(tr, tr2)
        episode += 1
        left = max_steps - episode
        steps = left if gamma == 1.0 else (1.0 - gamma ** left) / (1.0 - gamma)
        err = (info["final_info"] if "final_info" in info else info)["tracking_error"]
        rows.append((te, tr, r1 - r2, np.where(te, -steps * err, 0.0)))  # w_tracking = 1
        episode = np.where(te | tr, 0, episode)
    return rows


@pytest.mark.parametrize("gamma, agents", [(1.0, "ego"), (0.9, "ego"), (0.99, "all")])
def test_termination_penalty_is_the_discounted_tracking_penalty_of_the_steps_left(gamma,
                                                                                  agents):
    extra = {"n_agents": 2} if agents == "all" else {}
    rows = _penalty_run(gamma, "wheel_torque", [1.0, -1.0], 20, agents=agents, **extra)
    assert any(te.any() for te, *_ in rows)  # over-speed terminations happened
    for te, _tr, penalty, expected in rows:
        np.testing.assert_allclose(penalty, expected, rtol=1e-9, atol=1e-12)
        assert (penalty[~te] == 0).all() and (penalty[te] < 0).all()


def test_termination_penalty_never_on_truncation_nor_on_the_last_step():
    for te, _tr, penalty, _ in _penalty_run(1.0, "acceleration", [0.3, 0.3], 8):
        assert not te.any() and (penalty == 0).all()
    rows = _penalty_run(1.0, "wheel_torque", [1.0, -1.0], 4)  # over-speeds at step 4 of 4
    assert rows[3][0].all() and (rows[3][2] == 0).all()


@pytest.mark.parametrize("kw, error", [
    (dict(termination_penalty=True), ValueError),  # no max_episode_steps
    (dict(termination_penalty=1, max_episode_steps=5), TypeError),
    (dict(termination_penalty=True, max_episode_steps=5, termination_discount=0), ValueError),
    (dict(termination_penalty=True, max_episode_steps=5, termination_discount=1.5),
     ValueError),
    (dict(termination_penalty=True, max_episode_steps=5, termination_discount=float("nan")),
     ValueError),
    (dict(termination_penalty=True, max_episode_steps=5, termination_discount=True),
     ValueError),
])
def test_termination_penalty_arguments_are_checked(kw, error):
    with pytest.raises(error, match="termination_"):
        TrackingVectorEnv(1, "circle", **kw)


def test_gamma_zero_is_taken_without_the_termination_penalty():
    """``--hp gamma=0.0`` (a myopic learner) fails with "termination_discount must be a
    number in (0, 1]" although --termination-penalty is off: the CLI always passes the run's
    gamma as the discount, and the env checks it even when the penalty is off."""
    from unicycle_env.train.train import make_training_env

    options = dict(n_envs=1, scenario="circle", scenario_options={}, agents="ego",
                   shield="none", action_type="acceleration", n_neighbours=4,
                   max_episode_steps=10, termination_penalty=False)
    env, _, _ = make_training_env(options, {"gamma": 0.0, "normalize_obs": False,
                                            "normalize_reward": False})
    env.close()


# --- BenchMARL hyperparameters ---------------------------------------------------------------
@pytest.mark.parametrize("override", [
    {"num_cells": ["a"]}, {"num_cells": [8.5]},
    {"on_policy_collected_frames_per_batch": 60.5}, {"on_policy_minibatch_size": 0},
])
def test_hyperparameters_of_a_wrong_type_or_value_are_refused(override):
    """Each of these passes resolve_hyperparameters, then ``unicycle train`` dies with a
    Python traceback (TypeError in torch, ZeroDivisionError in BenchMARL; exit 1, the last
    after args.json is written) instead of the one-line error and exit status 2."""
    with pytest.raises(ValueError, match=next(iter(override))):
        marl.resolve_hyperparameters("mappo", 3, override)


# --- a BenchMARL run (one tiny run for the module) -------------------------------------------
TINY = ["--engine", "benchmarl", "--env", "crossing", "--option", "n_agents=3", "--n-envs", "3",
        "--max-episode-steps", "20", "--checkpoint-every", "60", "--quiet",
        "--hp", "on_policy_collected_frames_per_batch=60", "--hp", "on_policy_minibatch_size=30",
        "--hp", "on_policy_n_minibatch_iters=1", "--hp", "num_cells=[8]"]


@pytest.fixture(scope="module")
def team_run(tmp_path_factory):
    """A MAPPO run of 60 frames with one set of parameters per agent, trained with a
    *relative* --out (as in the README: ``--out runs/mappo``)."""
    root = tmp_path_factory.mktemp("team")
    here = os.getcwd()
    os.chdir(root)
    try:
        code = cli.main(["train", "--algo", "mappo", "--timesteps", "60", "--out", "run",
                         "--hp", "share_policy_params=false", *TINY])
    finally:
        os.chdir(here)
    assert code == 0
    return root / "run"


def test_the_tensorboard_link_holds_with_a_relative_out(team_run):
    """``tb`` points at ``../benchmarl/...`` relative to the run folder: outside it."""
    tb = team_run / "tb"
    assert tb.is_symlink() or tb.is_dir()
    assert tb.resolve().is_dir(), f"tb -> {os.readlink(tb)} does not exist"


def test_resume_takes_only_the_runs_own_checkpoints(team_run, tmp_path):
    """``latest_checkpoint`` takes the most frames over every experiment under benchmarl/,
    and a new run does not refuse an --out holding a foreign benchmarl/ folder (claim_out
    does not list it): a resume then restores the other run's weights."""
    run = tmp_path / "run"
    shutil.copytree(team_run, run, symlinks=True)
    foreign = run / "benchmarl" / "foreign" / "checkpoints"
    foreign.mkdir(parents=True)
    (foreign / "checkpoint_600.pt").write_bytes(b"not ours")
    from unicycle_env.train.io import read_json

    own = read_json(run / "run.json", "run")["experiment_folder"]
    assert marl.latest_checkpoint(run).is_relative_to(run / own)


def test_benchmarl_policy_predicts_deterministically_by_default(team_run):
    """load_policy's policies act deterministically by default (unicycle_env.agents.learned); the
    SB3 LearnedPolicy overrides predict for it, BenchMARLPolicy inherits ArrayPolicy's False."""
    policy = load_policy(team_run)
    obs = np.random.default_rng(0).normal(size=(6, policy.obs_dim)).astype(np.float32)
    np.testing.assert_array_equal(policy.predict(obs)[0],
                                  policy.predict(obs, deterministic=True)[0])


def test_a_per_agent_policy_refuses_another_team_size(team_run):
    """A policy with one set of parameters per agent (N = 3) on a 2-vehicle scenario: with
    --batch 2 (4 rows) it is refused, with --batch 3 (6 rows) it runs, grouping vehicles of
    different worlds as one team. Either way the run should be refused up front."""
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.train.rollout import run_episodes

    policy = load_policy(team_run)
    assert isinstance(policy, BenchMARLPolicy) and not policy.shared
    scenario = make_scenario("crossing", n_agents=2)
    with pytest.raises(ValueError, match="agents"):
        run_episodes(scenario, policy, shield="avoidance", episodes=2, batch=2, max_steps=3,
                     seed=0)
    with pytest.raises(ValueError, match="agents"):
        run_episodes(scenario, policy, shield="avoidance", episodes=3, batch=3, max_steps=3,
                     seed=0)


def test_benchmarl_policy_rows_and_sizes(team_run):
    policy = load_policy(team_run)
    obs = np.zeros((6, policy.obs_dim), np.float32)
    assert policy.predict(obs, deterministic=True)[0].shape == (6, 2)
    with pytest.raises(ValueError, match="size"):
        policy.predict(np.zeros((3, policy.obs_dim + 4), np.float32))
    with pytest.raises(ValueError, match="multiple of 3"):
        policy.predict(obs[:4], deterministic=True)


def test_a_damaged_benchmarl_run_folder_is_refused(team_run, tmp_path):
    missing = tmp_path / "missing"
    shutil.copytree(team_run, missing, symlinks=True)
    (missing / "policy.pt").unlink()
    with pytest.raises(ValueError, match="policy.pt is missing"):
        load_policy(missing)
    edited = tmp_path / "edited"
    shutil.copytree(team_run, edited, symlinks=True)
    text = (edited / "run.json").read_text().replace('"n_agents": 3', '"n_agents": 4')
    (edited / "run.json").write_text(text)
    with pytest.raises(ValueError, match="sha256"):
        load_policy(edited)
    garbage = tmp_path / "garbage"
    shutil.copytree(team_run, garbage, symlinks=True)
    (garbage / "policy.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="could not be loaded"):
        load_policy(garbage)


@pytest.mark.parametrize("argv, message", [
    (["--algo", "ippo"], "--algo mappo there, ippo here"),
    (["--engine", "sb3"], "--engine benchmarl there, sb3 here"),
    (["--hp", "lr=0.1"], "--hp lr"),
    (["--termination-penalty"], "--termination-penalty false there"),
    (["--option", "n_agents=4"], "n_agents"),
    (["--overwrite"], "--overwrite cannot be combined"),
])
def test_a_resumed_benchmarl_run_keeps_its_options(team_run, argv, message, capsys):
    code, err = run_unicycle(["train", "--resume", team_run, *argv], capsys)
    assert code == 2 and message in err, err


def test_a_new_run_into_a_benchmarl_run_folder_is_refused(team_run, capsys):
    code, err = run_unicycle(["train", "--algo", "ppo", "--env", "crossing", "--agents", "all",
                              "--timesteps", "32", "--out", team_run, "--quiet"], capsys)
    assert code == 2 and "already holds a run" in err, err
    assert Path(team_run / "policy.pt").is_file()
