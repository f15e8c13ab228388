"""Issue 11: every input a user can reach gives a one-line error naming the argument and what is
allowed (TypeError for a wrong type, ValueError for a wrong value, as Python would)."""

import contextlib
import json
import signal
import warnings

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401  (registers the env ids)
from unicycle_env import multi_v0
from unicycle_env.envs._checks import ResetNeeded
from unicycle_env.envs.multi import MultiTrackingEnv
from unicycle_env.envs.shield import ShieldParallelWrapper
from unicycle_env.envs.single import TrackingEnv
from unicycle_env.envs.vector import TrackingVectorEnv
from unicycle_env.params import PRESETS, VehicleParams
from unicycle_env.safety.design import auto_design, design
from unicycle_env.scenarios import Obstacle, Scenario, make_scenario
from unicycle_env.train import cli
from unicycle_env.train import design as design_cli
from unicycle_env.world import RewardWeights, World

TRACKING = "unicycle_env/Tracking-v0"
P = PRESETS["paper-example1"]
RAW = ["--m", "2.5", "--l", "0.26", "--rho", "0.032", "--J", "0.08", "--M", "0.333333",
       "--k", "8.23", "--R", "0.75", "--r-star", "0.443"]


@contextlib.contextmanager
def deadline(seconds: float):
    """Fail instead of hanging: ``TimeoutError`` when the block runs longer than ``seconds``."""

    def expire(signum, frame):
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def one_line(excinfo) -> str:
    text = str(excinfo.value)
    assert "\n" not in text and text
    return text


# --- 1. VehicleParams: types and ranges ------------------------------------------------------

@pytest.mark.parametrize("field,bad", [("m", "1"), ("m", True), ("M", "1"), ("k", [8.23]),
                                       ("d", np.array([True])), ("J", None)])
def test_vehicle_params_wrong_types_raise_type_error(field, bad):
    with pytest.raises(TypeError, match=rf"VehicleParams\.{field} must be a real number") as e:
        VehicleParams(**{**P.as_dict(), field: bad})
    one_line(e)


def test_vehicle_params_values_and_shapes_raise_value_error():
    with pytest.raises(ValueError, match=r"VehicleParams\.m .*PARAM_RANGE.*1e\+300") as e:
        VehicleParams(**{**P.as_dict(), "m": 1e300})
    one_line(e)
    with pytest.raises(ValueError, match=r"VehicleParams\.m must be a number or a 1-D array"):
        VehicleParams(**{**P.as_dict(), "m": np.full((2, 2), 2.5)})
    with pytest.raises(ValueError, match="all 1-D arrays of one shape"):
        VehicleParams(**{**P.as_dict(), "m": np.array([2.5, 2.5])})
    with pytest.raises(TypeError, match="stack needs single VehicleParams"):
        VehicleParams.stack([P, "irobot"])
    # numpy scalars and stacks stay allowed
    assert VehicleParams(**{**P.as_dict(), "m": np.float32(2.5)}).mu_bar > 0
    assert VehicleParams.stack([P, P])[1:].batch_shape == (1,)


# --- 2. bounds on counts and sizes -----------------------------------------------------------

def test_clutter_obstacle_count_is_bounded():
    with deadline(30), pytest.raises(ValueError,
                                     match=r"n_obstacles .*<= 256 \(CLUTTER_MAX_OBSTACLES\)"):
        gym.make(TRACKING, scenario="clutter", n_obstacles=10**6)


