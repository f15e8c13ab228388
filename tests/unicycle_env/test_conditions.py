"""Sensing conditions (unicycle_env.scenarios.conditions): the registry, what each built-in does
to a scenario's true and assumed sensing, the designs they give, and episodes paired across
conditions."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401  (registers the env ids)
from unicycle_env.safety.design import agent_designs
from unicycle_env.scenarios import (
    DEFAULT_CONDITION,
    AgentSpec,
    ConditionedScenario,
    Scenario,
    apply_condition,
    condition_names,
    conditioned,
    describe_condition,
    design_model,
    each_agent,
    make_scenario,
    register_condition,
    unregister_condition,
)
from unicycle_env.sensing import SensingModel
from unicycle_env.world import World

BUILT_INS = ("as-designed", "exact", "delta-2x", "delay+0.5")
DESIGN_KEYS = ("r", "h", "K_a", "Delta", "R")


def _episode(name="crossing", seed=0, **options):
    """One sampled episode (references compare by identity: compare episodes by repr)."""
    return make_scenario(name, **options).sample(np.random.default_rng(seed))


def _designs(scenario):
    return [{kind: {k: getattr(d, k) for k in DESIGN_KEYS} for kind, d in ds.items()}
            for ds in agent_designs(scenario, 0.02)]


def _with_assumed():
    """A one-vehicle scenario whose design assumes less than the truth (certify's style)."""
    ep = _episode("clutter")
    truth = SensingModel(delay=0.1, noise_radius=0.04, noise_std=0.01, quantization=0.01,
                         dropout_prob=0.1, max_dropout_time=0.1, sample_period=0.02)
    assumed = SensingModel(delay=0.05, noise_radius=0.02, sample_period=0.02)
    spec = dataclasses.replace(ep.agents[0], sensing=truth, assumed_sensing=assumed)
    return dataclasses.replace(ep, agents=(spec,))


# --- the registry ----------------------------------------------------------------------------
def test_the_built_ins_are_registered_with_one_line_descriptions():
    assert condition_names()[:4] == BUILT_INS and DEFAULT_CONDITION == "as-designed"
    for name in BUILT_INS:
        info = describe_condition(name)
        assert info.name == name and info.description and "\n" not in info.description


def test_unknown_names_and_bad_registrations_are_value_errors():
    ep = _episode()
    for call in (lambda: apply_condition(ep, "noisy"), lambda: conditioned("clutter", "noisy"),
                 lambda: describe_condition("noisy"), lambda: unregister_condition("noisy")):
        with pytest.raises(ValueError, match="unknown sensing condition 'noisy'; allowed: "
                                             "as-designed, exact, delta-2x, delay\\+0.5"):
            call()
    with pytest.raises(ValueError, match="already registered"):
        register_condition("exact", lambda s: s, "again")
    with pytest.raises(ValueError, match="cannot be replaced"):
        register_condition("as-designed", lambda s: s, "not the identity", replace=True)
    with pytest.raises(ValueError, match="cannot be unregistered"):
        unregister_condition("as-designed")
    for bad in ("all", "a,b", "", "-x", 3):
        with pytest.raises(ValueError, match="name must be"):
            register_condition(bad, lambda s: s, "bad name")
    with pytest.raises(ValueError, match="fn must be callable"):
        register_condition("x1", None, "no function")
    with pytest.raises(ValueError, match="description must be one"):
        register_condition("x1", lambda s: s, "two\nlines")
    with pytest.raises(ValueError, match="sampled Scenario"):
        apply_condition(make_scenario("clutter"), "exact")  # a generator: use conditioned()
    with pytest.raises(ValueError, match="sample"):
        conditioned(object(), "exact")
    assert "x1" not in condition_names()


def test_a_registered_condition_works_like_the_built_ins():
    def more_noise(a):
        return dataclasses.replace(a, sensing=dataclasses.replace(
            a.sensing, noise_radius=a.sensing.noise_radius + 0.05),
            assumed_sensing=design_model(a))

    register_condition("noise+5cm", each_agent(more_noise), "5 cm more disc noise")
    try:
        assert condition_names()[-1] == "noise+5cm"
        ep = conditioned("clutter", "noise+5cm").sample(np.random.default_rng(0))
        assert ep.agents[0].sensing.noise_radius == pytest.approx(0.1)
        assert ep.agents[0].assumed_sensing.noise_radius == pytest.approx(0.05)
        register_condition("noise+5cm", lambda s: s, "now the identity", replace=True)
        assert repr(conditioned("clutter", "noise+5cm").sample(np.random.default_rng(0))) == (
            repr(make_scenario("clutter").sample(np.random.default_rng(0))))
        register_condition("drop-all", lambda s: dataclasses.replace(s, obstacles=()), "x",
                           replace=True)
        with pytest.raises(ValueError, match="changed the scenario's structure"):
            apply_condition(_episode("clutter"), "drop-all")
        register_condition("not-a-scenario", lambda s: None, "x")
        with pytest.raises(ValueError, match="returned NoneType, not a Scenario"):
            apply_condition(_episode("clutter"), "not-a-scenario")
    finally:
        for name in ("noise+5cm", "drop-all", "not-a-scenario"):
            if name in condition_names():
                unregister_condition(name)


# --- what each transform does ------------------------------------------------------------------
def test_as_designed_is_the_identity():
    ep = _episode()
    assert apply_condition(ep, "as-designed") is ep


@pytest.mark.parametrize("scenario", ["crossing", "paper-example2", "assumed"])
def test_delta_2x_doubles_the_truth_and_keeps_the_design(scenario):
    ep = _with_assumed() if scenario == "assumed" else _episode(scenario)
    out = apply_condition(ep, "delta-2x")
    fresh = _with_assumed() if scenario == "assumed" else _episode(scenario)
    assert out is not ep and repr(ep) == repr(fresh)  # pure: the input is untouched
    for a, b in zip(ep.agents, out.agents, strict=True):
        s, t = a.sensing, b.sensing
        for key in ("delay", "noise_radius", "noise_std", "quantization"):
            assert getattr(t, key) == pytest.approx(2 * getattr(s, key))
        for key in ("sample_period", "dropout_prob", "max_dropout_time", "noise_clip"):
            assert getattr(t, key) == getattr(s, key)
        assert b.assumed_sensing == design_model(a)
        assert repr(dataclasses.replace(b, sensing=a.sensing,
                                        assumed_sensing=a.assumed_sensing)) == repr(a)
    assert _designs(out) == _designs(ep)  # r, h, K_a, Δ, R: the as-designed ones
    if scenario != "assumed":  # no sample period, no dropouts: the true Δ is exactly 2×
        s, t = ep.agents[0].sensing, out.agents[0].sensing
        assert t.error_bound(0.3) == pytest.approx(2 * s.error_bound(0.3))


def test_delta_2x_in_the_world_doubles_the_noise_not_the_gains():
    base = make_scenario("crossing")
    w0, w2 = World(base, 2), World(conditioned(base, "delta-2x"), 2)
    np.testing.assert_allclose(w2.noise_radius, 2 * w0.noise_radius)
    np.testing.assert_allclose(w2.delay, 2 * w0.delay)
    assert w0.noise_radius.max() > 0 and w0.delay.max() > 0
    for key in ("gain_r", "gain_h", "gain_K", "Delta", "gain_R"):
        np.testing.assert_array_equal(getattr(w2, key), getattr(w0, key))


@pytest.mark.parametrize("scenario", ["crossing", "assumed"])
def test_exact_is_error_free_and_assumed(scenario):
    ep = _with_assumed() if scenario == "assumed" else _episode(scenario)
    out = apply_condition(ep, "exact")
    for a, b in zip(ep.agents, out.agents, strict=True):
        assert b.sensing == SensingModel(sample_period=a.sensing.sample_period)
        assert b.assumed_sensing is None
    # the design's Δ is the sample period's motion alone: 0 without one
    deltas = [d.Delta for ds in agent_designs(out, 0.02) for d in ds.values()]
    if scenario == "assumed":
        assert 0 <= max(deltas) < min(d.Delta for ds in agent_designs(ep, 0.02)
                                      for d in ds.values())
    else:
        assert max(deltas) == 0


@pytest.mark.parametrize("scenario", ["crossing", "intruder", "assumed"])
def test_delay_half_a_second_beyond_the_design(scenario):
    ep = _with_assumed() if scenario == "assumed" else _episode(scenario)
    out = apply_condition(ep, "delay+0.5")
    for a, b in zip(ep.agents, out.agents, strict=True):
        assert b.assumed_sensing == design_model(a)
        assert b.sensing.delay == pytest.approx(design_model(a).delay + 0.5)
        assert dataclasses.replace(b.sensing, delay=a.sensing.delay) == a.sensing
    assert _designs(out) == _designs(ep)


# --- paired episodes -----------------------------------------------------------------------------
def test_a_generator_plays_the_same_episodes_under_every_condition():
    base = make_scenario("clutter")
    worlds = {c: World(conditioned(base, c), 3) for c in BUILT_INS}
    for w in worlds.values():
        w.reset(np.random.default_rng([4, 0]))
    ref = worlds["as-designed"]
    for c, w in worlds.items():
        np.testing.assert_array_equal(w.state, ref.state, err_msg=c)
        np.testing.assert_array_equal(w.obstacles, ref.obstacles, err_msg=c)
        for key in ref.ref:
            np.testing.assert_array_equal(w.ref[key], ref.ref[key], err_msg=c)
    for c in BUILT_INS:  # the sampler draws exactly the base's numbers
        rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
        a, b = base.sample(rng_a), conditioned(base, c).sample(rng_b)
        assert [s.initial_state for s in a.agents] == [s.initial_state for s in b.agents]
        assert a.obstacles == b.obstacles and rng_a.random() == rng_b.random()


def test_a_conditioned_scenario_is_accepted_where_scenarios_are():
    from unicycle_env import multi_v0

    sc = conditioned("clutter", "delta-2x")
    assert isinstance(sc, ConditionedScenario) and sc.name == "clutter"
    assert sc.bounds() == make_scenario("clutter").bounds()
    env = gym.make("unicycle_env/Tracking-v0", scenario=sc, shield=True)
    env.reset(seed=0)
    assert env.unwrapped.world.noise_radius[0] == pytest.approx(0.1)
    env.step(env.action_space.sample())
    env.close()
    par = multi_v0.parallel_env(
        scenario=conditioned(make_scenario("crossing", n_agents=3), "exact"), shield=True)
    par.reset(seed=0)
    world = getattr(par, "unwrapped", par).world
    assert world.N == 3 and world.delay.max() == 0 and world.Delta.max() == 0
    fixed = conditioned(make_scenario("paper-example1"), "exact")  # a fixed scenario
    assert isinstance(fixed.sample(None), Scenario)
    assert fixed.sample(None).agents[0].sensing == SensingModel()


def test_agentspec_assumed_sensing_is_what_the_design_reads():
    spec = _with_assumed().agents[0]
    assert design_model(spec) is spec.assumed_sensing
    assert design_model(dataclasses.replace(spec, assumed_sensing=None)) is spec.sensing
    assert isinstance(spec, AgentSpec)
