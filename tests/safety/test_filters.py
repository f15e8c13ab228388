"""The safety-filter interface: a filter written in a test file runs everywhere, as its own
Python between compiled stages, and changes what happens; the built-ins (and subclasses that
keep their ``filter``) run compiled; the World is closed; names mean one thing."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401  (registers the env ids)
from unicycle_env import multi_v0
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.safety import (
    AvoidanceFilter,
    NoFilter,
    SafetyFilter,
    filter_names,
    make_filter,
    register_filter,
    unregister_filter,
)
from unicycle_env.world import World
from unicycle_env.world import kernels as _accel

needs_numba = pytest.mark.skipif(
    not _accel.enabled(), reason="compiled backend off (no numba, or UNICYCLE_BACKEND=numpy)")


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
    for bad in ("a,b", "../victim", ".", "a/b", "x\ny", ""):
        with pytest.raises(ValueError, match="a filter name must be"):
            register_filter(bad)(Freeze)
    for builtin in ("none", "avoidance"):
        with pytest.raises(ValueError, match="built-in"):
            register_filter(builtin, lambda: Freeze(), replace=True)
        with pytest.raises(ValueError, match="built-in"):
            unregister_filter(builtin)
    with pytest.raises(TypeError, match="shield=None is not a filter"):
        make_filter(None)
    with pytest.raises(TypeError, match="write Freeze\\(\\)"):
        make_filter(Freeze)
    with pytest.raises(TypeError, match="shielded_agents"):
        make_filter(np.ones(3, bool))
    register_filter("freeze2", lambda: Freeze())
    try:
        assert make_filter("freeze2").name == "freeze2"
    finally:
        unregister_filter("freeze2")


@needs_numba
def test_a_user_filter_runs_its_python_between_compiled_stages_and_changes_the_trajectory(freeze):
    """The built-in law runs inside the one compiled call; a filter defined here runs as
    written between two compiled calls, and its effect shows in the trajectory and in the
    diagnostics."""
    w_paper, act_paper = _roll_world(True)
    w_user, act_user = _roll_world(freeze)
    assert w_paper.plan == ("compiled", "compiled", "compiled", 1)
    assert w_user.plan == ("compiled", "python", "compiled", 2)
    assert act_paper > 0 and act_user > 0
    assert np.abs(w_paper.state - w_user.state).max() > 0.1
    # Freeze brakes whoever senses something: those vehicles have all but stopped.
    frozen = w_user.sensed.any(axis=-1)
    assert frozen.any()
    assert np.linalg.norm(w_user.front_velocities(), axis=-1)[frozen].max() < 1e-3


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_subclasses_of_the_paper_law_agree_with_it_bit_for_bit(backend):
    """An empty subclass keeps the compiled stage; one that overrides ``filter`` (calling the
    paper's own) runs its Python between the compiled stages: both equal the built-in, bit for
    bit, on either backend."""
    if backend == "compiled" and not _accel.available():
        pytest.skip("numba is not installed")

    class Same(AvoidanceFilter):
        pass

    class Wrapped(AvoidanceFilter):
        def filter(self, inputs):
            return AvoidanceFilter.filter(self, inputs)

    w_fast, a_fast = _roll_world(True, steps=400, backend=backend)
    w_same, a_same = _roll_world(Same(), steps=400, backend=backend)
    w_spec, a_spec = _roll_world(Wrapped(), steps=400, backend=backend)
    if backend == "compiled":
        assert w_same.plan.filter == "compiled" and w_spec.plan.filter == "python"
    assert a_fast == a_same == a_spec > 0
    np.testing.assert_array_equal(w_fast.state, w_same.state)
    np.testing.assert_array_equal(w_fast.state, w_spec.state)


def test_the_world_is_closed():
    """No subclass, no reassigned attribute, no edit of a constant: the extension points are
    the filter, the noise, the reward weights, the scenario and the metrics."""
    with pytest.raises(TypeError, match="World is closed"):
        type("Biased", (World,), {})
    w = World("crossing", 1)
    for name, value in (("nominal_inputs", lambda *a: None), ("weights", None),
                        ("R", np.zeros(w.N)), ("step", lambda *a, **k: None)):
        with pytest.raises(AttributeError, match="cannot be assigned"):
            setattr(w, name, value)
    for table in (w.R, w.gain_h, w.noise_radius, w.G, w.gain_r, w.consts.vp):
        with pytest.raises(ValueError, match="read-only"):
            table[0] = 0.0
    with pytest.raises(AttributeError, match="edit it in place"):
        w.state = np.zeros_like(w.state)
    w.state[0, 0, 3] = 0.01  # the state is edited in place
    with pytest.raises(AttributeError, match="cannot be deleted"):
        del w.filter


def test_user_filter_in_every_env(freeze):
    env = gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=freeze)
    assert env.unwrapped.shielded and isinstance(env.unwrapped.safety_filter, Freeze)
    obs, _ = env.reset(seed=0)
    seen = False
    agent = TrackingAgent()
    for _ in range(2000):
        obs, _, term, trunc, info = env.step(agent.predict(obs)[0])
        assert {"shield_active", "shield_u", "shield_u_nominal", "shield_intervention",
                "shield_sensed_count"} <= set(info)
        if info["shield_active"]:
            seen = True
            assert info["shield_sensed_count"] >= 1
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
            counts[a] += infos[a]["shield_active"]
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


def _shielded_world(filt):
    w = World("crossing", 2)
    rng = np.random.default_rng(3)
    w.reset(rng)
    for _ in range(250):  # until they sense each other (the paper's law meanwhile)
        w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
    assert w.sensed.any()
    w.set_filter(filt)
    return w, rng


def test_a_filter_cannot_write_into_the_world_or_be_discarded_by_writing_in_place():
    class InPlace(SafetyFilter):
        def filter(self, inputs):
            u = inputs.u_nominal
            u[...] = 0.0  # read-only: raises
            return u

    class Vandal(SafetyFilter):
        def filter(self, inputs):
            for name in ("estimates", "sensed", "r", "t", "z", "mu_bar"):
                with pytest.raises(ValueError, match="read-only"):
                    getattr(inputs, name)[...] = 0
            return inputs.u_nominal.copy() * 0.0

    w, rng = _shielded_world(InPlace())
    with pytest.raises(ValueError, match="read-only"):
        w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
    w, rng = _shielded_world(Vandal())
    r, t = w.gain_r.copy(), w.t.copy()
    out = w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
    assert out["shield_active"].any()  # u = 0 where u^o was not: active by default
    np.testing.assert_array_equal(w.gain_r, r)
    np.testing.assert_allclose(w.t, t + w.dt)


@pytest.mark.parametrize("bad, match", [
    (lambda i: (i.u_nominal, None), "u or \\(u, dict"),
    (lambda i: (i.u_nominal, {}, 1), "tuple of 3"),
    (lambda i: i.u_nominal + 0j, "finite real inputs"),
    (lambda i: (i.u_nominal, {"active": np.full(i.on.shape, 0.5)}), "'active' must be booleans"),
    (lambda i: (i.u_nominal, {"extra": np.zeros(i.on.shape)}), "undeclared \\['extra'\\]"),
])
def test_malformed_filter_returns_are_named(bad, match):
    class Bad(SafetyFilter):
        def filter(self, inputs):
            return bad(inputs)

    w = World("crossing", 1, shield=Bad())
    w.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match=match):
        w.shield_inputs(np.zeros((1, w.N, 2)), np.ones((1, w.N), bool))


def test_diagnostics_are_declared_finite_and_not_reserved():
    class NaNDiag(SafetyFilter):
        diagnostics = ("x",)

        def filter(self, inputs):
            return inputs.u_nominal, {"x": np.full(inputs.on.shape, np.nan)}

    w = World("crossing", 1, shield=NaNDiag())
    w.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="diagnostic 'x' must be finite"):
        w.shield_inputs(np.zeros((1, w.N, 2)), np.ones((1, w.N), bool))

    class Spoof(SafetyFilter):
        diagnostics = ("intervention",)

        def filter(self, inputs):
            return inputs.u_nominal

    with pytest.raises(ValueError, match="reserved"):
        register_filter("spoof")(Spoof)


def test_huge_outputs_are_projected_onto_the_rim_not_to_zero():
    class Huge(SafetyFilter):
        def filter(self, inputs):
            return np.full(inputs.u_nominal.shape, 1e300)

    w = World("crossing", 1, shield=Huge())
    w.reset(np.random.default_rng(0))
    u, _, _ = w.shield_inputs(np.zeros((1, w.N, 2)), np.ones((1, w.N), bool))
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), float(w.mu_bar[0]), rtol=1e-12)


def test_a_patched_built_in_law_runs_its_python():
    """A filter whose ``filter`` is replaced on the instance has no compiled stage any more:
    the patch runs (read once, when the filter is set)."""
    calls = []
    f = AvoidanceFilter()
    f.filter = lambda inputs: calls.append(1) or AvoidanceFilter.filter(f, inputs)
    w = World("crossing", 1, shield=f)
    assert w.plan.filter == "python"
    w.reset(np.random.default_rng(0))
    w.step(np.zeros((1, w.N, 2)), np.random.default_rng(0))
    assert calls  # the patched filter ran


def test_a_nofilter_subclass_is_a_filter_that_runs():
    calls = []

    class Logged(NoFilter):
        def filter(self, inputs):
            calls.append(1)
            return super().filter(inputs)

    w, rng = _shielded_world(Logged())
    assert w.shielded.any()
    w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
    assert calls


def test_shielded_agents_are_fixed_and_not_a_mix():
    w = World("crossing", 1)
    with pytest.raises(ValueError, match="read-only"):
        w.shielded_agents[0] = False
    with pytest.raises(TypeError, match="not a mix"):
        World("crossing", 1, shielded_agents=[True, 1])


def test_wrappers_refuse_an_env_that_already_shields_and_the_aec_form():
    from unicycle_env.envs.shield import ShieldParallelWrapper, ShieldWrapper

    with pytest.raises(ValueError, match="already has a safety filter"):
        ShieldWrapper(gym.make("unicycle_env/Tracking-v0", shield=True), "avoidance")
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True)
    with pytest.raises(ValueError, match="already has a safety filter"):
        ShieldParallelWrapper(par)
    with pytest.raises(ValueError, match="not the AEC form"):
        ShieldParallelWrapper(multi_v0.env(scenario="crossing", n_agents=3))
    with pytest.raises(ValueError, match="shielded_agents is given with shield='none'"):
        multi_v0.parallel_env(scenario="crossing", n_agents=3, shielded_agents={"robot_0"})


def test_the_wrapper_over_other_wrappers_gives_the_filter_the_env_steps_inputs():
    """ShieldWrapper over gym.make's wrappers shields inside the env's own step: a filter
    reading every vehicle's nominal inputs sees what it sees with gym.make(shield=...)."""
    from unicycle_env.envs.shield import ShieldWrapper

    seen = {}

    class Peek(SafetyFilter):
        def __init__(self, key):
            self.key = key

        def filter(self, inputs):
            seen.setdefault(self.key, []).append(inputs.u_nominal.copy())
            return inputs.u_nominal.copy()

    inside = gym.make("unicycle_env/Tracking-v0", scenario="paper-example2",
                      shield=Peek("inside"))
    outside = ShieldWrapper(gym.make("unicycle_env/Tracking-v0", scenario="paper-example2"),
                            Peek("outside"))
    for env in (inside, outside):
        env.reset(seed=0)
        for _ in range(5):
            env.step(np.array([0.3, -0.2]))
    np.testing.assert_array_equal(np.array(seen["inside"]), np.array(seen["outside"]))
    assert len(seen["inside"]) == 5
    assert np.abs(np.array(seen["inside"])[:, 0, 1:]).max() > 0  # the other vehicle drives


def test_a_filter_cannot_reach_the_world_by_resetting_the_flag():
    """The per-step arrays (the slots and their design tables) are copies (a filter may make
    them writeable: harmless); the per-vehicle constants are read-only views of the world's,
    whose flag cannot be set."""
    class Sly(SafetyFilter):
        def filter(self, inputs):
            for a in (inputs.estimates, inputs.sensed, inputs.entities, inputs.r):
                a.flags.writeable = True  # an owned copy: allowed, and harmless
                a[...] = 0
            for a in (inputs.mu_bar, inputs.L, inputs.body_radius):
                with pytest.raises(ValueError, match="WRITEABLE"):
                    a.flags.writeable = True
            return inputs.u_nominal.copy()

    w, rng = _shielded_world(Sly())
    est, r, nb = w.est.copy(), w.gain_r.copy(), w.neighbours.copy()
    w.shield_inputs(np.zeros((2, w.N, 2)), np.ones((2, w.N), bool))
    np.testing.assert_array_equal(w.est, est)
    np.testing.assert_array_equal(w.gain_r, r)
    np.testing.assert_array_equal(w.neighbours, nb)


def test_instances_with_reserved_or_bad_diagnostics_and_long_doubles_are_refused():
    class Spoof(SafetyFilter):
        def filter(self, inputs):
            return inputs.u_nominal.copy(), {"u": np.zeros(inputs.on.shape)}

    s = Spoof()
    s.diagnostics = ("u",)
    with pytest.raises(ValueError, match="reserved"):
        World("crossing", 1, shield=s)

    class Long(SafetyFilter):
        def filter(self, inputs):
            return np.full(inputs.u_nominal.shape, np.longdouble("1e4000"))

    if np.finfo(np.longdouble).max > 1e400:
        w = World("crossing", 1, shield=Long())
        w.reset(np.random.default_rng(0))
        with pytest.raises(ValueError, match="non-finite entries"):
            w.shield_inputs(np.zeros((1, w.N, 2)), np.ones((1, w.N), bool))


def test_a_subclass_is_named_by_its_own_registration_and_names_do_not_clash_by_case():
    class MyAvoid(AvoidanceFilter):
        pass

    register_filter("myavoid")(MyAvoid)
    try:
        assert MyAvoid.name == "myavoid" and AvoidanceFilter.name == "avoidance"
        with pytest.raises(ValueError, match="only by case"):
            register_filter("MyAvoid")(MyAvoid)
        for bad in ("con", "x.", "a" * 65):
            with pytest.raises(ValueError, match="a filter name must be"):
                register_filter(bad)(MyAvoid)
    finally:
        unregister_filter("myavoid")


def test_a_second_shield_wrapper_is_refused():
    from unicycle_env.envs.shield import ShieldWrapper

    once = ShieldWrapper(gym.make("unicycle_env/Tracking-v0"))  # over gym.make's wrappers
    with pytest.raises(ValueError, match="already has a safety filter"):
        ShieldWrapper(once)


def test_a_patched_nofilter_runs():
    calls = []
    f = NoFilter()
    f.filter = lambda inputs: calls.append(1) or inputs.u_nominal.copy()
    w, rng = _shielded_world(f)
    w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
    assert calls


def test_derived_inputs_are_made_on_first_read_from_the_steps_own_slots():
    import copy
    import dataclasses
    import pickle

    from unicycle_env.safety.base import DERIVED_FIELDS, FilterInputs

    kept = []

    class Keeper(SafetyFilter):
        def filter(self, inputs):
            kept.append(inputs)
            return inputs.u_nominal

    w, rng = _shielded_world(Keeper())
    a = np.zeros((2, w.N, 2))
    w.step(a, rng, background=np.ones(w.N, bool))
    # the tables as the world derives them from the slots of that step
    nb = kept[0].entities
    e, sensed = np.maximum(nb, 0), nb >= 0
    kind = np.where(sensed, w.kind[e], 1)
    rows = np.arange(w.N)[None, :, None]
    expected = {"kinds": np.where(sensed, w.kind[e], 0), "cooperative": sensed & w.cooperative[e],
                "radii": np.where(sensed, 0.5 * w.diam[e], 0.0),
                "speed_bounds": np.where(sensed, w.speed_bounds[e], 0.0),
                "r": w.gain_r[rows, kind], "R": w.gain_R[rows, kind], "h": w.gain_h[rows, kind],
                "K_a": w.gain_K[rows, kind], "Delta": w.Delta[rows, kind],
                "Delta_hold": w.Delta_hold[rows, kind]}
    assert set(expected) == DERIVED_FIELDS
    for _ in range(3000):  # the world moves on: the kept inputs still describe their own step
        w.step(a, rng, background=np.ones(w.N, bool))
        if not np.array_equal(w.neighbours, nb):
            break
    assert not np.array_equal(w.neighbours, nb)  # (the slots changed since)
    late = kept[0]
    assert "_derive" in vars(late)  # nothing was read yet
    for name, value in expected.items():
        np.testing.assert_array_equal(getattr(late, name), value)
        assert not getattr(late, name).flags.writeable
    assert "_derive" not in vars(late)
    # copies, pickles, replace and equality see every field
    fresh = kept[1]
    for dup in (copy.deepcopy(fresh), pickle.loads(pickle.dumps(fresh)),
                dataclasses.replace(fresh)):
        assert "_derive" not in vars(dup)
        for name in DERIVED_FIELDS:
            np.testing.assert_array_equal(getattr(dup, name), getattr(fresh, name))
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        late.nonsense  # noqa: B018
    rebuilt = FilterInputs(**dataclasses.asdict(kept[-1]))
    for field in dataclasses.fields(FilterInputs):
        np.testing.assert_array_equal(getattr(rebuilt, field.name), getattr(kept[-1], field.name))

    class Rewrites(SafetyFilter):  # writes its own copy of the slots before reading a table
        def filter(self, inputs):
            entities = inputs.entities
            entities.flags.writeable = True
            entities[...] = -1
            kept.append(inputs.radii)
            return inputs.u_nominal

    w.set_filter(Rewrites())
    sensed = w.sensed.copy()
    w.step(a, rng, background=np.ones(w.N, bool))
    assert sensed.any() and (kept[-1][sensed] > 0).all()  # the world's slots, not the copy
