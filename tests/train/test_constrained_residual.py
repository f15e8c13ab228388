"""The constrained-RL configuration, PPO-Lagrangian's multiplier, residual policies and task
mixes of ``unicycle train``."""

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from unicycle_env.agents.registry import make_policy  # noqa: E402
from unicycle_env.agents.residual import (  # noqa: E402
    ResidualPolicy,
    residual_action,
    residual_input,
)
from unicycle_env.agents.tracking import TrackingAgent  # noqa: E402
from unicycle_env.envs.vector import TrackingVectorEnv  # noqa: E402
from unicycle_env.scenarios import make_scenario  # noqa: E402
from unicycle_env.train import train as train_cli  # noqa: E402
from unicycle_env.train.lagrangian import LagrangeMultiplier, LagrangianVecEnv  # noqa: E402
from unicycle_env.train.sb3 import ResidualVecEnv, SB3VecEnv  # noqa: E402

TINY = ["--hp", "n_steps=32", "--hp", "batch_size=64", "--hp", "net_arch=[16,16]"]


def _swap_law10(constrained, steps=600):
    """Two vehicles swapping head-on under law (10), unshielded: they collide."""
    v = TrackingVectorEnv(2, "swap", agents="all", n_agents=2, constrained=constrained,
                          max_episode_steps=steps, autoreset_mode="DISABLED")
    obs, _ = v.reset(seed=0)
    agent = TrackingAgent()
    cost = contact = 0.0
    ended_at = None
    for t in range(steps):
        obs, reward, term, trunc, info = v.step(agent.act(obs))
        cost += info["cost"].sum()
        contact += info["contact"].sum()
        if term.any() or trunc.any():
            ended_at = t
            break
    return v, cost, contact, ended_at, term


# --- the constrained configuration -----------------------------------------------------------
def test_constrained_config_charges_contact_as_cost_and_goes_on():
    _, _, contact, ended, term = _swap_law10(False)
    assert contact > 0 and term.all() and ended < 599  # a contact ends the episode
    v, cost, contact, ended, term = _swap_law10(True)
    assert ended == 599 and not term.any()  # ... and here does not: the time limit ends it
    assert contact > 4  # the bodies stay in contact over many steps
    assert cost >= contact  # every contact step is a cost step
    w = v.world.weights
    assert (w.safety, w.contact) == (0.0, 0.0) and w.tracking == 1.0


def test_constrained_reward_leaves_the_cost_out():
    a = TrackingVectorEnv(1, "swap", agents="all", n_agents=2, max_episode_steps=600)
    b = TrackingVectorEnv(1, "swap", agents="all", n_agents=2, constrained=True,
                          max_episode_steps=600)
    oa, _ = a.reset(seed=3)
    b.reset(seed=3)
    agent = TrackingAgent()
    for _ in range(300):  # up to the first contact both envs play the same episode
        act = agent.act(oa)
        oa, ra, ta, _, ia = a.step(act)
        _, rb, _, _, ib = b.step(act)
        np.testing.assert_array_equal(ia["cost"], ib["cost"])
        np.testing.assert_allclose(rb, ia["reward_tracking"] + ia["reward_effort"])
        np.testing.assert_allclose(ra, rb + ia["reward_safety"] + ia["reward_contact"])
        if ta.any():
            break


def test_constrained_refuses_cost_weights_and_non_bools():
    with pytest.raises(ValueError, match="constrained=True"):
        TrackingVectorEnv(1, "swap", constrained=True, reward_weights={"contact": 5.0})
    with pytest.raises(TypeError, match="constrained must be a bool"):
        TrackingVectorEnv(1, "swap", constrained="yes")
    from unicycle_env.world import RewardWeights

    with pytest.raises(ValueError, match="constrained=True"):  # its defaults charge both
        TrackingVectorEnv(1, "swap", constrained=True, reward_weights=RewardWeights(tracking=2))
    ok = TrackingVectorEnv(1, "swap", constrained=True,
                           reward_weights=RewardWeights(tracking=2, safety=0, contact=0))
    assert ok.world.weights.tracking == 2.0


