"""The safety-filter interface: a filter written in a test file runs everywhere, in numpy,
and changes what happens; the built-ins keep the compiled path; names mean one thing."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401  (registers the env ids)
from agents.tracking import TrackingAgent
from safety import (
    AvoidanceFilter,
    NoFilter,
    SafetyFilter,
    filter_names,
    make_filter,
    register_filter,
    unregister_filter,
)
from unicycle_env import _accel, multi_v0
from unicycle_env.world import World


class Freeze(SafetyFilter):
    """Brake to a stop (u = −k ż, the damping of (6) doubled) whenever anything is sensed."""

    diagnostics = ("sensed_count",)

    def filter(self, inputs):
        near = inputs.sensed.any(axis=-1) & inputs.on
        brake = -inputs.k[:, None] * inputs.z_dot
        u = np.where(near[..., None], brake, inputs.u_nominal)
        return u, {"active": near, "sensed_count": inputs.sensed.sum(axis=-1)}


@pytest.fixture
def freeze():
    register_filter("freeze")(Freeze)
    yield "freeze"
    unregister_filter("freeze")


def _roll_world(shield, steps=600, scenario="crossing", **kw):
    w = World(scenario, 2, shield=shield, **kw)
    rng = np.random.default_rng(3)
    w.reset(rng)
    bg = np.ones(w.N, bool)
    active = 0
    for _ in range(steps):
        out = w.step(np.zeros((2, w.N, 2)), rng, background=bg)
        active += int(out["shield_active"].sum())
    return w, active


def test_registry_names_and_errors(freeze):
    assert filter_names()[:2] == ("none", "avoidance")
    assert isinstance(make_filter(False), NoFilter) and isinstance(make_filter("off"), NoFilter)
    assert type(make_filter(True)) is AvoidanceFilter and make_filter("on").name == "avoidance"
    assert isinstance(make_filter(freeze), Freeze) and make_filter(freeze).name == "freeze"
    inst = Freeze()
    assert make_filter(inst) is inst
    with pytest.raises(ValueError, match="unknown safety filter 'nope'; registered: none, "
                                         "avoidance.*freeze"):
        make_filter("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_filter("freeze")(Freeze)
    with pytest.raises(ValueError, match="without commas"):
        register_filter("a,b")
    with pytest.raises(TypeError, match="shielded_agents"):
        make_filter(np.ones(3, bool))
    register_filter("freeze2", lambda: Freeze())
    try:
        assert make_filter("freeze2").name == "freeze2"
    finally:
        unregister_filter("freeze2")


@pytest.mark.skipif(not _accel.enabled(), reason="numba not installed")
def test_a_user_filter_runs_in_numpy_and_changes_the_trajectory_with_numba(freeze):
    """With numba installed, the built-in law runs fused; a filter defined here runs as written
    (the numpy path) and its effect shows in the trajectory and in the diagnostics."""
    w_paper, act_paper = _roll_world(True)
    w_user, act_user = _roll_world(freeze)
    assert w_paper.fused() and not w_user.fused()
    assert act_paper > 0 and act_user > 0
    assert np.abs(w_paper.state - w_user.state).max() > 0.1
    # Freeze brakes whoever senses something: those vehicles have all but stopped.
    frozen = w_user.sensed.any(axis=-1)
    assert frozen.any()
    assert np.linalg.norm(w_user.front_velocities(), axis=-1)[frozen].max() < 1e-3


def test_a_subclass_of_the_paper_law_runs_numpy_and_agrees_with_the_kernel():
    class Same(AvoidanceFilter):
        pass

    w_fast, a_fast = _roll_world(True, steps=400)
    w_spec, a_spec = _roll_world(Same(), steps=400)
    assert not w_spec.fused()
    assert a_fast == a_spec > 0
    np.testing.assert_allclose(w_fast.state, w_spec.state, rtol=0, atol=1e-10)


@pytest.mark.skipif(not _accel.enabled(), reason="numba not installed")
def test_an_overridden_world_stage_runs_numpy():
    class Biased(World):
        def _sense(self, rng, idx, z=None, pos=None, draws=None):
            super()._sense(rng, idx, z, pos, draws)
            self.est[idx] += 0.3  # a sensing change written in numpy

    plain, _ = _roll_world(True, steps=300)
    w = Biased("crossing", 2)
    assert not w.fused() and plain.fused()
    rng = np.random.default_rng(3)
    w.reset(rng)
    for _ in range(300):
        w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
    assert np.abs(w.state - plain.state).max() > 1e-3


def test_user_filter_in_every_env(freeze):
    env = gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=freeze)
    assert env.unwrapped.shielded and isinstance(env.unwrapped.safety_filter, Freeze)
    obs, _ = env.reset(seed=0)
    seen = False
    agent = TrackingAgent()
    for _ in range(2000):
        obs, _, term, trunc, info = env.step(agent.predict(obs)[0])
        assert {"active", "u", "u_nominal", "intervention", "sensed_count"} <= set(info["shield"])
        if info["shield"]["active"]:
            seen = True
            assert info["shield"]["sensed_count"] >= 1
        if term or trunc:
            break
    assert seen

    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=Freeze(),
                                shielded_agents={"robot_0"})
    obs, _ = par.reset(seed=0)
    counts = {a: 0 for a in par.possible_agents}
    for _ in range(1500):
        obs, _, _, _, infos = par.step(agent.predict(obs)[0])
        for a in infos:
            counts[a] += infos[a]["shield"]["active"]
        if not par.agents:
            break
    assert counts["robot_0"] > 0 and counts["robot_1"] == counts["robot_2"] == 0

    vec = gym.make_vec("unicycle_env/Tracking-v0", num_envs=2, scenario="clutter",
                       shield=freeze, vectorization_mode="vector_entry_point")
    assert isinstance(vec.unwrapped.world.filter, Freeze)
    obs, _ = vec.reset(seed=0)
    total = 0
    for _ in range(2000):
        obs, _, _, _, infos = vec.step(agent.predict(obs)[0])
        total += int(infos["shield_active"].sum())
    assert total > 0


def test_a_bad_filter_output_is_named():
    class Wrong(SafetyFilter):
        def filter(self, inputs):
            return np.full(inputs.u_nominal.shape, np.nan)

    w = World("crossing", 1, shield=Wrong())
    rng = np.random.default_rng(0)
    w.reset(rng)
    with pytest.raises(ValueError, match="safety filter 'custom' \\(Wrong\\) must return finite"):
        w.shield_inputs(np.zeros((1, w.N, 2)), np.ones((1, w.N), bool))


def test_the_world_bounds_and_passes_through():
    """A filter asking for more than mu_bar is bounded; an off vehicle's input is untouched."""
    class Push(SafetyFilter):
        def filter(self, inputs):
            return 10.0 * inputs.mu_bar[None, :, None] * np.ones_like(inputs.u_nominal)

    w = World("crossing", 2, shield=Push())
    w.reset(np.random.default_rng(0))
    u0 = np.random.default_rng(1).uniform(-0.1, 0.1, (2, w.N, 2))
    on = np.ones((2, w.N), bool)
    on[:, 1] = False
    u, active, _ = w.shield_inputs(u0, on)
    assert active[:, 0].all() and not active[:, 1].any()
    np.testing.assert_array_equal(u[:, 1], u0[:, 1])
    np.testing.assert_allclose(np.linalg.norm(u[:, 0], axis=-1), float(w.mu_bar[0]), rtol=1e-12)
