"""Sensing in the world: errors within the reported Δ, the gate on the delayed centre (nothing
beyond R in the reported position), the delay realised."""

import dataclasses

import numpy as np
import pytest

from unicycle_env.params import PRESETS
from unicycle_env.scenarios import AgentSpec, Mover, Obstacle, Scenario, make_scenario
from unicycle_env.sensing import SensingModel
from unicycle_env.trajectories import Circle, Lissajous
from unicycle_env.world import World

P = PRESETS["irobot-create"]


def _scenario(sensing):
    specs = []
    for i, (x, y, ph) in enumerate([(-1.0, 0.0, 0.0), (1.0, 0.1, np.pi), (0.0, 1.2, -1.5)]):
        specs.append(AgentSpec(params=P, reference=Circle(0.8 + 0.2 * i, 0.02 * (i + 1)),
                               initial_state=(x, y, ph, 0.0, 0.0), G=0.7, R=0.9,
                               sensing=sensing, shield=True, mode="cooperative"))
    mover = Mover(Lissajous(center=(0.0, -0.5), amp=(1.5, 0.0), freq=(0.1, 0.0)), 0.3)
    return Scenario("sensing-test", tuple(specs), (Obstacle((0.5, -1.0)),), movers=(mover,),
                    arena=4.0)


@pytest.mark.parametrize("sensing", [
    SensingModel(delay=0.3, noise_radius=0.05, quantization=0.02),
    SensingModel(delay=0.13, noise_std=0.02, noise_clip=2.0, dropout_prob=0.3,
                 max_dropout_time=0.1),
    SensingModel(delay=1.0),
    SensingModel(delay=0.1, noise_radius=0.02, sample_period=0.3, dropout_prob=0.3,
                 max_dropout_time=0.6),
])
def test_errors_within_bound_and_nothing_beyond_R(sensing):
    w = World(_scenario(sensing), 3)
    rng = np.random.default_rng(0)
    w.reset(rng)
    speed_max = np.zeros(w.E)
    worst_ratio, n_sensed = 0.0, 0
    prev = w.entity_positions()
    for _ in range(600):
        a = rng.uniform(-1, 1, (3, w.N, 2))
        w.step(a, rng)
        pos = w.entity_positions()
        speed_max = np.maximum(speed_max, (np.linalg.norm(pos - prev, axis=-1) / w.dt).max(0))
        prev = pos
        sensed = w.sensed_entities()  # (B, N, E)
        err = np.linalg.norm(w.estimates_by_entity() - pos[:, None], axis=-1)  # (B, N, E)
        bound = w.error_bounds(speed_max * 1.001 + 1e-9)
        held = sensed & w.not_self()[None]
        assert np.all(err[held] <= np.broadcast_to(bound, err.shape)[held] + 1e-12)
        if held.any():
            worst_ratio = max(worst_ratio, float(
                (err[held] / np.broadcast_to(bound, err.shape)[held]).max()))
        # The gate is the delayed noise-free centre z_e^c(t − T) within R of z_i(t), so the
        # true distance of a sensed entity exceeds R by at most the delay's T·(speed bound).
        gate = np.linalg.norm(w.front_points()[:, :, None] - w.delayed_centres(),
                              axis=-1)
        assert np.array_equal(sensed, (gate <= 0.9) & w.not_self()[None])
        dist = np.linalg.norm(w.true_offsets(), axis=-1)
        lag = sensing.delay * speed_max * 1.001 + 1e-9
        assert np.all(dist[sensed] <= (0.9 + np.broadcast_to(lag, dist.shape))[sensed])
        assert not np.any(sensed[:, np.arange(w.N), np.arange(w.N)])
        n_sensed += int(sensed.sum())
    assert n_sensed > 0 and worst_ratio > 0.3  # the check was exercised


