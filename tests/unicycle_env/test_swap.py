"""``swap``, the liveness benchmark: its options are checked, the set-points are antipodal, the
automatic radius keeps the starts apart for every N = 2 … 16 with a certified design, jitter 0
is the exact symmetry, and a seed reproduces an episode; it is ``crossing``'s construction with
other defaults."""

import dataclasses
import math

import numpy as np
import pytest

from unicycle_env.params import PRESETS
from unicycle_env.safety.design import agent_designs
from unicycle_env.scenarios import Crossing, Swap, describe, make_scenario, options
from unicycle_env.scenarios.swap import SWAP_MAX_AGENTS
from unicycle_env.trajectories import SetPoint

IROBOT = PRESETS["irobot-create"]
GAP = 0.75 + float(IROBOT.L)  # R + L with the default detection radius [m]


def _starts(s) -> np.ndarray:
    return np.array([a.initial_state[:2] for a in s.agents])


def _same(a, b) -> bool:
    """Two sampled scenarios are equal (set-points compare by identity, so by their points)."""
    def key(s):
        return (dataclasses.replace(s, agents=()),
                [dataclasses.replace(a, reference=None) for a in s.agents],
                [tuple(map(float, a.reference.point)) for a in s.agents])
    return key(a) == key(b)


def _closest_pair(points: np.ndarray) -> float:
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    return float(d[~np.eye(len(points), dtype=bool)].min())


@pytest.mark.parametrize(("opts", "match"), [
    (dict(n_agents=1), r"n_agents must be an integer >= 2 and <= 16 \(SWAP_MAX_AGENTS\)"),
    (dict(n_agents=SWAP_MAX_AGENTS + 1), r"n_agents must be .*<= 16 .*, got 17"),
    (dict(n_agents=2.5), "option 'n_agents' of scenario 'swap' must be int"),
    (dict(radius=0.0), r"radius must be a number > 0 .* or None \(automatic\), got 0.0"),
    (dict(radius="auto"), r"radius must be a number > 0 .* or None \(automatic\), got 'auto'"),
    (dict(radius=math.nan), "radius must be a number"),
    (dict(radius=1.0, n_agents=16), r"radius = 1.0 m is too small for n_agents = 16: the "
                                    r"starts must be more than R \+ L = 0.873 m apart"),
    (dict(jitter=-0.01), "jitter must be a number >= 0"),
    (dict(jitter=0.2, n_agents=16), r"jitter must be < sin\(pi/n_agents\) = 0.1951 rad for "
                                    r"n_agents = 16 .*got 0.2"),
    (dict(delay=-1.0), "delay must be a number >= 0"),
    (dict(noise=-0.1), "noise must be a number >= 0"),
    (dict(detection_radius=0.0), "detection_radius must be a number > 0"),
    (dict(duration=0.0), r"duration must be a number > 0 .* or None \(automatic\), got 0.0"),
    (dict(duration=True), "duration must be a number"),
])
def test_bad_options_name_the_option(opts, match):
    with pytest.raises(ValueError, match=match):
        make_scenario("swap", **opts)


def test_it_is_registered_with_its_options():
    info = describe("swap")
    assert info.kind == "generator" and info.factory is Swap
    opts = {o.name: o for o in options("swap")}
    assert list(opts) == ["n_agents", "radius", "jitter", "delay", "noise", "detection_radius",
                          "duration"]
    assert (opts["radius"].default, opts["radius"].unit) == (None, "m")
    assert (opts["duration"].default, opts["jitter"].default) == (None, 0.0)
    # the sensing errors are crossing's (the design's errors on)
    cross = {o.name: o.default for o in options("crossing")}
    assert (opts["delay"].default, opts["noise"].default) == (cross["delay"], cross["noise"])


@pytest.mark.parametrize("n", range(2, SWAP_MAX_AGENTS + 1))
def test_the_automatic_radius_keeps_the_starts_apart_and_the_design_certified(n):
    gen = make_scenario("swap", n_agents=n)
    r = gen.start_radius
    assert r >= 1.5
    s = gen.sample(np.random.default_rng(0))
    starts = _starts(s)
    assert np.allclose(np.linalg.norm(starts, axis=-1), r, rtol=0, atol=1e-12)
    assert _closest_pair(starts) > GAP  # the real geometry, not the formula
    # the smallest such radius: 1.5 m when that suffices, else exactly the clearance beyond
    if r > 1.5:
        assert _closest_pair(starts) == pytest.approx(GAP + Swap.CLEARANCE, abs=1e-9)
    assert _closest_pair(starts * 1.5 / r) < GAP + Swap.CLEARANCE - 1e-6 or r == 1.5
    assert s.arena == pytest.approx(r + 1.5) and gen.bounds()["arena"] == s.arena
    # with a jitter too: the worst draws keep the starts apart
    jit = make_scenario("swap", n_agents=n, jitter=0.5 * math.sin(math.pi / n))
    for seed in range(20):
        assert _closest_pair(_starts(jit.sample(np.random.default_rng(seed)))) > GAP
    designs = agent_designs(s, 0.02)
    assert len(designs) == n
    assert all(d.certificate.certified for ds in designs for d in ds.values())


