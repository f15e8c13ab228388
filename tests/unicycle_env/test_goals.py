"""The ``goals`` scenario (issue 28): GCBF+'s goal-reaching protocol in this paper's units — the
side against N and the density, the separations, obstacles clear of starts and goals, their
share of the area, the horizon, reproducibility, the sampler's cost and its errors, and bad
options naming themselves."""

import math
import time

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401 - registers unicycle_env/Tracking-v0
from unicycle_env import multi_v0
from unicycle_env.params import PRESETS
from unicycle_env.scenarios import Goals, base, describe, make_scenario, options
from unicycle_env.scenarios import goals as gl
from unicycle_env.trajectories import SetPoint

IROBOT = PRESETS["irobot-create"]
D = float(IROBOT.d)  # body diameter, 0.33 m


def _pairwise_min(p: np.ndarray) -> float:
    """Smallest distance [m] between two rows of ``p`` (all pairs, the check the sampler
    avoids)."""
    if len(p) < 2:
        return math.inf
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())


def _min_to(p: np.ndarray, q: np.ndarray) -> float:
    """Smallest distance [m] from a row of ``p`` to a row of ``q``."""
    if len(p) == 0 or len(q) == 0:
        return math.inf
    return float(np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1).min())


def _arrays(s):
    starts = np.array([a.initial_state[:2] for a in s.agents])
    goals = np.array([a.reference.point for a in s.agents])
    obstacles = np.array([o.center for o in s.obstacles]).reshape(-1, 2)
    return starts, goals, obstacles


# --- registration and options ------------------------------------------------------------------

def test_goals_is_a_registered_generator_with_units():
    info = describe("goals")
    assert info.kind == "generator" and info.factory is Goals
    by_name = {o.name: o for o in options("goals")}
    assert by_name["n_agents"].default == 8 and by_name["density"].default == 0.39
    assert by_name["density"].unit == "-" and by_name["detection_radius"].unit == "m"
    assert by_name["duration"].default is None and by_name["duration"].unit == "s"
    assert make_scenario("goals") == Goals()


# --- the square: side against N and density ----------------------------------------------------

def test_the_side_grows_as_sqrt_n_at_a_fixed_density():
    g8 = Goals()
    # GCBF+'s training density: 8 agents, sensing radius 0.5, a 4 x 4 square
    assert 8 * math.pi * 0.5**2 / 4**2 == pytest.approx(gl.DEFAULT_DENSITY, abs=3e-3)
    assert g8.side == pytest.approx(6.0, abs=0.03)  # about 6 m at N = 8, R = 0.75 m
    for n in (1, 8, 32, 64):
        g = Goals(n_agents=n)
        assert n * math.pi * g.detection_radius**2 / g.side**2 == pytest.approx(0.39, rel=1e-12)
    assert Goals(n_agents=32).side == pytest.approx(2 * g8.side, rel=1e-12)
    sparse = Goals(density=gl.SPARSE_DENSITY)
    assert gl.SPARSE_DENSITY == pytest.approx(0.0975)
    assert sparse.side == pytest.approx(2 * g8.side, rel=1e-12)  # 4x sparser: twice the side
    assert Goals(detection_radius=1.5).side == pytest.approx(2 * g8.side, rel=1e-12)


@pytest.mark.parametrize("opts", [{}, {"n_agents": 64}, {"n_agents": 32, "density": 0.0975},
                                  {"n_agents": 16, "obstacle_share": 0.0}, {"n_agents": 1}])
def test_every_sample_lies_in_its_square_and_arena(opts):
    g = make_scenario("goals", **opts)
    half = 0.5 * g.side
    b = g.bounds()
    assert b == {"arena": half + 1.5, "ref_velocity": 0.0, "ref_acceleration": 0.0}
    for seed in range(5):
        s = g.sample(np.random.default_rng(seed))
        assert len(s.agents) == g.n_agents and len(s.obstacles) == g.n_obstacles
        assert s.arena == b["arena"] and s.duration == g.episode_duration
        for p in _arrays(s):
            assert np.all(np.abs(p) <= half)


# --- separations and obstacles -----------------------------------------------------------------

@pytest.mark.parametrize("opts", [{}, {"n_agents": 64}, {"n_agents": 24, "density": 0.8},
                                  {"n_agents": 16, "obstacle_share": 0.1}])