@pytest.mark.parametrize("delay", [0.0, 1.0])
def test_the_gate_is_the_reported_position_not_the_present_one(delay):
    """Entity e is sensed iff ‖z_i(t) − z_e^c(t − T_i)‖ <= R_i: a mover that has just left R
    is still sensed while its delayed centre is inside, and one that has just entered is not
    yet (Assumption 4.2 read as in World's module docstring). With T = 0 the gate is the true
    distance. Both backends agree (the compiled step implements the same gate)."""
    from unicycle_env.trajectories import SetPoint
    from unicycle_env.world import kernels as _accel

    # A vehicle at rest on its set-point, and a mover passing 0.3 m beside it at <= 0.3 m/s.
    vehicle = AgentSpec(params=P, reference=SetPoint((float(P.L), 0.0)),
                        initial_state=(0.0, 0.0, 0.0, 0.0, 0.0), G=0.7, R=0.9,
                        sensing=SensingModel(delay=delay), shield=False)
    mover = Mover(Lissajous(center=(0.0, 0.3), amp=(3.0, 0.0), freq=(0.1, 0.0),
                            phase=(-np.pi / 2, 0.0)), 0.1)
    sc = Scenario("gate", (vehicle,), movers=(mover,), arena=4.0)
    flips = {}
    for backend in ("numpy", "auto"):
        old = _accel.BACKEND
        _accel.BACKEND = backend
        try:
            w = World(sc, 1)
            rng = np.random.default_rng(0)
            w.reset(rng)
            changed = []
            for _ in range(2000):
                before = bool(w.sensed_entities()[0, 0, 1])
                w.step(np.zeros((1, 1, 2)), rng)
                gate = np.linalg.norm(w.front_points()[0, 0] - w.delayed_centres()[0, 0, 1])
                true = np.linalg.norm(w.true_offsets()[0, 0, 1])
                now = bool(w.sensed_entities()[0, 0, 1])
                assert now == (gate <= 0.9)
                if now != before:
                    changed.append(true)
        finally:
            _accel.BACKEND = old
        flips[backend] = changed
    assert flips["numpy"] == flips["auto"] and len(flips["numpy"]) >= 2
    # At a switch the true distance is R shifted by the distance covered in the delay.
    for true in flips["numpy"]:
        assert abs(true - 0.9) <= 0.3 * delay + 0.3 * 0.02 + 1e-9
    if delay:
        assert max(abs(d - 0.9) for d in flips["numpy"]) > 0.2
    else:
        assert max(abs(d - 0.9) for d in flips["numpy"]) < 0.3 * 0.02 + 1e-9


def test_delay_is_realised_by_interpolation():
    sensing = SensingModel(delay=0.5)
    w = World(_scenario(sensing), 1)
    rng = np.random.default_rng(1)
    w.reset(rng)
    for _ in range(100):
        w.step(np.zeros((1, w.N, 2)), rng)
    mover = w.N + w.M
    t = w.t[0]
    from unicycle_env.trajectories import lissajous

    true_then = lissajous(np.array(t - 0.5), **{k: v[0] for k, v in w.mover.items()})[0][0]
    # The delayed centre every measurement starts from (an estimate exists only in range).
    delayed = w.delayed_centres()[0, 0, mover]
    np.testing.assert_allclose(delayed, true_then, atol=1e-4)  # chord vs arc only
    if w.sensed_entities()[0, 0, mover]:
        np.testing.assert_allclose(w.estimates_by_entity()[0, 0, mover], true_then, atol=1e-4)


def test_shield_uses_estimates_not_truth():
    """Offsetting every estimate moves the shield's reaction with it."""
    sc = make_scenario("paper-example1")
    w = World(sc, 1, shielded_agents=[True])
    rng = np.random.default_rng(0)
    w.reset(rng)
    w.state[0, 0] = [1.2, 0.0, np.pi / 2, 0.0, 0.0]  # 0.5 m from obstacle 2's centre
    w.sense(rng)
    u0 = np.zeros((1, 1, 2))
    u_a, active_a, _ = w.shield_inputs(u0, np.ones((1, 1), bool))
    slot = int(np.flatnonzero(w.neighbours[0, 0] == 2)[0])  # obstacle 2's track
    w.est[0, 0, slot] += np.array([0.0, 0.3])
    u_b, active_b, _ = w.shield_inputs(u0, np.ones((1, 1), bool))
    assert active_a.all() and active_b.all()
    assert not np.allclose(u_a, u_b)
    # The reaction points away from the (shifted) estimate.
    rel = w.front_points()[0, 0] - w.est[0, 0, slot]
    assert np.dot(u_b[0, 0], rel) > 0