def test_the_training_vec_env_reports_cost_per_sub_env():
    v = TrackingVectorEnv(2, "swap", agents="all", n_agents=2, constrained=True,
                          max_episode_steps=600)
    sb = SB3VecEnv(v)
    obs = sb.reset()
    agent, total = TrackingAgent(), 0.0
    for _ in range(400):
        obs, _, _, infos = sb.step(agent.act(obs))
        assert all(set(info) >= {"cost"} for info in infos)
        total += sum(info["cost"] for info in infos)
    assert total > 0


# --- PPO-Lagrangian's multiplier -------------------------------------------------------------
def test_multiplier_ascends_on_excess_cost_and_is_projected():
    lam = LagrangeMultiplier(cost_limit=10.0, lr=0.1)
    assert lam.update(30.0) == pytest.approx(2.0)  # 0 + 0.1·(30 − 10)
    assert lam.update(20.0) == pytest.approx(3.0)
    assert lam.update(0.0) == pytest.approx(2.0)   # below the budget: λ falls
    assert lam.update(-100.0) == 0.0               # never below 0
    top = LagrangeMultiplier(0.0, 1.0, max_value=5.0)
    assert top.update(1e6) == 5.0                  # nor above λ_max
    with pytest.raises(ValueError, match="lagrangian_lr"):
        LagrangeMultiplier(0.0, 0.0)
    with pytest.raises(ValueError, match="lambda_init"):
        LagrangeMultiplier(0.0, 0.1, init=-1.0)
    with pytest.raises(ValueError, match="episode_cost"):
        lam.update(float("nan"))


def test_lagrangian_env_penalises_the_reward_by_lambda_cost():
    from stable_baselines3.common.vec_env import VecMonitor

    v = TrackingVectorEnv(2, "swap", agents="all", n_agents=2, constrained=True,
                          max_episode_steps=600)
    lam = LagrangeMultiplier(0.0, 0.1, init=3.0)
    env = LagrangianVecEnv(VecMonitor(SB3VecEnv(v)), lam)
    ref = TrackingVectorEnv(2, "swap", agents="all", n_agents=2, constrained=True,
                            max_episode_steps=600)
    sb_ref = SB3VecEnv(ref)
    env.seed(4)
    sb_ref.seed(4)
    obs, obs_ref = env.reset(), sb_ref.reset()
    agent, costly = TrackingAgent(), 0
    for _ in range(400):
        act = agent.act(obs)
        obs, r, _, infos = env.step(act)
        obs_ref, r_ref, _, _ = sb_ref.step(act)
        cost = np.array([i["cost"] for i in infos])
        np.testing.assert_allclose(r, r_ref - 3.0 * cost, rtol=1e-6)
        costly += int(cost.sum())
    assert costly > 0
    assert env.pop_cost_rate() == pytest.approx(costly / (400 * 4))
    assert env.pop_cost_rate() is None


def test_ppo_lagrangian_trains_resumes_and_keeps_lambda(tmp_path):
    out = tmp_path / "lag"
    args = ["--algo", "ppo-lagrangian", "--env", "swap", "--option", "n_agents=2", "--agents",
            "all", "--timesteps", "256", "--n-envs", "2", "--max-episode-steps", "300",
            "--checkpoint-every", "128", "--hp", "lagrangian_lr=0.05", "--out", str(out),
            "--quiet", *TINY]
    assert train_cli.main(args) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["constrained"] is True and run["lagrangian"]["cost_limit"] == 0.0
    saved = json.loads((out / "args.json").read_text())["options"]
    assert saved["constrained"] is True  # the cost is the constraint's, not the reward's
    latest = json.loads((out / "checkpoints" / "latest.json").read_text())
    assert latest["lagrangian"]["lambda"] == pytest.approx(run["lagrangian"]["lambda"])
    assert train_cli.main(["--resume", str(out), "--timesteps", "512", "--quiet"]) == 0
    again = json.loads((out / "run.json").read_text())
    assert again["timesteps"] >= 512 and again["lagrangian"]["lambda"] >= 0.0
    with pytest.raises(ValueError, match="cost_limit"):
        from unicycle_env.train.sb3 import resolve_hyperparameters

        resolve_hyperparameters("ppo-lagrangian", {"cost_limit": -1.0})