def test_starts_and_goals_are_four_body_radii_apart_and_clear_of_obstacles(opts):
    g = make_scenario("goals", **opts)
    assert g.separation == pytest.approx(4 * D / 2)  # GCBF+'s min_dist = 4 car radii
    assert g.clearance == pytest.approx(2 * D + g.obstacle_diameter / 2)
    assert g.clearance > D / 2 + g.obstacle_diameter / 2 + float(IROBOT.L)  # a parked body too
    for seed in range(10):
        starts, goals, obstacles = _arrays(g.sample(np.random.default_rng(seed)))
        assert _pairwise_min(starts) >= g.separation
        assert _pairwise_min(goals) >= g.separation
        assert _min_to(starts, obstacles) >= g.clearance
        assert _min_to(goals, obstacles) >= g.clearance


def test_obstacles_keep_their_share_of_the_area():
    disc = math.pi * 0.5**2 / 4
    for n in (8, 32, 128):
        g = Goals(n_agents=n)
        assert abs(g.n_obstacles * disc - 0.045 * g.side**2) <= disc / 2  # rounded to a disc
    assert Goals().n_obstacles == 8  # GCBF+'s n_obs = 8 at 8 agents
    assert abs(Goals(n_agents=128).n_obstacles - 16 * 0.045 * Goals().side**2 / disc) <= 0.5
    assert Goals(obstacle_share=0.0).n_obstacles == 0
    assert Goals(obstacle_share=0.0).sample(np.random.default_rng(0)).obstacles == ()


def test_every_vehicle_shields_towards_a_set_point_at_its_goal():
    s = Goals(n_agents=12).sample(np.random.default_rng(3))
    assert s.shielding == list(range(12))
    for a in s.agents:
        assert isinstance(a.reference, SetPoint) and a.mode == "cooperative"
        assert a.R == 0.75 and a.G == pytest.approx(float(IROBOT.mu_bar))
        assert a.initial_state[3:] == (0.0, 0.0) and -math.pi <= a.initial_state[2] <= math.pi
        assert a.sensing.delay == 0.2 and a.sensing.noise_radius == 0.02


# --- the horizon -------------------------------------------------------------------------------

def test_the_horizon_is_the_diagonal_at_the_free_speed_times_the_factor():
    g = Goals()
    eta = float(IROBOT.mu_bar) / float(IROBOT.k)
    assert g.free_speed == pytest.approx(float(IROBOT.eta)) == pytest.approx(eta)
    assert g.episode_duration == pytest.approx(2.0 * math.sqrt(2) * g.side / eta)
    assert 85 < g.episode_duration < 95  # about 90 s at N = 8
    assert Goals(n_agents=32).episode_duration == pytest.approx(2 * g.episode_duration)
    assert Goals(horizon_factor=1.0).episode_duration == pytest.approx(g.episode_duration / 2)
    assert Goals(duration=30.0).episode_duration == 30.0


# --- reproducibility ---------------------------------------------------------------------------

def test_a_sample_is_reproducible_from_its_rng():
    g = Goals(n_agents=16)
    a, b = (g.sample(np.random.default_rng(7)) for _ in range(2))
    for x, y in zip(_arrays(a), _arrays(b), strict=True):  # (references compare by identity)
        assert np.array_equal(x, y)
    assert [s.initial_state for s in a.agents] == [s.initial_state for s in b.agents]
    c = g.sample(np.random.default_rng(8))
    assert not np.array_equal(_arrays(a)[0], _arrays(c)[0])
    lay = g.layout(np.random.default_rng(7))
    starts, goals, obstacles = _arrays(a)
    assert np.array_equal(lay["starts"], starts) and np.array_equal(lay["goals"], goals)
    assert np.array_equal(lay["obstacles"], obstacles)
    assert np.array_equal(lay["headings"], [s.initial_state[2] for s in a.agents])


def test_no_global_rng_is_used():
    np.random.seed(0)
    before = np.random.get_state()[1].copy()
    Goals(n_agents=16).sample(np.random.default_rng(1))
    assert np.array_equal(np.random.get_state()[1], before)


# --- the sampler -------------------------------------------------------------------------------

def test_place_points_keeps_every_constraint_and_is_uniform():
    rng = np.random.default_rng(0)
    obstacles = rng.uniform(-5, 5, (30, 2))
    p = gl.place_points(rng, 200, 10.0, 0.5, obstacles, 0.8)
    assert p.shape == (200, 2) and np.all(np.abs(p) <= 5.0)
    assert _pairwise_min(p) >= 0.5 and _min_to(p, obstacles) >= 0.8
    q = gl.place_points(np.random.default_rng(1), 2000, 10.0, 0.05)
    assert abs(np.mean(q[:, 0] > 0) - 0.5) < 0.05 and abs(np.mean(q[:, 1] > 0) - 0.5) < 0.05
    assert gl.place_points(rng, 0, 1.0, 0.1).shape == (0, 2)