def test_eval_cli_with_too_many_obstacles_exits_2(tmp_path, capsys):
    with deadline(60):
        code = cli.main(["eval", "--scenario", "clutter", "--option", "n_obstacles=1000000",
                         "--episodes", "1", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "CLUTTER_MAX_OBSTACLES" in err


def test_agent_and_entity_counts_are_bounded():
    with pytest.raises(ValueError, match=r"n_agents .*<= 4096 \(MAX_AGENTS\)"):
        multi_v0.parallel_env(scenario="crossing", n_agents=10**6)
    tpl = make_scenario("circle").sample(np.random.default_rng(0))
    far = tuple(Obstacle((100.0 + i, 100.0)) for i in range(8193))
    with pytest.raises(ValueError, match=r"8193 obstacles; at most 8192 .*MAX_OBSTACLES"):
        Scenario("many", tpl.agents, far)


def test_world_substeps_and_memory_are_bounded():
    circle = make_scenario("circle")
    with pytest.raises(ValueError, match=r"substeps must be an int >= 1 and <= 1000"):
        World(circle, substeps=10**9)
    with pytest.raises(TypeError, match="substeps must be an int"):
        World(circle, substeps=4.5)
    with pytest.raises(TypeError, match="n_worlds must be an int"):
        World(circle, "2")
    with pytest.raises(ValueError, match=r"GiB .*MAX_WORLD_BYTES") as e:
        World(circle, 10**14)
    one_line(e)


def test_env_counts_name_the_argument():
    with pytest.raises(TypeError, match=r"num_envs must be an int >= 1, got 'a' \(str\)"):
        TrackingVectorEnv("a")
    with pytest.raises(TypeError, match="max_episode_steps must be an int >= 1"):
        TrackingVectorEnv(2, max_episode_steps=1.5)
    with pytest.raises(TypeError, match="max_steps must be an int >= 1"):
        multi_v0.parallel_env(scenario="crossing", n_agents=3, max_steps="x")


# --- 3. reward weights -----------------------------------------------------------------------

def test_reward_weights_as_a_dict():
    env = gym.make(TRACKING, scenario="circle", reward_weights={"tracking": 2.0})
    env.reset(seed=0)
    *_, info = env.step(np.zeros(2))
    assert info["reward_tracking"] == pytest.approx(-2.0 * info["tracking_error"])
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, reward_weights={"safety": 0})
    par.reset(seed=0)
    par.step({a: np.zeros(2) for a in par.agents})
    w = World(make_scenario("circle"), reward_weights={"effort": 0.5, "contact": 1})
    assert w.weights == RewardWeights(effort=0.5, contact=1.0)
    with pytest.raises(ValueError, match="unknown key.*'trackin'.*allowed: tracking, effort"):
        gym.make(TRACKING, reward_weights={"trackin": 2.0})
    with pytest.raises(TypeError, match="reward_weights must be None, a RewardWeights or a dict"):
        multi_v0.parallel_env(reward_weights=[1.0, 2.0])


@pytest.mark.parametrize("bad", ["1", True, None])
def test_reward_weight_types(bad):
    with pytest.raises(TypeError, match=r"RewardWeights\.tracking must be a real number"):
        RewardWeights(tracking=bad)


# --- 4. design inputs ------------------------------------------------------------------------

def test_design_rejects_overflowing_inputs(capsys):
    with pytest.raises(ValueError, match=r"R must be finite, > 0 and <= 1e\+06"):
        design(P, R=1e300, r_star=0.443, theta=0.04, eps=0.01, Delta=0.2)
    with pytest.raises(ValueError, match=r"R must be"):
        auto_design(P, R=1e300, r_star=0.443, Delta=0.2)
    with pytest.raises(ValueError, match=r"R must be a number"):
        design(P, R=True, r_star=0.443, theta=0.04, eps=0.01, Delta=0.2)
    for argv in (RAW + ["--R", "1e300"], RAW + ["--m", "1e300"], RAW + ["--k", "1e300"]):
        assert design_cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err, err


# --- 5. rng and seeds ------------------------------------------------------------------------

def test_world_reset_needs_a_generator():
    w = World(make_scenario("circle"), 2)
    with pytest.raises(TypeError, match=r"rng must be a numpy\.random\.Generator"):
        w.reset(0)
    with pytest.raises(ValueError, match=r"worlds must be indices in \[0, 2\)"):
        w.reset(np.random.default_rng(0), [2])
    with pytest.raises(TypeError, match="worlds must be None or 1-D integer indices"):
        w.reset(np.random.default_rng(0), [0.5])


def _envs():
    return {"single": gym.make(TRACKING, scenario="circle"),
            "parallel": multi_v0.parallel_env(scenario="crossing", n_agents=3),
            "aec": multi_v0.env(scenario="crossing", n_agents=3),
            "vector": TrackingVectorEnv(2, scenario="circle")}


@pytest.mark.parametrize("kind", ["single", "parallel", "aec", "vector"])
@pytest.mark.parametrize("seed,error", [("a", TypeError), (1.5, TypeError), (-1, ValueError),
                                        (True, TypeError)])
def test_bad_seeds_name_the_seed(kind, seed, error):
    env = _envs()[kind]
    with pytest.raises(error, match=r"^seed must be (None, )?an int >= 0") as e:
        env.reset(seed=seed)
    one_line(e)
    env.reset(seed=np.int64(3))  # numpy integers are ints


def test_vector_seed_lists():
    env = TrackingVectorEnv(2, scenario="circle")
    env.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="list of num_envs = 2 ints >= 0, got a list of 3"):
        env.reset(seed=[1, 2, 3])
    with pytest.raises(TypeError, match=r"seed\[1\] must be an int >= 0, got None"):
        env.reset(seed=[1, None])