def test_the_radius_reaches_16_vehicles_and_an_explicit_one_is_kept():
    assert make_scenario("swap", n_agents=10).start_radius == 1.5
    assert make_scenario("swap", n_agents=16).start_radius == pytest.approx(2.2633, abs=1e-4)
    gen = make_scenario("swap", n_agents=4, radius=2.5)
    assert gen.start_radius == 2.5 and gen.radius == 2.5
    assert np.allclose(np.linalg.norm(_starts(gen.sample(np.random.default_rng(0))), axis=-1),
                       2.5)


def test_set_points_are_antipodal_and_every_vehicle_shields_cooperatively():
    s = make_scenario("swap", n_agents=6, jitter=0.1).sample(np.random.default_rng(3))
    assert len(s.agents) == 6 and s.name == "swap"
    for a in s.agents:
        start = np.asarray(a.initial_state[:2])
        assert isinstance(a.reference, SetPoint)
        goal = np.asarray(a.reference(0.0)[0])
        assert np.array_equal(goal, -start)
        heading = a.initial_state[2]
        assert np.allclose([math.cos(heading), math.sin(heading)],
                           (goal - start) / np.linalg.norm(goal - start))
        assert a.initial_state[3:] == (0.0, 0.0)
        assert a.shield and a.mode == "cooperative" and a.G == float(IROBOT.mu_bar)
        assert (a.kappa, a.r_star, a.R) == (Swap.KAPPA, Swap.R_STAR, 0.75)
        assert (a.sensing.delay, a.sensing.noise_radius) == (0.2, 0.02)


@pytest.mark.parametrize("n", [2, 5, 16])
def test_jitter_zero_is_the_exact_symmetry(n):
    gen = make_scenario("swap", n_agents=n)
    a = gen.sample(np.random.default_rng(0))
    assert _same(a, gen.sample(np.random.default_rng(12345)))  # no randomness left
    starts = _starts(a)
    r = gen.start_radius
    for i in range(n):  # vehicle i is vehicle 0 rotated by 2πi/N
        c, s = math.cos(2 * math.pi * i / n), math.sin(2 * math.pi * i / n)
        assert np.allclose(starts[i], [c * r, s * r], rtol=0, atol=1e-12)
        assert math.remainder(a.agents[i].initial_state[2] - a.agents[0].initial_state[2]
                              - 2 * math.pi * i / n, 2 * math.pi) == pytest.approx(0, abs=1e-12)


def test_a_seed_reproduces_the_episode():
    gen = make_scenario("swap", n_agents=8, jitter=0.05)
    one, again = (gen.sample(np.random.default_rng(7)) for _ in range(2))
    assert _same(one, again)
    other = gen.sample(np.random.default_rng(8))
    assert not np.array_equal(_starts(one), _starts(other))
    from unicycle_env.agents.tracking import TrackingAgent
    from unicycle_env.train.rollout import run_episodes

    runs = [run_episodes(make_scenario("swap", n_agents=4, jitter=0.05), TrackingAgent(),
                         shield=True, episodes=2, seed=5, batch=2, max_steps=100)[0]
            for _ in range(2)]
    assert repr(runs[0]) == repr(runs[1]) and len(runs[0]) == 8  # repr: NaN equals NaN


def test_the_automatic_duration_scales_with_the_radius():
    eta = float(IROBOT.eta)
    for opts in (dict(n_agents=2), dict(n_agents=16), dict(n_agents=4, radius=3.0)):
        gen = make_scenario("swap", **opts)
        want = Swap.ROUNDABOUT_FACTOR * math.pi * gen.start_radius / eta
        assert gen.episode_duration == pytest.approx(want, rel=1e-12)
        assert gen.sample(np.random.default_rng(0)).duration == gen.episode_duration
    assert make_scenario("swap").episode_duration == pytest.approx(99.27, abs=0.01)
    assert make_scenario("swap", n_agents=16).episode_duration == pytest.approx(149.79, abs=0.01)
    assert make_scenario("swap", duration=30.0).sample(np.random.default_rng(0)).duration == 30


def test_it_is_crossing_with_other_defaults():
    """The same construction: with crossing's radius, jitter and duration, swap samples
    crossing's vehicles from the same draws (only the name differs)."""
    for n, seed in ((4, 0), (8, 3)):
        cross = make_scenario("crossing", n_agents=n).sample(np.random.default_rng(seed))
        swap = make_scenario("swap", n_agents=n, radius=1.5, jitter=0.05,
                             duration=60.0).sample(np.random.default_rng(seed))
        assert _same(dataclasses.replace(swap, name="crossing"), cross)
        assert not _same(swap, cross)  # the names
    assert isinstance(make_scenario("crossing"), Crossing)
    assert not isinstance(make_scenario("swap"), Crossing)


@pytest.mark.parametrize("jitter", [math.sin(math.pi / 8), math.nextafter(math.sin(math.pi / 8), 0),
                                    math.sin(math.pi / 8) - 1e-13, 0.5])
@pytest.mark.parametrize("radius", [None, 3.0])
def test_a_jitter_no_radius_absorbs_names_the_jitter(jitter, radius):
    kw = {} if radius is None else {"radius": radius}
    # Just below sin(pi/N) a radius beyond OPTION_MAX would absorb it: a given radius is then
    # the option named (too small), the automatic one names the jitter.
    name = "jitter" if radius is None or jitter >= math.sin(math.pi / 8) else "radius"
    with pytest.raises(ValueError, match=name):
        make_scenario("swap", n_agents=8, jitter=jitter, **kw)
    with pytest.raises(ValueError, match="jitter"):
        make_scenario("crossing", n_agents=8, jitter=max(jitter, math.sin(math.pi / 8)))