def test_place_points_fails_clearly_when_the_points_do_not_fit():
    # 100 points 1 m apart cannot fit in a 2 m square: a ValueError after the pooled draws
    t = time.perf_counter()
    with pytest.raises(ValueError, match=r"could place only \d+ of 100 starts .* density is too "
                                         r"high"):
        gl.place_points(np.random.default_rng(0), 100, 2.0, 1.0, what="starts")
    assert time.perf_counter() - t < 30
    with pytest.raises(ValueError, match="separation must be"):
        gl.place_points(np.random.default_rng(0), 3, 2.0, 0.0)


def test_sampling_is_linear_in_n(monkeypatch):
    """N = 1,024 and 4,096 with the entity limits lifted (the layout only: a Scenario of that
    size needs the world's limits raised). Measured: about 30 ms and 125 ms; the bound is loose
    so that only a quadratic sampler (about 16x from 1,024 to 4,096) fails it."""
    monkeypatch.setattr(base, "MAX_AGENTS", 10**5)
    monkeypatch.setattr(base, "MAX_OBSTACLES", 10**5)

    def cost(n):
        g = Goals(n_agents=n)
        best = math.inf
        for seed in range(3):
            t = time.perf_counter()
            lay = g.layout(np.random.default_rng(seed))
            best = min(best, time.perf_counter() - t)
        assert lay["starts"].shape == (n, 2) and len(lay["obstacles"]) == g.n_obstacles
        return best, lay

    small, _ = cost(1024)
    large, lay = cost(4096)
    assert small < 5.0 and large < 8 * small + 0.05
    g = Goals(n_agents=4096)
    assert _pairwise_min(lay["goals"]) >= g.separation


# --- bad options -------------------------------------------------------------------------------

@pytest.mark.parametrize(("opts", "match"), [
    ({"n_agents": 0}, "n_agents must be an integer >= 1"),
    ({"n_agents": base.MAX_AGENTS + 1}, r"n_agents .* \(MAX_AGENTS\)"),
    ({"n_agents": 2.5}, "n_agents"),
    ({"density": 0.0}, "density must be a number > 0"),
    ({"density": -0.39}, "density must be"),
    ({"density": float("nan")}, "density must be"),
    ({"density": 1e-15}, "density = 1e-15 is too low"),
    ({"density": 10.0}, r"density = 10.0 is infeasible .* use density <= "),
    ({"obstacle_share": 1.0}, "obstacle_share must be a number >= 0 and < 1"),
    ({"obstacle_share": -0.1}, "obstacle_share must be"),
    ({"obstacle_share": 0.6, "n_agents": 2}, r"density = 0.39 is infeasible with "
                                             r"obstacle_share = 0.6"),
    ({"obstacle_diameter": 0.0}, "obstacle_diameter must be"),
    ({"detection_radius": -1.0}, "detection_radius must be"),
    ({"delay": -0.1}, "delay must be"),
    ({"noise": -0.1}, "noise must be"),
    ({"duration": 0.0}, r"duration must be a number > 0 .* or None \(automatic\)"),
    ({"horizon_factor": 0.0}, "horizon_factor must be"),
])
def test_bad_options_raise_a_value_error_naming_them(opts, match):
    with pytest.raises(ValueError, match=match):
        make_scenario("goals", **opts)


def test_more_obstacles_than_max_obstacles_name_the_share(monkeypatch):
    """The limits are read when the options are checked (another module may raise them)."""
    monkeypatch.setattr(base, "MAX_OBSTACLES", 256)
    assert Goals(n_agents=247).n_obstacles == 256  # about 1.04 discs per vehicle
    with pytest.raises(ValueError, match=r"obstacle_share = 0.045 gives 258 obstacles of 0.5 m "
                                         r"for n_agents = 248; at most 256 are allowed "
                                         r"\(MAX_OBSTACLES\)"):
        Goals(n_agents=248)
    monkeypatch.setattr(base, "MAX_AGENTS", 16)
    with pytest.raises(ValueError, match=r"n_agents must be an integer >= 1 and <= 16 "
                                         r"\(MAX_AGENTS\), got 17"):
        Goals(n_agents=17)


def test_an_option_of_the_wrong_type_is_refused_by_the_registry():
    with pytest.raises(ValueError, match="option 'density' of scenario 'goals' must be float"):
        make_scenario("goals", density="dense")


# --- in the envs -------------------------------------------------------------------------------

def test_goals_runs_in_the_envs():
    env = gym.make("unicycle_env/Tracking-v0", scenario="goals", shield=True)
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(20):
        assert env.observation_space.contains(obs)
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        assert np.isfinite(reward) and not term
    par = multi_v0.parallel_env(scenario="goals", n_agents=4, shield="avoidance")
    observations, _ = par.reset(seed=0)
    assert len(observations) == 4