# --- 6. shield names -------------------------------------------------------------------------

def test_shielded_agents_as_one_agent_name():
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True,
                                shielded_agents="robot_1")
    assert par.shielded_agents == frozenset({"robot_1"})
    assert ShieldParallelWrapper(MultiTrackingEnv(n_agents=3), "avoidance",
                                 "robot_0").shielded_agents == frozenset({"robot_0"})
    with pytest.raises(ValueError, match=r"\['robot_9'\] are not agents; allowed: robot_0"):
        multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True,
                              shielded_agents="robot_9")
    with pytest.raises(TypeError, match="shielded_agents must be None"):
        multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True, shielded_agents=3)
    with pytest.raises(TypeError, match="non-str entries"):
        multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True,
                              shielded_agents=["robot_0", 1])
    with pytest.raises(TypeError, match="shield must be a filter name"):
        multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=3)
    with pytest.raises(TypeError, match="names agents"):
        multi_v0.parallel_env(scenario="crossing", n_agents=3, shield="robot_1")


# --- 7. AEC actions are checked at their agent's turn ----------------------------------------

@pytest.mark.parametrize("make", [multi_v0.env, multi_v0.raw_env])
def test_aec_blames_the_agent_at_its_turn(make):
    aec = make(scenario="crossing", n_agents=3)
    aec.reset(seed=0)
    with pytest.raises(ValueError, match=r"action of agent 'robot_0' must be finite") as e:
        aec.step(np.array([np.nan, 0.0]))
    one_line(e)
    assert aec.agent_selection == "robot_0"  # the bad action used up no turn
    aec.step(np.zeros(2))
    with pytest.raises(ValueError, match=r"action of agent 'robot_1' must have shape \(2,\)"):
        aec.step(np.zeros(3))
    aec.step(np.zeros(2))
    aec.step(np.zeros(2))  # the last agent: the world steps
    assert aec.agent_selection == "robot_0"


def test_raw_aec_step_before_reset():
    with pytest.raises(ResetNeeded, match="before reset"):
        multi_v0.raw_env(scenario="crossing", n_agents=3).step(np.zeros(2))


# --- 8. reset options ------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["single", "parallel", "aec", "vector"])
def test_reset_options_must_be_a_dict(kind):
    env = _envs()[kind]
    with pytest.raises(TypeError, match=r"options of \w+\.reset\(\) must be None or a dict") as e:
        env.reset(options="junk")
    one_line(e)
    env.reset(options={})
    if kind == "single":
        with pytest.raises(ValueError, match=r"unknown key\(s\) 'x' .*allowed: none"):
            env.reset(options={"x": 1})
    elif kind == "vector":  # Gymnasium's reset_mask is its one key (issue 15)
        with pytest.raises(ValueError, match=r"unknown key\(s\) 'x' .*allowed: reset_mask"):
            env.reset(options={"x": 1})
    else:  # PettingZoo's API tests pass {"options": 1}: keys are ignored (documented)
        env.reset(options={"options": 1})


# --- 9. stepping when no episode runs --------------------------------------------------------

def test_single_env_refuses_steps_after_termination_and_close():
    env = gym.make(TRACKING, scenario="circle", action_type="wheel_torque")
    env.reset(seed=0)
    for _ in range(200):  # full torque: over-speed within a few steps
        *_, terminated, _, _ = env.step(np.ones(2))
        if terminated:
            break
    assert terminated
    with pytest.raises(ResetNeeded, match="after the episode terminated; call reset") as e:
        env.step(np.zeros(2))
    assert isinstance(e.value, ValueError) and isinstance(e.value, gym.error.ResetNeeded)
    env.reset(seed=0)
    env.step(np.zeros(2))
    env.close()
    with pytest.raises(ResetNeeded, match=r"after close\(\)"):
        env.step(np.zeros(2))
    with pytest.raises(ResetNeeded, match=r"before reset\(\)"):
        TrackingEnv(scenario="circle").step(np.zeros(2))


