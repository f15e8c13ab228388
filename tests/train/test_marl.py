"""TorchRL and BenchMARL as clients: GymEnv, GymWrapper over the vector env, PettingZooWrapper,
the batched TorchRL env, the BenchMARL task and ``unicycle train --engine benchmarl``.

The ``marl`` extra is part of ``make test``'s install: these tests fail, not skip, without it.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import GymEnv, GymWrapper, PettingZooWrapper
from torchrl.envs.utils import check_env_specs

import unicycle_env  # noqa: F401  (registers the ids)
from tests.helpers import run_unicycle
from unicycle_env import multi_v0
from unicycle_env.agents.learned import BenchMARLPolicy, load_policy
from unicycle_env.envs.torchrl_env import TorchRLTrackingEnv
from unicycle_env.envs.vector import TrackingVectorEnv
from unicycle_env.train import marl

pytestmark = pytest.mark.e2e  # TorchRL and BenchMARL runs


# --- TorchRL's three entry points ---------------------------------------------------------
def test_gymenv_builds_the_registered_env_and_rolls_out():
    env = GymEnv("unicycle_env/Tracking-v0", scenario="clutter", shield=True)
    check_env_specs(env)
    assert env.rollout(20).batch_size == (20,)
    # TorchRL's info reader takes the flat infos (same keys at reset and step) as they are
    env = GymEnv("unicycle_env/Tracking-v0", scenario="clutter", shield=True)
    env.auto_register_info_dict()
    check_env_specs(env)
    td = env.rollout(20)
    assert td["next", "shield_active"].shape == (20,)
    assert td["next", "wheel_torques"].shape == (20, 2)


@pytest.mark.parametrize("mode", ["SAME_STEP", "DISABLED"])
def test_gymwrapper_over_the_native_vector_env(mode):
    venv = gym.make_vec("unicycle_env/Tracking-v0", num_envs=3, scenario="crossing",
                        vectorization_mode="vector_entry_point", autoreset_mode=mode,
                        max_episode_steps=8)
    env = GymWrapper(venv)
    check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)  # across the time limit: resets
    assert td.batch_size == (3, 20)
    assert td["next", "truncated"].any()


@pytest.mark.parametrize("use_mask", [False, True])
@pytest.mark.parametrize("return_state", [False, True])
def test_pettingzoo_wrapper_parallel(use_mask, return_state):
    env = PettingZooWrapper(multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True,
                                                  max_cycles=30),
                            use_mask=use_mask, return_state=return_state, seed=0)
    check_env_specs(env)
    td = env.rollout(40, break_when_any_done=False)
    group = next(iter(env.group_map))
    assert td["next", group, "info", "shield_active"].shape[-1] == 3
    if return_state:
        assert td["state"].shape[-1] == multi_v0.parallel_env(
            scenario="crossing", n_agents=3).state_space.shape[0]


def test_pettingzoo_wrapper_aec():
    env = PettingZooWrapper(multi_v0.env(scenario="crossing", n_agents=3, shield=True),
                            use_mask=True, seed=0)
    check_env_specs(env)
    assert env.rollout(10).batch_size == (10,)


# --- the batched TorchRL env ---------------------------------------------------------------
def test_batched_env_specs_and_layout():
    env = TorchRLTrackingEnv(4, "crossing", n_agents=3, shield=True)
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(5)
    assert td["agents", "observation"].shape == (4, 5, 3, env.venv.single_observation_space
                                                 .shape[0])
    assert td["next", "agents", "reward"].shape == (4, 5, 3, 1)
    assert td["next", "done"].shape == (4, 5, 1)
    assert set(td["next", "agents", "info"].keys()) >= {"cost", "shield_active",
                                                         "reward_tracking"}


def test_batched_env_equals_the_vector_env_step_for_step():
    """The same seed gives the same observations and rewards as TrackingVectorEnv(all)."""
    env = TorchRLTrackingEnv(3, "crossing", n_agents=3, shield=True)
    venv = TrackingVectorEnv(3, "crossing", agents="all", shield=True, n_agents=3)
    env.set_seed(7)
    td = env.reset()
    obs, _ = venv.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.uniform(-1, 1, (3, 3, 2)).astype(np.float32)
        np.testing.assert_array_equal(td["agents", "observation"].numpy(),
                                      obs.reshape(3, 3, -1))
        td["agents", "action"] = torch.from_numpy(a)
        td = env.step(td)
        obs, rew, *_ = venv.step(a.reshape(9, 2).astype(np.float64))
        np.testing.assert_allclose(td["next", "agents", "reward"].numpy().reshape(-1), rew,
                                   rtol=1e-6)
        td = td["next"]


def test_batched_env_partial_reset_keeps_the_other_worlds():
    env = TorchRLTrackingEnv(3, "crossing", n_agents=3)
    env.set_seed(1)
    td = env.reset()
    start = td["agents", "observation"].clone()
    for _ in range(10):
        td["agents", "action"] = torch.ones(3, 3, 2)
        td = env.step(td)["next"]
    moved = td["agents", "observation"].clone()
    reset = env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
    obs = reset["agents", "observation"]
    torch.testing.assert_close(obs[[0, 2]], moved[[0, 2]])
    assert not torch.equal(obs[1], moved[1])
    assert reset["agents", "info", "time"][1].eq(0).all()
    assert not torch.equal(start[1], moved[1])


def test_batched_env_seeds_reproduce():
    def run(seed):
        env = TorchRLTrackingEnv(2, "crossing", n_agents=3, noise=0.05)
        env.set_seed(seed)
        act = torch.full((2, 3, 2), 0.5)  # not rollout's random actions (torch's global RNG)
        return env.rollout(15, policy=lambda td: td.set(("agents", "action"), act))[
            "next", "agents", "observation"]

    torch.testing.assert_close(run(3), run(3))
    assert not torch.equal(run(3), run(4))


# --- the BenchMARL task ----------------------------------------------------------------------
def _tiny_experiment(algo, tmp_path, task):
    from benchmarl.algorithms import IppoConfig, MappoConfig, MasacConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    cfg = ExperimentConfig.get_from_yaml()
    cfg.__dict__.update(max_n_frames=120, on_policy_collected_frames_per_batch=60,
                        on_policy_n_envs_per_worker=3, on_policy_minibatch_size=30,
                        on_policy_n_minibatch_iters=1, off_policy_collected_frames_per_batch=60,
                        off_policy_n_envs_per_worker=3, off_policy_n_optimizer_steps=2,
                        off_policy_train_batch_size=16, off_policy_memory_size=1000,
                        evaluation=True, evaluation_interval=60, evaluation_episodes=2,
                        loggers=["csv"], render=False, create_json=False,
                        save_folder=str(tmp_path), checkpoint_interval=0)
    model = MlpConfig.get_from_yaml()
    model.num_cells = [8]
    configs = {"mappo": MappoConfig, "ippo": IppoConfig, "masac": MasacConfig}
    return Experiment(task=task, algorithm_config=configs[algo].get_from_yaml(),
                      model_config=model, seed=0, config=cfg)


@pytest.mark.parametrize("algo", ["mappo", "ippo", "masac"])
def test_benchmarl_algorithms_run_unchanged_on_the_task(algo, tmp_path):
    task = marl.UnicycleTask.CROSSING.get_task({"n_agents": 3, "shield": "avoidance",
                                                "max_steps": 25})
    exp = _tiny_experiment(algo, tmp_path, task)
    exp.run()
    assert exp.total_frames >= 120
    assert exp.group_map == {"agents": ["robot_0", "robot_1", "robot_2"]}


def test_benchmarl_task_members_configs_and_errors():
    assert [t.name for t in marl.UnicycleTask] == ["CROSSING", "SWAP", "CLUTTER"]
    task = marl.UnicycleTask.SWAP.get_from_yaml()
    assert task.config == {"shield": "none"}
    env = task.get_env_fun(2, True, 0, "cpu")()
    assert env.n_agents == 8 and env.batch_size == (2,)  # swap: 8 vehicles by default
    with pytest.raises(ValueError, match="n_robots"):
        marl.UnicycleTask.CROSSING.get_task({"n_robots": 3})
    clutter = marl.UnicycleTask.CLUTTER.get_task({"shield": "cbf-qp"})
    assert clutter.get_env_fun(1, True, 0, "cpu")().n_agents == 1


# --- unicycle train --engine benchmarl -------------------------------------------------------
TINY = ["--engine", "benchmarl", "--env", "crossing", "--option", "n_agents=3", "--n-envs", "3",
        "--max-episode-steps", "20", "--checkpoint-every", "60", "--quiet",
        "--hp", "on_policy_collected_frames_per_batch=60", "--hp", "on_policy_minibatch_size=30",
        "--hp", "on_policy_n_minibatch_iters=1", "--hp", "num_cells=[8]"]


@pytest.mark.e2e  # a BenchMARL run
def test_train_benchmarl_run_folder_resume_and_policy(tmp_path, capsys):
    out = tmp_path / "run"
    code, err = run_unicycle(["train", "--algo", "mappo", "--shield", "avoidance",
                              "--timesteps", "120", "--out", out, *TINY], capsys)
    assert code == 0, err
    for name in ("args.json", "run.json", "policy.pt", "curve.json"):
        assert (out / name).is_file(), name
    assert (out / "tb").is_dir()
    first = marl.latest_checkpoint(out)
    assert first is not None and first.name == "checkpoint_120.pt"
    policy = load_policy(out)
    assert isinstance(policy, BenchMARLPolicy) and policy.agents == "all"
    obs = np.zeros((5, policy.obs_dim), np.float32)
    assert policy.predict(obs, deterministic=True)[0].shape == (5, 2)
    # resume to a larger total: continues from the checkpoint's frames
    code, err = run_unicycle(["train", "--resume", out, "--timesteps", "240"], capsys)
    assert code == 0, err
    assert marl.latest_checkpoint(out).name == "checkpoint_240.pt"
    from unicycle_env.train.io import read_json

    assert read_json(out / "run.json", "run")["frames"] == 240
    # the learned team in compare, shield on and off
    code, err = run_unicycle(["compare", "--policies", f"tracking,{out}", "--scenarios",
                              "crossing", "--option", "n_agents=3", "--shield",
                              "avoidance,none", "--episodes", "2", "--batch", "2",
                              "--max-steps", "30", "--quiet", "--out", tmp_path / "cmp"],
                             capsys)
    assert code == 0, err
    assert "| run | crossing | avoidance |" in (tmp_path / "cmp" / "compare.md").read_text()


@pytest.mark.parametrize("argv, message", [
    (["--engine", "benchmarl", "--algo", "ppo"], "not a benchmarl algorithm"),
    (["--engine", "sb3", "--algo", "mappo"], "--engine benchmarl"),
    (["--engine", "benchmarl", "--algo", "mappo", "--agents", "ego"], "--agents all"),
    (["--engine", "benchmarl", "--algo", "mappo", "--hp", "bogus=1"],
     "unknown hyperparameter 'bogus'"),
])
def test_train_engine_errors(argv, message, tmp_path, capsys):
    code, err = run_unicycle(["train", "--env", "crossing", "--timesteps", "60",
                              "--out", tmp_path / "x", *argv], capsys)
    assert code == 2 and message in err, err