def test_tracks_exist_only_in_range_and_restart_fresh():
    """Out of range nothing is measured and the track is dropped; the first sample after an
    entity enters range is received even when samples are usually lost."""
    sensing = SensingModel(delay=0.1, dropout_prob=0.9, max_dropout_time=1.0)
    w = World(_scenario(sensing), 2)
    rng = np.random.default_rng(3)
    w.reset(rng)
    entered = 0
    for _ in range(1500):
        before = w.sensed_entities()
        w.step(rng.uniform(-1, 1, (2, w.N, 2)), rng)
        np.testing.assert_array_equal(w.sensed, w.neighbours >= 0)  # tracks only in range
        assert not w.drops[~w.sensed].any()
        b, i, slot = np.nonzero(w.sensed)
        new = ~before[b, i, w.neighbours[b, i, slot]]  # slots of entities that just entered
        assert not w.drops[b[new], i[new], slot[new]].any()  # a fresh sample on entering
        entered += int(new.sum())
    assert entered > 0


def test_scenarios_reject_infeasible_references_and_overlapping_starts():
    from unicycle_env.scenarios import paper_scenario

    fast = AgentSpec(params=P, reference=Circle(1.5, 0.5), initial_state=(1.5, 0, 0, 0, 0),
                     G=0.7)
    with pytest.raises(ValueError, match=r"vehicle 0 is infeasible \(Theorem 3.1\)"):
        Scenario("too-fast", (fast,))
    ok = AgentSpec(params=P, reference=Circle(1.5, 0.02), initial_state=(1.5, 0, 0, 0, 0),
                   G=0.7)
    with pytest.raises(ValueError, match="vehicle 0 starts overlapping obstacle 0"):
        Scenario("overlap", (ok,), (Obstacle((1.6, 0.1)),))
    with pytest.raises(ValueError, match="vehicle 0 starts overlapping vehicle 1"):
        Scenario("overlap", (ok, ok))
    # The paper's Experiment 1 misses Theorem 3.1 by 1.2e-4 m/s^2 and declares it.
    assert paper_scenario("paper-experiment1").agents[0].feasibility_tolerance == 2e-4


def test_world_step_checks_shapes():
    w = World(make_scenario("crossing", n_agents=3), 2)
    rng = np.random.default_rng(0)
    w.reset(rng)
    with pytest.raises(ValueError, match=r"action must have shape \(2, 3, 2\)"):
        w.step(np.zeros((3, 2)), rng)
    with pytest.raises(ValueError, match="shielded must have shape"):
        w.step(np.zeros((2, 3, 2)), rng, shielded=np.ones(4, bool))


def test_copied_worlds_keep_their_parameters_linked():
    import copy
    import pickle

    w = World(make_scenario("intruder"), 2)
    for clone in (copy.deepcopy(w), pickle.loads(pickle.dumps(w))):
        clone.reset(np.random.default_rng(1))
        assert np.shares_memory(clone.ref["center"], clone._ref)
        np.testing.assert_array_equal(clone.ref["amp"], clone._ref[:, :, 1])
        np.testing.assert_array_equal(clone.mover["freq"], clone._mover[:, :, 2])


def test_copied_worlds_keep_which_arrays_are_read_only():
    # numpy's pickles drop the flag; a copy whose constants came back writable would make the
    # compiled kernel compile a second signature at its first step (about 40 s)
    import copy
    import pickle

    w = World(make_scenario("crossing", n_agents=3), 2, shield="avoidance")

    def flags(world):
        out = {}
        for name, v in vars(world).items():
            items = [v] if isinstance(v, np.ndarray) else list(v) if isinstance(v, tuple) else []
            out[name] = [x.flags.writeable for x in items if isinstance(x, np.ndarray)]
        return out

    assert any(False in f for name, f in flags(w).items() if name == "_no_oc")
    for clone in (copy.deepcopy(w), pickle.loads(pickle.dumps(w))):
        got = flags(clone)
        assert {k: v for k, v in got.items() if k != "_work"} == {
            k: v for k, v in flags(w).items() if k != "_work"}