@pytest.mark.parametrize("shield", [True, False])
def test_parallel_env_refuses_steps_after_the_end_and_close(shield):
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, max_steps=2, shield=shield)
    par.reset(seed=0)
    acts = {a: np.zeros(2) for a in par.possible_agents}
    par.step(acts)
    *_, truncs, _ = par.step(acts)
    assert all(truncs.values())
    with pytest.raises(ResetNeeded, match=r"after the episode was truncated \(max_steps\)"):
        par.step(acts)
    par.reset(seed=0)
    par.step(acts)
    par.close()
    with pytest.raises(ResetNeeded, match=r"after close\(\)"):
        par.step(acts)


def test_n_neighbours_type_and_bound():
    import gymnasium as gym

    with pytest.raises(TypeError, match="n_neighbours must be an int"):
        gym.make("unicycle_env/Tracking-v0", n_neighbours="a")
    with pytest.raises(ValueError, match="MAX_NEIGHBOURS"):
        gym.make("unicycle_env/Tracking-v0", n_neighbours=10**6)


def test_design_at_a_huge_detection_radius_is_warning_free():
    """R = 600 m made 0·inf in Appendix C's σ (a RuntimeWarning, an error under pytest)."""
    from unicycle_env.params import preset
    from unicycle_env.safety.design import auto_design

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the check itself, whatever pytest's filters
        d = auto_design(preset("paper-example1"), R=600.0, r_star=0.443, Delta=0.0)
    assert np.isfinite(d.certificate.conditions["eq30"].margin)


def test_certify_rejects_a_negative_seed(capsys):
    from unicycle_env.train import certify

    assert certify.main(["--seed", "-1", "--out", "/tmp/unused-certify-out"]) == 2
    assert "--seed must be >= 0" in capsys.readouterr().err


def test_sensing_model_types_name_the_field():
    from unicycle_env.sensing import SensingModel

    for kw, field in ((dict(dropout_prob="x"), "dropout_prob"), (dict(dropout_prob=None),
                                                                 "dropout_prob"),
                      (dict(max_dropout_time="x"), "max_dropout_time"),
                      (dict(noise_radius=True), "noise_radius")):
        with pytest.raises(TypeError, match=f"SensingModel.{field} must be"):
            SensingModel(**kw)


def test_design_with_a_scenario_refuses_options_it_would_ignore(capsys):
    assert design_cli.main(["--scenario", "paper-example1", "--theta", "0.06"]) == 2
    assert "--scenario cannot be combined with --theta" in capsys.readouterr().err


@pytest.mark.parametrize("kw", [dict(scenario="circle", max_radius=float("inf")),
                                dict(scenario="circle", kappa=1e308),
                                dict(scenario="crossing", duration=1e308)])
def test_generator_options_are_bounded(kw):
    with pytest.raises(ValueError, match="OPTION_MAX"):
        gym.make("unicycle_env/Tracking-v0", **kw)


def test_cli_durations_and_empty_out_are_one_line_errors(capsys):
    from unicycle_env.train import certify, evaluate, reproduce

    assert certify.main(["--duration", "1e308", "--out", "/tmp/unused-c"]) == 2
    assert reproduce.main(["--duration", "1e308", "--out", "/tmp/unused-r"]) == 2
    assert evaluate.main(["--out", ""]) == 2
    err = capsys.readouterr().err
    assert err.count("--duration must be a number in (0, 86400]") == 2
    assert "--out must name a folder" in err


def test_a_policy_path_is_fingerprinted_in_the_run_options(tmp_path):
    from unicycle_env.train.evaluate import EvalArgs, run_args

    model = tmp_path / "model.zip"
    model.write_bytes(b"first")
    first = run_args(EvalArgs(policy=str(model)))["policy_sha256"]
    model.write_bytes(b"second")  # retrained under the same path: a resume must not mix them
    assert run_args(EvalArgs(policy=str(model)))["policy_sha256"] != first
    assert run_args(EvalArgs(policy="tracking"))["policy_sha256"] is None


def test_eval_takes_the_control_period_and_rule(tmp_path, capsys):
    from unicycle_env.train import evaluate

    assert evaluate.main(["--episodes", "1", "--control-dt", "0.15", "--quiet",
                          "--out", str(tmp_path / "a")]) == 2
    assert "beyond the shield's bound" in capsys.readouterr().err
    assert evaluate.main(["--episodes", "1", "--control-dt", "0.05", "--max-steps", "20",
                          "--rule", "normalised_sum", "--quiet",
                          "--out", str(tmp_path / "b")]) == 0
    doc = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert doc["args"]["control_dt"] == 0.05 and doc["args"]["rule"] == "normalised_sum"