# --- residual policies -----------------------------------------------------------------------
def test_residual_action_is_bounded_and_clipped():
    base = np.array([[0.9, -0.2], [0.0, 0.0]])
    out = residual_action(base, np.array([[1.0, 5.0], [-0.4, 0.2]]), 0.5)
    np.testing.assert_allclose(out, [[1.0, 0.3], [-0.2, 0.1]], rtol=1e-6)
    rows = residual_input(np.zeros((3, 16)), np.ones((3, 2)))
    assert rows.shape == (3, 18) and rows.dtype == np.float32 and (rows[:, -2:] == 1).all()


def test_the_correction_fades_quadratically_near_the_reference():
    obs = np.zeros((4, 16))
    obs[:, 0] = [0.0, 0.1, 0.2, 0.5]  # tracking errors [m]
    out = residual_action(np.zeros((4, 2)), np.ones((4, 2)), 0.5, obs, fade=0.2)
    np.testing.assert_allclose(out[:, 0], [0.0, 0.5 * 0.25, 0.5, 0.5], rtol=1e-6)
    with pytest.raises(ValueError, match="residual fade"):
        ResidualPolicy(TrackingAgent(), _Constant([0, 0]), 0.5, fade=-1.0)


class _Constant:
    """A learned part that always asks for the same correction."""

    def __init__(self, c):
        self.c, self.seen = np.asarray(c, dtype=np.float32), None

    def act(self, rows, deterministic):
        self.seen = rows
        return np.broadcast_to(self.c, rows.shape[:-1] + (2,))


def test_residual_policy_adds_the_correction_to_the_base_and_carries_its_state():
    scenario = make_scenario("swap", n_agents=2)
    base = make_policy("tracking-resolve", scenario)
    ref = make_policy("tracking-resolve", scenario)
    learned = _Constant([0.1, -0.1])
    policy = ResidualPolicy(base, learned, 0.5, fade=0.4)
    v = TrackingVectorEnv(1, "swap", agents="all", n_agents=2, shield="avoidance")
    obs, _ = v.reset(seed=1)
    state = ref_state = None
    for t in range(200):
        a, state = policy.predict(obs, state=state, episode_start=np.full(2, t == 0))
        a_ref, ref_state = ref.predict(obs, state=ref_state, episode_start=np.full(2, t == 0))
        np.testing.assert_allclose(a, residual_action(a_ref, learned.c, 0.5, obs, 0.4))
        np.testing.assert_allclose(learned.seen[:, -2:], a_ref, rtol=1e-6)
        obs, *_ = v.step(a)
    named, _ = policy.predict({"robot_0": obs[0], "robot_1": obs[1]})
    assert set(named) == {"robot_0", "robot_1"}
    with pytest.raises(ValueError, match="residual scale"):
        ResidualPolicy(base, learned, 0.0)


def test_residual_vec_env_steps_the_corrected_base_and_marks_terminal_rows():
    scenario = make_scenario("swap", n_agents=2)
    v = TrackingVectorEnv(2, scenario, agents="all", shield="avoidance", max_episode_steps=50)
    base = make_policy("tracking-resolve", scenario)
    env = ResidualVecEnv(SB3VecEnv(v), base, 0.25, fade=0.3)
    assert env.observation_space.shape == (v.single_observation_space.shape[0] + 2,)
    ref_v = TrackingVectorEnv(2, scenario, agents="all", shield="avoidance",
                              max_episode_steps=50)
    ref_sb, ref = SB3VecEnv(ref_v), make_policy("tracking-resolve", scenario)
    env.seed(2)
    ref_sb.seed(2)
    obs, obs_ref = env.reset(), ref_sb.reset()
    state, start = None, np.ones(4, bool)
    correction = np.tile([[0.5, -1.0]], (4, 1))
    terminal = 0
    for _ in range(60):  # past a time limit
        a_ref, state = ref.predict(obs_ref, state=state, episode_start=start)
        np.testing.assert_allclose(obs[:, -2:], a_ref, rtol=1e-6)
        obs, _, done, infos = env.step(correction)
        obs_ref, _, start, _ = ref_sb.step(residual_action(a_ref, correction, 0.25, obs[:, :-2],
                                                           0.3))
        np.testing.assert_allclose(obs[:, :-2], obs_ref)
        for i in np.flatnonzero(done):
            last = infos[i]["terminal_observation"]
            assert last.shape == obs.shape[1:] and np.abs(last[-2:]).max() <= 1.0
            terminal += 1
    assert terminal == 4  # every vehicle's episode ended at the time limit, once