def test_nearest_estimate_is_reported_without_a_shield():
    w = World(_scenario(SensingModel()), 1, shielded_agents=np.zeros(3, bool))
    rng = np.random.default_rng(0)
    w.reset(rng)
    seen = False
    for _ in range(400):
        before = w.sensed.any(axis=-1)  # the step reports the estimates it acted on
        near = w.step(np.zeros((1, w.N, 2)), rng)["nearest_estimate"]
        np.testing.assert_array_equal(np.isfinite(near), before)
        seen |= bool(before.any())
    assert seen


def test_shield_wrapper_keeps_an_overridden_step():
    from unicycle_env.envs.shield import ShieldWrapper
    from unicycle_env.envs.single import TrackingEnv

    class Counting(TrackingEnv):
        calls = 0

        def step(self, action):
            Counting.calls += 1
            return super().step(action)

    env = ShieldWrapper(Counting(scenario="paper-example1"))
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.zeros(2))
    assert Counting.calls == 1 and {"shield_active", "shield_u", "shield_V"} <= set(info)
    assert "shield" not in info  # flat by default, also on the wrapper's fallback path


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_estimates_refresh_every_sample_period_and_are_held_between(backend):
    """``sample_period``: a held track's estimate changes only every ``sample_steps`` control
    periods (the whole periods within it), new tracks are measured at once, lost samples are
    counted in samples; both backends give the same estimates bit for bit."""
    if backend == "compiled":
        pytest.importorskip("numba")
    sensing = SensingModel(delay=0.05, noise_radius=0.03, sample_period=0.1, dropout_prob=0.4,
                           max_dropout_time=0.25)
    worlds = {b: World(_scenario(sensing), 2, backend=b) for b in ("numpy", backend)}
    w = worlds[backend]
    assert w.sample_steps.tolist() == [5, 5, 5] and w.max_drops.tolist() == [2, 2, 2]
    assert World(_scenario(SensingModel(sample_period=0.05)), 1).sample_steps.tolist() == [2] * 3
    assert World(_scenario(SensingModel()), 1).sample_steps.tolist() == [1] * 3
    clutter = make_scenario("clutter").sample(np.random.default_rng(0))  # static entities only
    far = dataclasses.replace(clutter, agents=tuple(dataclasses.replace(
        a, sensing=SensingModel(sample_period=1e18)) for a in clutter.agents))
    assert World(far, 1).sample_steps.tolist() == [2**62]  # beyond any episode: measured once
    for v in worlds.values():
        v.reset(np.random.default_rng(3))
    rng = np.random.default_rng(0)
    last = {}
    changed_between = changed = 0
    for _ in range(400):
        a = rng.uniform(-1, 1, (2, w.N, 2))
        for v in worlds.values():
            v.step(a, np.random.default_rng(int(v.tick[0])))
        np.testing.assert_array_equal(worlds["numpy"].est, w.est)
        est = w.estimates_by_entity()
        sensed = w.sensed_entities()
        on_sample = int(w.tick[0]) % 5 == 0
        for key in zip(*np.nonzero(sensed), strict=True):
            if key in last and not np.array_equal(last[key], est[key]):
                changed += 1
                changed_between += not on_sample
        last = {k: est[k].copy() for k in zip(*np.nonzero(sensed), strict=True)}
    assert changed > 20 and changed_between == 0


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_sense_measures_a_hand_placed_world_afresh_between_samples(backend):
    """``World.sense()`` after placing a vehicle by hand measures it there, also between two
    samples of a sample period (no held estimate survives it)."""
    if backend == "compiled":
        pytest.importorskip("numba")
    w = World(_scenario(SensingModel(sample_period=0.1)), 1, backend=backend)
    w.reset(np.random.default_rng(0))
    w.state[0, 1, :3] = w.state[0, 0, :3] + np.array([0.6, 0.0, 0.0])
    w.sense(np.random.default_rng(1))
    w.step(np.zeros((1, w.N, 2)), np.random.default_rng(1))  # tick 1: between samples
    assert w.sensed_entities()[0, 0, 1]
    w.state[0, 1, 1] += 0.2
    w.sense(np.random.default_rng(2))
    np.testing.assert_allclose(w.estimates_by_entity()[0, 0, 1], w.entity_positions()[0, 1],
                               atol=1e-12)