def test_residual_training_run_is_a_residual_policy(tmp_path):
    from unicycle_env.agents.learned import load_policy

    out = tmp_path / "res"
    assert train_cli.main(["--algo", "ppo", "--env", "crossing,swap", "--option", "n_agents=2",
                           "--agents", "all", "--shield", "on", "--residual",
                           "tracking-resolve", "--residual-scale", "0.3", "--stagger",
                           "--timesteps", "256", "--n-envs", "2", "--max-episode-steps", "200",
                           "--out", str(out), "--quiet", *TINY]) == 0
    policy = load_policy(out)
    assert isinstance(policy, ResidualPolicy) and policy.scale == 0.3 and policy.fade == 0.3
    run = json.loads((out / "run.json").read_text())
    assert run["residual"]["base"] == "tracking-resolve" and run["scenario"] == "crossing,swap"
    assert run["observation_dim"] == 16 + 4 * 4 + 2
    with pytest.raises(SystemExit):
        train_cli.main(["--residual", "law", "--out", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="residual scale"):
        train_cli.train(train_cli.TrainArgs(residual="tracking", residual_scale=3.0,
                                            out=str(tmp_path / "y")), {}, {})


@pytest.mark.parametrize("env, match", [("crossing,,swap", "empty task"),
                                        ("crossing,swap,", "empty task"),
                                        ("swap,swap", "more than once"),
                                        ("crossing:n_agents=3:radius=2,"
                                         "crossing: radius = 2 :n_agents=3", "more than once"),
                                        ("crossing,:n_agents=3", "no scenario name"),
                                        ("crossing,unicycle_env/Tracking-v0", "Gymnasium id"),
                                        ("crossing,nowhere", "scenario")])
def test_a_bad_task_mix_is_named(env, match):
    with pytest.raises(ValueError, match=match):
        train_cli._scenario(env)
    assert train_cli._scenario("crossing:n_agents=4,crossing:n_agents=8")  # distinct tasks
    from unicycle_env.scenarios import task_specs

    # values of two types are two tasks (True == 1 in Python), spaces around parts dropped
    assert task_specs("crossing:flag=true, crossing :flag=1") == [
        ("crossing", {"flag": True}), ("crossing", {"flag": 1})]


def test_task_mix_concatenates_and_staggers():
    parts = [TrackingVectorEnv(3, name, agents="all", n_agents=2, max_episode_steps=100)
             for name in ("crossing", "swap")]
    sb = SB3VecEnv(parts, stagger=True)
    assert sb.num_envs == 12
    sb.seed(5)
    sb.reset()
    elapsed = np.concatenate([p._steps for p in parts])
    assert len(set(elapsed.tolist())) > 1 and (elapsed < 100).all()  # out of phase
    obs, reward, done, infos = sb.step(np.zeros((12, 2)))
    assert obs.shape == (12, parts[0].single_observation_space.shape[0]) and len(infos) == 12
    assert len(sb.rng_state) == 6
    with pytest.raises(ValueError, match="same observation size"):
        SB3VecEnv([parts[0], TrackingVectorEnv(1, "swap", agents="all", n_neighbours=2)])
    mixed = SB3VecEnv([parts[0], TrackingVectorEnv(1, "swap", agents="all", n_agents=3)])
    assert mixed.num_envs == 6 + 3
    assert train_cli.training_tasks({"scenario": "crossing,swap:n_agents=3:radius=2.0",
                                     "scenario_options": {"n_agents": 2}}) == [
        ("crossing", {"n_agents": 2}), ("swap", {"n_agents": 3, "radius": 2.0})]


SMALL = ["--algo", "ppo", "--env", "swap", "--option", "n_agents=2", "--agents", "all",
         "--n-envs", "2", "--max-episode-steps", "50", "--checkpoint-every", "256", "--seed",
         "1", "--quiet", *TINY]


def test_a_staggered_run_resumes_the_same_way_and_its_curve_is_a_count(tmp_path):
    import shutil

    out = tmp_path / "rs"
    assert train_cli.main([*SMALL, "--stagger", "--timesteps", "512", "--out", str(out)]) == 0
    for name in ("a", "b"):
        shutil.copytree(out, tmp_path / name)
        assert train_cli.main(["--resume", str(tmp_path / name), "--timesteps", "1024",
                               "--quiet"]) == 0
    curves = [json.loads((tmp_path / n / "curve.json").read_text()) for n in ("a", "b")]
    assert curves[0] == curves[1] and curves[0]["frames"]  # a count of timesteps, not a clock
    from unicycle_env.agents.learned import load_policy

    pa, pb = load_policy(tmp_path / "a"), load_policy(tmp_path / "b")
    obs = np.random.default_rng(0).normal(size=(5, pa.obs_dim)).astype(np.float32)
    np.testing.assert_array_equal(pa.act(obs, True), pb.act(obs, True))


def test_a_damaged_curve_stops_a_resume_before_it_trains(tmp_path):
    out = tmp_path / "cv"
    assert train_cli.main([*SMALL, "--timesteps", "512", "--out", str(out)]) == 0
    curve = json.loads((out / "curve.json").read_text())
    curve["frames"].append(10**9)
    (out / "curve.json").write_text(json.dumps(curve))
    before = (out / "model.zip").read_bytes()
    assert train_cli.main(["--resume", str(out), "--timesteps", "1024", "--quiet"]) == 2
    assert (out / "model.zip").read_bytes() == before


@pytest.mark.parametrize("extra, match", [
    (["--residual-scale", "0.2"], "--residual BASE"),
    (["--engine", "benchmarl", "--algo", "mappo", "--constrained"], "--constrained"),
    (["--engine", "benchmarl", "--algo", "mappo", "--env", "crossing,swap"], "task mix")])
def test_options_that_do_not_apply_are_refused(tmp_path, extra, match, capsys):
    assert train_cli.main(["--out", str(tmp_path / "x"), "--quiet", *extra]) == 2
    assert match in capsys.readouterr().err


def test_a_mix_checks_the_whole_action_before_any_task_steps():
    parts = [TrackingVectorEnv(2, "crossing", agents="all", n_agents=4, max_episode_steps=20),
             TrackingVectorEnv(1, "swap", agents="all", n_agents=2, max_episode_steps=20)]
    sb = SB3VecEnv(parts)
    sb.reset()
    bad = np.zeros((10, 2))
    bad[-1, 0] = np.nan
    with pytest.raises(ValueError, match="actions"):
        sb.step(bad)
    with pytest.raises(ValueError, match=r"\(10, 2\)"):
        sb.step(np.zeros((9, 2)))
    assert [p.world.t.tolist() for p in parts] == [[0.0, 0.0], [0.0]]
    assert sb.get_attr("n_learners") == [4] * 8 + [2] * 2


def test_a_residual_over_the_resolution_is_not_resolved_again_and_checks_its_rows():
    from pathlib import Path

    team = Path(__file__).resolve().parents[2] / "examples" / "policies" / "team"
    scenario = make_scenario("swap", n_agents=2)
    with pytest.raises(ValueError, match="resolves a policy twice"):
        make_policy(f"resolve:{team}", scenario)
    policy = make_policy(str(team), scenario)
    with pytest.raises(ValueError, match="observation rows of 32"):
        policy.predict(np.zeros((2, 36), np.float32))


def test_the_multiplier_takes_numbers_only():
    assert LagrangeMultiplier(np.float32(1.0), 0.1).cost_limit == 1.0
    for bad in (True, "1", float("inf")):
        with pytest.raises(ValueError, match="episode_cost"):
            LagrangeMultiplier(0.0, 0.1).update(bad)
    with pytest.raises(ValueError, match="lambda_init"):
        LagrangeMultiplier(0.0, 0.1, init=True)


def test_task_mix_fills_defaults_and_keeps_toml_values_whole():
    from unicycle_env.scenarios import options, task_specs

    default = {o.name: o.default for o in options("crossing")}["n_agents"]
    for spec in (f"crossing,crossing:n_agents={default}",
                 f"crossing:n_agents={float(default)},crossing:n_agents={default}"):
        with pytest.raises(ValueError, match="more than once.*'crossing"):
            task_specs(spec)
    assert len(task_specs(f"crossing,crossing:n_agents={default + 4}")) == 2
    # a TOML array or string keeps its commas and colons
    assert task_specs("swap:radius=[2, 3],crossing:name='a:b,c'") == [
        ("swap", {"radius": [2, 3]}), ("crossing", {"name": "a:b,c"})]


@pytest.mark.parametrize("spec, tasks", [
    ("crossing:label=don't,swap", [("crossing", {"label": "don't"}), ("swap", {})]),
    ("crossing:label=a[1,swap", [("crossing", {"label": "a[1"}), ("swap", {})]),
    ('crossing:name="a\\",b"', [("crossing", {"name": 'a",b'})]),
    ("crossing:name=" + "'" * 3 + "a,b" + "'" * 3 + ",swap",
     [("crossing", {"name": "a,b"}), ("swap", {})]),
    ("x:t={a=1,b=[1,2]},y", [("x", {"t": {"a": 1, "b": [1, 2]}}), ("y", {})]),
])
def test_task_mix_values_keep_their_separators(spec, tasks):
    from unicycle_env.scenarios import task_specs

    assert task_specs(spec) == tasks


@pytest.mark.parametrize("spec, match", [
    ("swap:radius=[2,3,crossing", "array or table open .*missing \\]"),
    ("crossing:name='abc,swap", "string open"),
    ("swap:radius=2,swap:radius=2.0", "more than once"),  # radius: float | None
])
def test_task_mix_refuses_open_values_and_equal_numbers(spec, match):
    from unicycle_env.scenarios import task_specs

    with pytest.raises(ValueError, match=match):
        task_specs(spec)


def test_task_mix_compares_array_defaults():
    import dataclasses

    from unicycle_env.scenarios import register_scenario, task_specs, unregister_scenario
    from unicycle_env.scenarios.registry import scenario_option

    @dataclasses.dataclass(frozen=True)
    class Toy:
        """A toy generator with an array default."""

        weights: np.ndarray = dataclasses.field(default_factory=lambda: np.array([1.0, 2.0]),
                                                metadata={"unit": "-", "help": "w"})
        flag: bool = scenario_option(False, "-", "a flag")

        def sample(self, rng):  # pragma: no cover - never sampled here
            raise NotImplementedError

        def bounds(self):  # pragma: no cover
            return {"arena": 1.0}

    register_scenario("attack-toy")(Toy)
    try:
        for spec in ("attack-toy,attack-toy", "attack-toy:flag=false,attack-toy"):
            with pytest.raises(ValueError, match="more than once"):
                task_specs(spec)
        assert len(task_specs("attack-toy:flag=true,attack-toy")) == 2
    finally:
        unregister_scenario("attack-toy")


def test_a_task_mix_keeps_its_values_in_the_run_options():
    # the run stores the mix as written (spaces around tasks dropped): a string value keeps
    # its comma and space
    assert train_cli._scenario("crossing:label='a, b' , swap") == "crossing:label='a, b',swap"
